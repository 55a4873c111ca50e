"""DriveLaW-Act on the tiny presets, side by side in one run:

(a) plans/s with the Video DiT features computed once and buffered for all action steps, next
    to recomputing them at every action step (what public implementations do);
(b) stage-3 training steps/s from feature shards (``drivelaw cache-features``, frozen DiT, no DiT
    in the loop) next to the same training with the DiT online;
(c) stage-3 training steps/s with the Video DiT training (``video_mode: isolated``) from
    planning-latent shards (``drivelaw preprocess`` with the stage-3 config: no VAE or T5 in the
    loop) next to the same training from clip shards;
(d) the paper-preset Action DiT's plan (5 Euler steps on fixed features): cross-attention keys and
    values projected once per plan next to projected at every step (the 28 x 2048-d feature
    levels' projections dominate a plan once the features exist);
(e) ``drivelaw cache-features``' feature pass: the batch's examples in one DiT pass (now) next to
    one example at a time (before), each with its keyed future noise.

The tiny models use random VAEs (``vae: null``): these are rates, not learning.

    python benchmarks/planner.py --batch 8 --train-steps 20
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch

from drivelaw.data import PlanningDataModule, SyntheticData
from drivelaw.lit.planner import ChainedPlanner


def planning_batch(batch_size: int, width: int, height: int, cache: str) -> tuple[PlanningDataModule, dict]:
    data = PlanningDataModule(
        width=width, height=height, source="synthetic", cache_dir=cache, batch_size=batch_size, num_workers=0,
        synthetic=SyntheticData(train_scenes=2 * batch_size, val_scenes=batch_size, frames=49, width=width, height=height),
    )
    data.prepare_data()
    data.setup("validate")
    return data, next(iter(data.val_dataloader()))


def plans_per_second(model: ChainedPlanner, batch: dict, reuse: bool, repeats: int) -> float:
    model.plan(batch, reuse_features=reuse)  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        model.plan(batch, reuse_features=reuse)
    return repeats * len(batch["key"]) / (time.perf_counter() - start)


def training_steps_per_second(model: ChainedPlanner, data, steps: int) -> float:
    """Optimizer steps/s of ``steps`` training steps (timed after the first, which warms up)."""
    import lightning as L

    class Timer(L.Callback):
        def on_train_batch_start(self, trainer, *args):
            if trainer.global_step == 1:
                self.start = time.perf_counter()

    timer = Timer()
    trainer = L.Trainer(max_steps=steps + 1, accelerator="cpu", logger=False, enable_checkpointing=False,
                        limit_val_batches=0, enable_progress_bar=False, enable_model_summary=False, callbacks=[timer])
    trainer.fit(model, datamodule=data)
    return steps / (time.perf_counter() - timer.start)


TRAIN_SCENES, VAL_SCENES, FRAMES = 32, 4, 49
"""The synthetic split that (b) and (c) train on, given to the configs and to the DataModules alike."""


def tiny_training_rates(video_mode: str, datas: tuple, steps: int) -> tuple[float, ...]:
    """Training steps/s of a fresh tiny ``ChainedPlanner`` in ``video_mode`` on each data module."""
    return tuple(
        training_steps_per_second(ChainedPlanner(preset="tiny", video_mode=video_mode, sampling_steps=30, normalizer_batches=1), data, steps)
        for data in datas
    )


def synthetic_overrides(args, cache: str) -> list[str]:
    """Config overrides that point stage3 + tiny at the benchmark's synthetic split."""
    return [
        f"--data.init_args.cache_dir={cache}",
        f"--data.init_args.width={args.width}", f"--data.init_args.height={args.height}",
        f"--data.init_args.synthetic.train_scenes={TRAIN_SCENES}", f"--data.init_args.synthetic.val_scenes={VAL_SCENES}",
        f"--data.init_args.synthetic.frames={FRAMES}", f"--data.init_args.synthetic.width={args.width}",
        f"--data.init_args.synthetic.height={args.height}",
    ]  # fmt: skip


