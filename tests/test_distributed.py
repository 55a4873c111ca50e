"""FSDP2 on 2 CPU processes (gloo): sharded training matches one process step by step, and a
sharded checkpoint serves the single-process commands."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from drivelaw.distributed import FSDP2Strategy, ParallelConfig

from helpers import tiny_clip_overrides

HERE = Path(__file__).parent


@pytest.fixture(scope="module")
def sharded_runs(tmp_path_factory) -> Path:
    """Both cases of ``distributed_worker.py`` on 2 gloo processes, in one launch."""
    out = tmp_path_factory.mktemp("sharded")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               str(HERE / "distributed_worker.py"), str(out)]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=240, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    return out


@pytest.mark.parametrize("case", ["video", "action"])  # the Video DiT with activation checkpointing, the Action DiT
def test_sharded_training_matches_one_process_step_by_step(case, sharded_runs):
    ranks = [json.loads((sharded_runs / f"{case}-rank{rank}.json").read_text()) for rank in range(2)]
    for record in ranks:
        assert record["sharded"] == pytest.approx(record["reference"], rel=1e-5, abs=1e-6)
        assert record["reference"][0] != record["reference"][-1]  # it trained
        if case == "action":  # the trained models plan alike, the sharded one through project_features
            reference_plan, sharded_plan = record["planned"]
            assert torch.allclose(torch.tensor(sharded_plan), torch.tensor(reference_plan), atol=1e-5)
    # Each rank holds about half of every parameter.
    assert sum(r["local_params"] for r in ranks) == ranks[0]["params"]
    assert max(r["local_params"] for r in ranks) < 0.6 * ranks[0]["params"]


def test_sharded_build_puts_the_dit_on_rank_0_only(sharded_runs):
    """Rank 1 builds the Video DiT on the meta device (another seed, no weights) and ends with rank 0's."""
    ranks = [json.loads((sharded_runs / f"meta-rank{rank}.json").read_text()) for rank in range(2)]
    assert [r["device"] for r in ranks] == ["None", "meta"]
    assert [r["built_on_meta"] for r in ranks] == [False, True]
    assert all(r["equal_to_rank0"] for r in ranks)


def test_sharded_init_device_is_none_outside_a_sharded_build():
    from drivelaw.distributed import sharded_build, sharded_init_device

    assert sharded_init_device() is None
    with sharded_build():
        assert sharded_init_device() is None  # this process is rank 0
    with sharded_build(False):
        assert sharded_init_device() is None


def test_parallel_config_refuses_unknown_dtypes():
    with pytest.raises(ValueError, match="param_dtype='bf16'"):
        ParallelConfig(param_dtype="bf16")
    with pytest.raises(ValueError, match="reduce_dtype"):
        FSDP2Strategy(reduce_dtype="half")


CONFIGS = HERE.parent / "configs"
TINY_RUN = [
    "--trainer.accelerator=cpu",
    "--trainer.max_steps=3",
    "--trainer.val_check_interval=3",
    "--trainer.limit_val_batches=1",
    "--data.init_args.batch_size=1",
    "--data.init_args.num_workers=0",
    "--model.init_args.init_checkpoint=none",
    *tiny_clip_overrides(),
]


def tiny_stage2_args(root: Path, cache: Path, trainer: str | None = None) -> list[str]:
    """The tiny stage 2 on 2 processes under ``configs/trainer/<trainer>``, or on one without it."""
    stacked = ["--config", str(CONFIGS / "trainer" / trainer), "--trainer.devices=2"] if trainer else ["--trainer.devices=1"]
    return ["--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml"), *stacked, *TINY_RUN,
            f"--trainer.default_root_dir={root}", f"--data.init_args.cache_dir={cache}"]  # fmt: skip


def fit_on_two_processes(args: list[str]) -> None:
    drivelaw = Path(sys.executable).with_name("drivelaw")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline"}
    done = subprocess.run([str(drivelaw), "fit", *args], capture_output=True, text=True, timeout=240, env=env)
    assert done.returncode == 0, done.stderr[-3000:]


def test_fsdp_fit_on_two_processes_gives_a_checkpoint_that_predict_and_export_read(tmp_path):
    from drivelaw.checkpoint_files import is_sharded_checkpoint
    from drivelaw.commands.main import main

    cache = tmp_path / "cache"
    fsdp = tiny_stage2_args(tmp_path / "fsdp", cache, "fsdp.yaml") + ["--trainer.strategy.init_args.param_dtype=float32"]
    fit_on_two_processes(fsdp)
    (folder,) = (tmp_path / "fsdp").rglob("last.ckpt")
    assert is_sharded_checkpoint(folder) and len(list(folder.glob("*.distcp"))) == 2  # one shard per rank

    single = tiny_stage2_args(tmp_path / "fsdp", cache)
    assert main(["predict", *single, f"--ckpt_path={folder}", "--trainer.limit_predict_batches=1"]) == 0
    assert list((tmp_path / "fsdp").rglob("predictions/*.png"))
    assert main(["export", "--ckpt", str(folder), "--out", str(tmp_path / "export")]) == 0
    assert (tmp_path / "export" / "transformer" / "config.json").is_file()


def test_ddp_fit_on_two_processes(tmp_path):
    fit_on_two_processes(tiny_stage2_args(tmp_path / "ddp", tmp_path / "cache", "ddp.yaml"))
    (checkpoint,) = (tmp_path / "ddp").rglob("last.ckpt")
    assert checkpoint.is_file()
