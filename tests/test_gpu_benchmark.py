"""benchmarks/gpu.py: skips cleanly without a GPU, and its code runs end to end at toy size on the CPU."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).parent.parent / "benchmarks" / "gpu.py"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is here: the benchmark would run for minutes")
def test_without_a_gpu_it_says_so_and_exits_0():
    done = run()
    assert done.returncode == 0, done.stderr[-2000:]
    assert "no CUDA device here; skipped" in done.stdout


def test_its_table_at_toy_size_on_the_cpu():
    done = run("--device", "cpu", "--preset", "tiny", "--quick")
    assert done.returncode == 0, done.stderr[-2000:]
    rows = [line for line in done.stdout.splitlines() if line.startswith("| ") and "measurement" not in line]
    assert [row.split("|")[1].split(",")[0].strip() for row in rows] == ["training step", *["generation 128x64"] * 2, "plan"]
    assert "tokens/s" in rows[0] and "s/frame" in rows[1] and "ms" in rows[3]


def test_clip_lengths_the_vae_would_cut_are_refused():
    import importlib.util

    spec = importlib.util.spec_from_file_location("gpu_benchmark", SCRIPT)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    bench.check_clip_frames("--frames", 25, 9)
    with pytest.raises(SystemExit, match="--frames 30 is not 1 \\+ 8k frames.*cut it to 25"):
        bench.check_clip_frames("--frames", 30, 9)  # it would time 16 generated frames as 21
    with pytest.raises(SystemExit, match="--history 17 leaves none of the 17 frames"):
        bench.check_clip_frames("--frames", 17, 17)