def synthetic_planning_data(args, cache: str, with_future_frames: bool = False) -> PlanningDataModule:
    """The same split read from clips, as an online stage-3 run reads it."""
    return PlanningDataModule(
        width=args.width, height=args.height, source="synthetic", cache_dir=cache, batch_size=args.batch, num_workers=0,
        with_future_frames=with_future_frames,
        synthetic=SyntheticData(train_scenes=TRAIN_SCENES, val_scenes=VAL_SCENES, frames=FRAMES, width=args.width, height=args.height),
    )  # fmt: skip


def feature_shard_training(args, cache: str) -> tuple[float, float]:
    """(steps/s from feature shards, steps/s with the DiT online) for the frozen tiny planner."""
    from pathlib import Path

    from drivelaw.commands.cache_features import cache_features_main
    from drivelaw.data import FeatureDataModule

    configs = Path(__file__).parents[1] / "configs"
    synthetic = synthetic_overrides(args, cache) + ["--data.init_args.num_workers=0", f"--data.init_args.batch_size={args.batch}",
                                                    "--model.init_args.vae=null"]  # fmt: skip
    out = Path(cache) / "features"
    status = cache_features_main([
        "--config", str(configs / "stage3.yaml"), "--config", str(configs / "ablations" / "video_mode_frozen.yaml"),
        "--config", str(configs / "tiny.yaml"), "--out", str(out), "--split", "train", "--dtype", "float32", *synthetic,
    ])
    if status != 0:
        raise RuntimeError("drivelaw cache-features failed")
    online_data = synthetic_planning_data(args, cache)
    shard_data = FeatureDataModule(train_shards=[str(out / "train-features-*.tar")], batch_size=args.batch, num_workers=0)
    return tiny_training_rates("frozen", (shard_data, online_data), args.train_steps)


def planning_latent_training(args, cache: str) -> tuple[float, float]:
    """(steps/s from planning-latent shards, steps/s from clips) for the isolated tiny planner."""
    from pathlib import Path

    from drivelaw.commands.preprocess import preprocess_main
    from drivelaw.data import PlanningLatentDataModule

    configs = Path(__file__).parents[1] / "configs"
    out = Path(cache) / "planlatents"
    status = preprocess_main([
        "--config", str(configs / "stage3.yaml"), "--config", str(configs / "tiny.yaml"), "--out", str(out),
        "--split", "train", "--num-workers", "0", "--model.init_args.vae=null", *synthetic_overrides(args, cache),
    ])  # fmt: skip
    if status != 0:
        raise RuntimeError("drivelaw preprocess (stage 3) failed")
    clip_data = synthetic_planning_data(args, cache, with_future_frames=True)
    latent_data = PlanningLatentDataModule(train_shards=[str(out / "train-planlatents-*.tar")], batch_size=args.batch, num_workers=0)
    return tiny_training_rates("isolated", (latent_data, clip_data), args.train_steps)


def action_dit_plan_seconds(tokens: int, batch: int, steps: int, repeats: int) -> tuple[float, float]:
    """(s per plan with keys/values projected once, s per plan projecting them at every step) for the
    paper-preset Action DiT on random features of ``tokens`` tokens per level."""
    from drivelaw.models.action_dit import build_action_dit

    model = build_action_dit("paper").eval()
    config = model.config
    features = [torch.randn(batch, tokens, dim) for dim in config.feature_dims]
    ego = torch.zeros(batch, config.context_dim)

    def plan(project_once: bool) -> None:
        actions = torch.randn(batch, config.horizon, config.pose_dim)
        projected = model.project_features(features) if project_once else None
        for index in range(steps):
            t = torch.full((batch,), 1.0 - index / steps)
            if project_once:
                velocity = model(actions, t, ego, projected=projected)
            else:
                velocity = model(actions, t, ego, features)
            actions = actions - velocity / steps

    timings = []
    with torch.no_grad():
        for project_once in (True, False):
            plan(project_once)  # warm-up
            start = time.perf_counter()
            for _ in range(repeats):
                plan(project_once)
            timings.append((time.perf_counter() - start) / repeats)
    return timings[0], timings[1]


