"""Clips and shards that tests build by hand: exact kinematics, no synthetic world involved."""

from __future__ import annotations

import io
import os
import sys
import tarfile
from pathlib import Path

import numpy as np

from drivelaw.data.ego import driving_commands
from drivelaw.data.schema import SCHEMA
from drivelaw.data.video_codec import encode_mp4
from drivelaw.data.writer import encode_clip_sample, tar_writer


def arc_ego(num_frames: int, fps: float, speed: float, yaw_rate: float = 0.0, start=(10.0, -5.0, 0.3)) -> np.ndarray:
    """Ego rows ``[T, 8]`` of a car at constant ``speed`` (m/s) and ``yaw_rate`` (rad/s)."""
    t = np.arange(num_frames) / fps
    x0, y0, yaw0 = start
    yaw = yaw0 + yaw_rate * t
    if abs(yaw_rate) < 1e-9:
        x, y = x0 + speed * t * np.cos(yaw0), y0 + speed * t * np.sin(yaw0)
    else:
        radius = speed / yaw_rate
        x = x0 + radius * (np.sin(yaw) - np.sin(yaw0))
        y = y0 - radius * (np.cos(yaw) - np.cos(yaw0))
    ego = np.zeros((num_frames, 8), np.float32)
    ego[:, 0], ego[:, 1], ego[:, 2] = x, y, yaw
    ego[:, 3] = speed
    ego[:, 6] = speed * yaw_rate
    ego[:, 7] = yaw_rate
    return ego


