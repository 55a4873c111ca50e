"""Exact resume: a tiny fit on 2 processes under FSDP2 (started by torchrun), killed mid-epoch (SIGKILL) and resumed with
``--ckpt_path last``, trains on the same batches with the same losses, step for step and rank for
rank, as the run that was never interrupted."""

import json
import subprocess
from pathlib import Path

import torch

from drivelaw.checkpoint_files import is_sharded_checkpoint

from helpers import drivelaw_command, subprocess_env, tiny_clip_overrides

HERE = Path(__file__).parent
CONFIGS = HERE.parent / "configs"


def fit(root: Path, log: Path, cache: Path, *extra: str) -> subprocess.CompletedProcess:
    args = ["--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
            "--config", str(CONFIGS / "trainer" / "fsdp.yaml"), "--trainer.devices=2",
            "--trainer.strategy.init_args.param_dtype=float32",
            "--trainer.max_steps=7", "--trainer.limit_val_batches=0",
            "--data.init_args.batch_size=1", "--data.init_args.num_workers=1",
            *tiny_clip_overrides(train_scenes=10), "--model.init_args.init_checkpoint=none",
            f"--trainer.default_root_dir={root}", f"--data.init_args.cache_dir={cache}",
            "--trainer.callbacks+=lightning.pytorch.callbacks.ModelCheckpoint",
            f"--trainer.callbacks.dirpath={root / 'stage2' / 'resume'}", "--trainer.callbacks.every_n_train_steps=2",
            "--trainer.callbacks.save_last=true",
            "--trainer.callbacks+=step_log.StepLog", f"--trainer.callbacks.path={log}", *extra]  # fmt: skip
    command = drivelaw_command("fit", *args, processes=2)
    return subprocess.run(command, capture_output=True, text=True, timeout=300, env=subprocess_env())


def steps(log: Path) -> dict[tuple[int, int], dict]:
    return {(record["step"], record["rank"]): record for record in map(json.loads, log.read_text().splitlines())}


def test_a_killed_sharded_fit_resumes_with_the_same_batches_and_losses(tmp_path):
    cache = tmp_path / "cache"
    whole = fit(tmp_path / "whole", tmp_path / "whole.jsonl", cache)
    assert whole.returncode == 0, whole.stderr[-3000:]
    reference = steps(tmp_path / "whole.jsonl")
    assert sorted(reference) == [(step, rank) for step in range(1, 8) for rank in (0, 1)]
    assert reference[(3, 0)]["epoch"] == 0 and reference[(6, 0)]["epoch"] == 1  # 5 clips a rank and pass

    killed = fit(tmp_path / "run", tmp_path / "run.jsonl", cache, "--trainer.callbacks.kill_at=3")
    assert killed.returncode != 0 and "Signal 9 (SIGKILL)" in killed.stderr, killed.stderr[-3000:]  # at the start of step 4, on both ranks
    assert sorted(steps(tmp_path / "run.jsonl")) == [(step, rank) for step in range(1, 4) for rank in (0, 1)]
    folder = tmp_path / "run" / "stage2" / "resume"
    assert is_sharded_checkpoint(folder / "last.ckpt") and not list(folder.glob(".*"))  # whole, nothing half-written
    meta = torch.load(folder / "last.ckpt" / "meta.pt", map_location="cpu", weights_only=True)
    positions = meta["loops"]["fit_loop"]["state_dict"]["combined_loader"][0]["positions"]
    assert [rank[0][2] for rank in positions] == [1, 1]  # step 2: each rank's reader resumes after its 2nd clip

    resumed = fit(tmp_path / "run", tmp_path / "resumed.jsonl", cache, "--ckpt_path=last")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    after = steps(tmp_path / "resumed.jsonl")
    assert sorted(after) == [(step, rank) for step in range(3, 8) for rank in (0, 1)]  # after the step-2 checkpoint
    for key, record in after.items():
        assert record["keys"] == reference[key]["keys"], key
        assert abs(record["loss"] - reference[key]["loss"]) < 1e-6, (key, record["loss"], reference[key]["loss"])