def cache_pass_seconds(model: ChainedPlanner, batch: dict, repeats: int) -> tuple[float, float]:
    """(s per batch computing the batch's keyed features at once, s per batch one example at a time)."""
    keys = list(batch["key"])
    rows = [{name: value[row : row + 1] for name, value in batch.items()} for row in range(len(keys))]

    def batched() -> None:
        model.compute_features(batch, keyed=True)

    def one_by_one() -> None:
        for row in rows:
            model.compute_features(row, keyed=True)

    timings = []
    with torch.no_grad():
        for run in (batched, one_by_one):
            run()  # warm-up
            start = time.perf_counter()
            for _ in range(repeats):
                run()
            timings.append((time.perf_counter() - start) / repeats)
    return timings[0], timings[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--train-steps", type=int, default=20, help="timed training steps for (b)")
    parser.add_argument("--action-tokens", type=int, default=192, help="feature tokens per level for (d)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cache = tempfile.mkdtemp(prefix="drivelaw-bench-")
    _, batch = planning_batch(args.batch, args.width, args.height, cache)

    model = ChainedPlanner(preset="tiny", video_mode="frozen", sampling_steps=30).eval()
    model.normalizer.fit(batch["trajectory"])
    buffered = plans_per_second(model, batch, reuse=True, repeats=args.repeats)
    rerun = plans_per_second(model, batch, reuse=False, repeats=args.repeats)
    print(f"\n(a) tiny planner, {args.width}x{args.height} history, batch {args.batch}, {model.hparams.action_steps} action steps")
    print(f"{'':<34} {'plans/s':>9}")
    print(f"{'features buffered (one DiT pass)':<34} {buffered:9.2f}")
    print(f"{'DiT rerun at every action step':<34} {rerun:9.2f}")
    print(f"ratio buffered / rerun: {buffered / rerun:.2f}")

    from_shards, online = feature_shard_training(args, cache)
    print(f"\n(b) tiny stage 3 (frozen Video DiT), batch {args.batch}, {args.train_steps} timed steps")
    print(f"{'':<34} {'steps/s':>9}")
    print(f"{'from feature shards (no DiT)':<34} {from_shards:9.2f}")
    print(f"{'DiT online (VAE + T5 + DiT pass)':<34} {online:9.2f}")
    print(f"ratio shards / online: {from_shards / online:.2f}")

    from_latents, from_clips = planning_latent_training(args, cache)
    print(f"\n(c) tiny stage 3 (isolated: the Video DiT trains), batch {args.batch}, {args.train_steps} timed steps")
    print(f"{'':<34} {'steps/s':>9}")
    print(f"{'from planning-latent shards':<34} {from_latents:9.2f}")
    print(f"{'from clips (decode + VAE + T5)':<34} {from_clips:9.2f}")
    print(f"ratio latents / clips: {from_latents / from_clips:.2f}")

    once, every = action_dit_plan_seconds(args.action_tokens, batch=1, steps=5, repeats=max(1, args.repeats // 2))
    print(f"\n(d) paper Action DiT (28 blocks, 28 x 2048-d levels of {args.action_tokens} tokens), batch 1, 5 action steps")
    print(f"{'':<34} {'s/plan':>9}")
    print(f"{'keys/values projected once':<34} {once:9.3f}")
    print(f"{'projected at every step':<34} {every:9.3f}")
    print(f"ratio every / once: {every / once:.2f}")

    together, alone = cache_pass_seconds(model, batch, args.repeats)
    print(f"\n(e) cache-features pass, tiny frozen DiT, {args.width}x{args.height} history, batch {args.batch}")
    print(f"{'':<34} {'s/batch':>9}")
    print(f"{'batched (one DiT pass)':<34} {together:9.3f}")
    print(f"{'one example at a time':<34} {alone:9.3f}")
    print(f"ratio one-at-a-time / batched: {alone / together:.2f}")


if __name__ == "__main__":
    main()
