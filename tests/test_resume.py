"""Exact resume: a tiny fit killed mid-epoch (SIGKILL) and resumed with ``--ckpt_path last`` trains on
the same batches with the same losses, step for step, as the run that was never interrupted."""

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from helpers import tiny_clip_overrides

HERE = Path(__file__).parent
CONFIGS = HERE.parent / "configs"


def fit(root: Path, log: Path, cache: Path, *extra: str) -> subprocess.CompletedProcess:
    args = ["--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
            "--trainer.max_steps=9", "--trainer.limit_val_batches=0",
            "--data.init_args.batch_size=1", "--data.init_args.num_workers=1",
            *tiny_clip_overrides(train_scenes=6), "--model.init_args.init_checkpoint=none",
            f"--trainer.default_root_dir={root}", f"--data.init_args.cache_dir={cache}",
            "--trainer.callbacks+=lightning.pytorch.callbacks.ModelCheckpoint",
            f"--trainer.callbacks.dirpath={root / 'stage2' / 'resume'}", "--trainer.callbacks.every_n_train_steps=2",
            "--trainer.callbacks.save_last=true",
            "--trainer.callbacks+=step_log.StepLog", f"--trainer.callbacks.path={log}", *extra]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]), "WANDB_MODE": "offline"}
    return subprocess.run([str(Path(sys.executable).with_name("drivelaw")), "fit", *args], capture_output=True, text=True,
                          timeout=300, env=env)  # fmt: skip


def steps(log: Path) -> dict[int, dict]:
    return {record["step"]: record for record in map(json.loads, log.read_text().splitlines())}


def test_a_killed_fit_resumes_with_the_same_batches_and_losses(tmp_path):
    cache = tmp_path / "cache"
    whole = fit(tmp_path / "whole", tmp_path / "whole.jsonl", cache)
    assert whole.returncode == 0, whole.stderr[-3000:]
    reference = steps(tmp_path / "whole.jsonl")
    assert sorted(reference) == list(range(1, 10))
    assert reference[5]["epoch"] == 0 and reference[7]["epoch"] == 1  # 6 clips a pass: the kill falls mid-epoch

    killed = fit(tmp_path / "run", tmp_path / "run.jsonl", cache, "--trainer.callbacks.kill_at=5")
    assert killed.returncode == -9, killed.stderr[-3000:]  # SIGKILL at the start of step 6
    folder = tmp_path / "run" / "stage2" / "resume"
    assert (folder / "last.ckpt").is_file() and not list(folder.glob(".*partial"))
    loops = torch.load(folder / "last.ckpt", map_location="cpu", weights_only=True)["loops"]
    loader_state = loops["fit_loop"]["state_dict"]["combined_loader"][0]
    assert loader_state["positions"] == [{0: (3, 0, 3)}]  # step 4: the resumed pass starts after the 4th clip

    resumed = fit(tmp_path / "run", tmp_path / "resumed.jsonl", cache, "--ckpt_path=last")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    after = steps(tmp_path / "resumed.jsonl")
    assert sorted(after) == [5, 6, 7, 8, 9]  # the checkpoint of step 4, then the rest
    for step, record in after.items():
        assert record["keys"] == reference[step]["keys"], step
        assert abs(record["loss"] - reference[step]["loss"]) < 1e-6, (step, record["loss"], reference[step]["loss"])
