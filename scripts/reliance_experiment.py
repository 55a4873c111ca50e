"""Does the planner use what its features hold? A fast, in-memory loop for the chain's research.

Trains the tiny Action DiT on one synthetic world seed and scores it on another, next to the
ego-status MLP, constant velocity and a ridge regression on ego status, and prints L2 at 1 / 2 /
3 s with the paired penalty of a feature derangement (i -> i + 1 over the test set) and of blank
features, each with its standard error. Features are computed once through
``ChainedPlanner.predict_step`` (frozen source, noise per sample key) and kept in memory, or in
``--store`` to rerun other variants on the same clips (their history frames are stored too)::

    python scripts/reliance_experiment.py --vae DIR --store /tmp/chain.pt            # DiT features
    python scripts/reliance_experiment.py --vae DIR --store /tmp/chain.pt --source latents --feature-norm
    python scripts/reliance_experiment.py --store /tmp/chain.pt --source pixels

``--source``: ``dit`` (the Video DiT's block features, ``--tokens``, ``--blocks``), ``latents`` (the
VAE's latents of the history frames) or ``pixels`` (16x16 patches). ``--feature-norm`` fits the
planner's own ``FeatureNormalizer``. Clips render at ``--fps`` (2 Hz: the planning view's own rate,
3.5x faster than 8 Hz) into ``--cache``. The table of docs/tiny_chain.md, section 4, came
from this loop (2048 / 512 clips, 1500 steps). ``drivelaw cache-features`` + ``fit`` + ``test``
is the same measurement through the CLI.
"""

from __future__ import annotations

import argparse
import math
import warnings
from pathlib import Path

import lightning as L
import torch

from drivelaw.data import PlanningDataModule, SyntheticData
from drivelaw.data.planning_latents import MultiAnchorPlanningView
from drivelaw.lit.baselines import BaselinePlanner
from drivelaw.lit.planner import ChainedPlanner
from drivelaw.models.action_dit import build_action_dit
from drivelaw.models.baselines import EgoStatusMLP
from drivelaw.models.feature_norm import FeatureNormalizer
from drivelaw.models.pixel_features import PixelPatchFeatures

HORIZONS = {"1s": 1, "2s": 3, "3s": 5}
"""Pose index of each horizon (8 poses at 0.5 s)."""


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vae", help="VAE folder of the Video DiT features (default: the tiny preset's random VAE)")
    p.add_argument("--video-checkpoint", help="stage-2 checkpoint whose Video DiT gives the features")
    p.add_argument("--source", choices=("dit", "latents", "pixels"), default="dit")
    p.add_argument("--tokens", choices=("all", "history", "future"), default="all")
    p.add_argument("--blocks", help="comma-separated Video DiT blocks (default all)")
    p.add_argument("--feature-norm", action="store_true", help="standardize features per token and channel")
    p.add_argument("--train-seed", type=int, default=101)
    p.add_argument("--test-seed", type=int, default=202)
    p.add_argument("--train-clips", type=int, default=2048)
    p.add_argument("--test-clips", type=int, default=512)
    p.add_argument("--fps", type=float, default=2.0)
    p.add_argument("--frames", type=int, default=12, help="frames per clip (12 at 2 Hz: 1.5 s history + 4 s future)")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--workers", type=int, default=2, help="processes rendering the synthetic clips")
    p.add_argument("--cache", default=None, help="synthetic shard cache (default $DRIVELAW_CACHE)")
    p.add_argument("--store", help="file that keeps the collected features and frames between runs")
    return p.parse_args()


def collect(model: ChainedPlanner, args, seed: int, split: str, clips: int) -> tuple[list[torch.Tensor], dict]:
    """Frozen features ``[(N, T, C)]`` and ``ego_status``, ``trajectory``, ``history`` (uint8) of a split."""
    synthetic = SyntheticData(train_scenes=clips, val_scenes=clips, test_scenes=clips, frames=args.frames, fps=args.fps,
                              width=128, height=64, seed=seed, scenes_per_shard=16, workers=args.workers)
    data = PlanningDataModule(width=128, height=64, source="synthetic", cache_dir=args.cache, batch_size=32, num_workers=1,
                              synthetic=synthetic)
    data.view = MultiAnchorPlanningView.of(data.view, anchors_per_clip=1)
    data.view.with_future_frames = False
    data.expand_examples, data.predict_split = True, split
    trainer = L.Trainer(accelerator="cpu", logger=False, enable_progress_bar=True, enable_model_summary=False)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="ChainedPlanner.predict_step: the planner is not trained")
        outputs = trainer.predict(model, datamodule=data)
    features = [torch.cat([o["features"][level] for o in outputs]) for level in range(len(outputs[0]["features"]))]
    batch = {key: torch.cat([o["batch"][key] for o in outputs]) for key in ("ego_status", "trajectory")}
    history = torch.cat([o["batch"]["history"] for o in outputs])  # (N, 3, T, H, W) in [-1, 1]
    batch["history"] = ((history.float() + 1) * 127.5).round().clamp(0, 255).to(torch.uint8)  # kept small
    return features, batch


def history_latents(model: ChainedPlanner, history: torch.Tensor) -> list[torch.Tensor]:
    """The VAE's normalized latents of uint8 history frames ``(N, 3, T, H, W)`` as tokens ``[(N, T*h*w, C)]``."""
    out = []
    with torch.no_grad():
        for start in range(0, len(history), 64):
            frames = history[start : start + 64].float() / 127.5 - 1
            out.append(model.features.encode_history(frames).flatten(2).transpose(1, 2))
    return [torch.cat(out)]