def clip_frames(num_frames: int, width: int, height: int, seed: int = 0) -> np.ndarray:
    """A moving gradient with a bright square, RGB ``uint8 [T, H, W, 3]``."""
    rng = np.random.default_rng(seed)
    base = np.zeros((height, width, 3), np.uint8)
    base[..., 0] = np.linspace(0, 255, width)[None, :]
    base[..., 2] = np.linspace(255, 0, height)[:, None]
    frames = np.repeat(base[None], num_frames, axis=0)
    top = int(rng.integers(0, height // 2))
    for i in range(num_frames):
        left = (i * 3) % max(1, width - 8)
        frames[i, top : top + 8, left : left + 8] = 255
    return frames


def make_clip_sample(
    key: str = "clip-000",
    num_frames: int = 49,
    fps: float = 8.0,
    width: int = 64,
    height: int = 32,
    speed: float = 8.0,
    yaw_rate: float = 0.0,
    split: str = "train",
    with_agents: bool = True,
    seed: int = 0,
) -> dict:
    ego = arc_ego(num_frames, fps, speed, yaw_rate)
    timestamps = [round(i * 1e6 / fps) for i in range(num_frames)]
    meta = {
        "schema": SCHEMA,
        "source": "handmade",
        "scene": key,
        "split": split,
        "fps": fps,
        "width": width,
        "height": height,
        "num_frames": num_frames,
        "timestamps_us": timestamps,
        "command": [int(c) for c in driving_commands(ego, np.asarray(timestamps))],
        "camera": {"name": "CAM_FRONT", "intrinsics": [[width, 0, width / 2], [0, width, height / 2], [0, 0, 1]]},
    }
    agents = None
    if with_agents:
        agents = np.zeros((num_frames, 2, 8), np.float32)
        agents[:, 0] = [1, 0, 0, 0, 4.5, 1.9, 0, 0]
        agents[:, 0, 1:3] = ego[:, :2] + 30.0
    map_data = {"drivable_area": [[[-100, -100], [100, -100], [100, 100], [-100, 100]]], "lane_centerlines": [[[0, 0], [50, 0]]]}
    return encode_clip_sample(key, meta, encode_mp4(clip_frames(num_frames, width, height, seed), fps), ego, agents, map_data)


def write_shard(path: Path, samples: list[dict]) -> Path:
    with tar_writer(str(path)) as writer:
        for sample in samples:
            writer.write(sample)
    return path


def write_clip_shards(folder: Path, shards: int, per_shard: int, **clip_kwargs) -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in range(shards):
        samples = [make_clip_sample(f"clip-{s:02d}-{i:03d}", seed=s * 100 + i, **clip_kwargs) for i in range(per_shard)]
        paths.append(str(write_shard(folder / f"train-handmade-{s:06d}.tar", samples)))
    return paths


def raw_tar_bytes(members: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buffer.getvalue()


def subprocess_env() -> dict[str, str]:
    """The environment of a test's ``drivelaw`` / torchrun subprocess: one thread a process (2 ranks
    on 2 cores), W&B offline, and this folder importable (``step_log.StepLog`` and the workers)."""
    tests = str(Path(__file__).parent)
    return {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline",
            "PYTHONPATH": os.pathsep.join([tests, os.environ.get("PYTHONPATH", "")])}  # fmt: skip


def drivelaw_command(*args: str, processes: int = 1) -> list[str]:
    """The ``drivelaw`` command line with ``args``; with ``processes > 1`` started by torchrun, which
    starts every rank at once. (With ``--trainer.devices=N`` alone Lightning starts rank 1 only once
    rank 0 has imported the stack, parsed and built its model, so a 2-process start pays that twice
    in a row: 37-40 s against 28 s for a tiny resume fit on 2 cores. ``test_ddp_stage2_fit_...`` and
    ``test_fsdp_stage0_...`` keep Lightning's own launcher covered.)"""
    drivelaw = str(Path(sys.executable).with_name("drivelaw"))
    if processes == 1:
        return [drivelaw, *args]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}", drivelaw, *args]


def tiny_clip_overrides(train_scenes: int = 4, val_scenes: int = 2) -> list[str]:
    """LightningCLI overrides that shrink the tiny overlay for plumbing tests of the video stages:
    64x32 synthetic clips of 33 frames, 2 scenes a shard, 2 sampling steps, no progress bar and a
    random VAE (the pictures are ``tests/test_tiny_chain_slow.py``'s job)."""
    return [
        "--trainer.enable_progress_bar=false",
        "--data.init_args.width=64",
        "--data.init_args.height=32",
        f"--data.init_args.synthetic.train_scenes={train_scenes}",
        f"--data.init_args.synthetic.val_scenes={val_scenes}",
        "--data.init_args.synthetic.frames=33",
        "--data.init_args.synthetic.width=64",
        "--data.init_args.synthetic.height=32",
        "--data.init_args.synthetic.scenes_per_shard=2",
        "--model.init_args.sampling_steps=2",
        "--model.init_args.vae=null",
    ]


def tiny_planning_batch(folder: Path) -> dict:
    """One training batch of 2 planning samples (64 x 32 frames with their future frames) from clip
    shards written into ``folder``."""
    from drivelaw.data import PlanningDataModule

    shards = write_clip_shards(folder, shards=1, per_shard=2, num_frames=49, width=64, height=32)
    dm = PlanningDataModule(width=64, height=32, with_future_frames=True, train_shards=shards, batch_size=2, num_workers=0)
    dm.setup("fit")
    return next(iter(dm.train_dataloader()))


def tiny_planner(video_mode: str = "isolated", **kwargs):
    """A tiny ChainedPlanner with trajectory statistics fitted on random poses (no normalizer pass)."""
    import torch

    from drivelaw.lit.planner import ChainedPlanner

    model = ChainedPlanner(preset="tiny", video_mode=video_mode, normalizer_batches=1, sampling_steps=10, **kwargs)
    model.normalizer.fit(torch.randn(16, 8, 3) * torch.tensor([10.0, 1.0, 0.1]))
    return model


def save_tiny_planner_checkpoint(path: Path) -> Path:
    """A tiny frozen-video ChainedPlanner with fitted trajectory statistics, saved by Lightning, with
    the planning data module's hyperparameters (64 x 32 frames, 4 at 2 Hz, 8 poses at 2 Hz)."""
    import lightning as L
    import torch

    from drivelaw.lit.planner import ChainedPlanner

    model = ChainedPlanner(preset="tiny", video_mode="frozen", sampling_steps=10)
    model.normalizer.fit(torch.randn(32, 8, 3) * torch.tensor([10.0, 1.0, 0.1]) + torch.tensor([20.0, 0.0, 0.0]))
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(model)
    trainer.save_checkpoint(path)
    state = torch.load(path, weights_only=False)
    state["datamodule_hyper_parameters"] = {"width": 64, "height": 32, "history_frames": 4, "history_rate_hz": 2.0,
                                            "future_poses": 8, "future_rate_hz": 2.0}
    torch.save(state, path)
    return path
