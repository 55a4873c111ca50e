"""Seconds per generated frame of the tiny video model: plain sampling, noise reinjection (both
x0 estimates) and hybrid decoding, side by side in one run, with the ratios to plain sampling.

    python benchmarks/video_sampling.py --steps 30 --frames 33 --width 256 --height 128
"""

from __future__ import annotations

import argparse
import time

import torch

from drivelaw.callbacks import NoiseReinjection
from drivelaw.lit.video import VideoWorldModel


def seconds_per_frame(model: VideoWorldModel, batch: dict, steps: int, repeats: int, generated_frames: int) -> tuple[float, int]:
    model.generate(batch, steps=steps, generator=torch.Generator().manual_seed(0))  # warm-up
    start = time.perf_counter()
    for repeat in range(repeats):
        out = model.generate(batch, steps=steps, generator=torch.Generator().manual_seed(repeat))
    elapsed = (time.perf_counter() - start) / repeats
    return elapsed / (generated_frames * len(batch["key"])), out["dit_calls"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--frames", type=int, default=33, help="clip frames (8k+1), of which 9 condition")
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 keeps the ratios stable)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    batch = {
        "video": torch.rand(1, 3, args.frames, args.height, args.width) * 2 - 1,
        "prompt": ["A dashboard camera view, moving at moderate speed with steady motion."],
        "key": ["bench"],
        "fps": 8.0,
    }
    history = 9
    generated = args.frames - history
    variants = {
        "plain": dict(),
        "reinjection (extra_pass)": dict(reinjection="extra_pass"),
        "reinjection (previous_step)": dict(reinjection="previous_step"),
        "hybrid decoding (t1=0.05)": dict(hybrid_t1=0.05),
    }
    rows = []
    for name, variant in variants.items():
        model = VideoWorldModel(preset="tiny", history_frames=history, hybrid_t1=variant.get("hybrid_t1")).eval()
        if "reinjection" in variant:
            NoiseReinjection(beta=1.0, strength=0.3, steps=3, x0_from=variant["reinjection"]).install(model)
        seconds, dit_calls = seconds_per_frame(model, batch, args.steps, args.repeats, generated)
        rows.append((name, seconds, dit_calls))

    print(f"\ntiny preset, {args.width}x{args.height}, {args.frames} frames ({history} conditioning), "
          f"{args.steps} steps, {args.threads} thread(s)")
    print(f"{'variant':<30} {'s/frame':>9} {'DiT calls':>10} {'x plain':>8}")
    plain = rows[0][1]
    for name, seconds, dit_calls in rows:
        print(f"{name:<30} {seconds:9.4f} {dit_calls:10d} {seconds / plain:8.2f}")


if __name__ == "__main__":
    main()