def train_planner(model: ChainedPlanner, features, batch, args) -> None:
    model.normalizer.fit(batch["trajectory"])
    if model.feature_normalizer is not None:
        model.feature_normalizer.fit([features])
    parameters = [p for p in model.action_dit.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(parameters, lr=args.lr, weight_decay=1e-5)
    generator = torch.Generator().manual_seed(0)
    model.train()
    for step in range(args.steps):
        index = torch.randint(len(batch["trajectory"]), (args.batch_size,), generator=generator)
        picked = {"trajectory": batch["trajectory"][index], "ego_status": batch["ego_status"][index]}
        loss = model.action_loss(picked, [f[index].float() for f in features], generator)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(parameters, 1.0)
        optimizer.step()
        if step % 500 == 0:
            print(f"step {step}: action loss {loss.item():.4f}", flush=True)
    model.eval()


def plan(model: ChainedPlanner, features, ego_status) -> torch.Tensor:
    out = []
    for start in range(0, len(ego_status), 64):
        chunk = [f[start : start + 64].float() for f in features]
        out.append(model.plan({"ego_status": ego_status[start : start + 64]}, features=chunk, generator=torch.Generator().manual_seed(0)))
    return torch.cat(out)


def errors(plans: torch.Tensor, truth: torch.Tensor, index: int) -> torch.Tensor:
    return (plans[:, index, :2] - truth[:, index, :2]).norm(dim=-1)  # (N,) metres


def ego_mlp_plans(train: dict, test: dict, args) -> torch.Tensor:
    torch.manual_seed(0)
    mlp = EgoStatusMLP()
    optimizer = torch.optim.AdamW(mlp.parameters(), lr=args.lr, weight_decay=1e-5)
    generator = torch.Generator().manual_seed(1)
    for _ in range(args.steps):
        index = torch.randint(len(train["trajectory"]), (args.batch_size,), generator=generator)
        loss = mlp.loss({"ego_status": train["ego_status"][index], "trajectory": train["trajectory"][index]})
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        return mlp.plan({"ego_status": test["ego_status"]})


def ridge_plans(train: dict, test: dict, alpha: float = 1e-3) -> torch.Tensor:
    design = torch.cat([train["ego_status"], torch.ones(len(train["ego_status"]), 1)], 1)
    targets = train["trajectory"].flatten(1)
    weights = torch.linalg.solve(design.T @ design + alpha * torch.eye(design.shape[1]), design.T @ targets)
    return (torch.cat([test["ego_status"], torch.ones(len(test["ego_status"]), 1)], 1) @ weights).view_as(test["trajectory"])


def main() -> None:
    args = parse_args()
    torch.manual_seed(0)
    model = ChainedPlanner(
        preset="tiny", video_mode="frozen", vae=args.vae, video_checkpoint=args.video_checkpoint, action_noise_scale=0.0,
        feature_tokens=args.tokens, feature_blocks=[int(b) for b in args.blocks.split(",")] if args.blocks else None,
        feature_norm=args.feature_norm,
    )
    if args.store and Path(args.store).is_file():
        features_train, train, features_test, test = torch.load(args.store, weights_only=True)
        # fewer training clips than were stored: the first ones (a learning curve on the same clips)
        features_train = [f[: args.train_clips] for f in features_train]
        train = {key: value[: args.train_clips] for key, value in train.items()}
    else:
        features_train, train = collect(model, args, args.train_seed, "train", args.train_clips)
        features_test, test = collect(model, args, args.test_seed, "test", args.test_clips)
        if args.store:
            torch.save((features_train, train, features_test, test), args.store)
    if args.source != "dit":  # another feature source on the same clips: a one-level Action DiT for it
        if args.source == "latents":
            features_train, features_test = history_latents(model, train["history"]), history_latents(model, test["history"])
        else:
            pixels = PixelPatchFeatures()
            features_train = pixels(train["history"].float() / 127.5 - 1)
            features_test = pixels(test["history"].float() / 127.5 - 1)
        model.action_dit = build_action_dit("tiny", feature_dims=(features_train[0].shape[-1],))
        model.feature_normalizer = FeatureNormalizer(1) if args.feature_norm else None
    print(f"features: {[tuple(f.shape) for f in features_train]} train, {len(test['trajectory'])} test samples")
    train_planner(model, features_train, train, args)

    truth, count = test["trajectory"], len(test["trajectory"])
    base = plan(model, features_test, test["ego_status"])
    shifted = (torch.arange(count) + 1) % count
    rows = {
        "planner": base,
        "ego-status MLP": ego_mlp_plans(train, test, args),
        "ego ridge": ridge_plans(train, test),
        "constant velocity": BaselinePlanner(kind="constant_velocity").plan(test),
    }
    print("L2 (m)            " + "  ".join(f"{h:>5}" for h in HORIZONS))
    for name, plans in rows.items():
        print(f"{name:<18}" + "  ".join(f"{errors(plans, truth, i).mean().item():5.3f}" for i in HORIZONS.values()))
    for name, features in (("deranged", [f[shifted] for f in features_test]), ("blank", model.blank_features(features_test))):
        penalty = errors(plan(model, features, test["ego_status"]), truth, 5) - errors(base, truth, 5)
        print(f"{name} features, L2 3 s penalty: {penalty.mean().item():+.3f} +- {penalty.std().item() / math.sqrt(count):.3f} m")


if __name__ == "__main__":
    main()
