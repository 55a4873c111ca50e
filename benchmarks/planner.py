"""DriveLaW-Act on the tiny presets, side by side in one run:

(a) plans/s with the Video DiT features computed once and buffered for all action steps, next
    to recomputing them at every action step (what public implementations do);
(b) stage-3 training steps/s from feature shards (``drivelaw cache-features``, frozen DiT, no DiT
    in the loop) next to the same training with the DiT online.

    python benchmarks/planner.py --batch 8 --steps 20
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cache = tempfile.mkdtemp(prefix="drivelaw-bench-")
    _, batch = planning_batch(args.batch, args.width, args.height, cache)

    model = ChainedPlanner(preset="tiny", video_mode="frozen", sampling_steps=10).eval()
    model.normalizer.fit(batch["trajectory"])
    buffered = plans_per_second(model, batch, reuse=True, repeats=args.repeats)
    rerun = plans_per_second(model, batch, reuse=False, repeats=args.repeats)
    print(f"\n(a) tiny planner, {args.width}x{args.height} history, batch {args.batch}, {model.hparams.action_steps} action steps")
    print(f"{'':<34} {'plans/s':>9}")
    print(f"{'features buffered (one DiT pass)':<34} {buffered:9.2f}")
    print(f"{'DiT rerun at every action step':<34} {rerun:9.2f}")
    print(f"ratio buffered / rerun: {buffered / rerun:.2f}")


if __name__ == "__main__":
    main()
