"""Does a VAE keep the objects? Reconstruction PSNR on the synthetic world's vehicles, signals and
stop lines, against what keeping only each k x k cell's mean colour would score.

    python scripts/vae_objects.py --vae "$DRIVELAW_CACHE/vae/tiny-<digest>" [--vae DIR ...] [--scenes 32] [--png grid.png]

Scores held-out clips of ``vae: synthetic``'s own data (its val split, re-rendered with object
labels: ``drivelaw.lit.vae_objects``), as whole clips and frame by frame (how the planner's
feature source encodes the history frames). The reference rows: the mp4 codec of the shards (the
VAE never sees better than that) and k x k box means upsampled bilinearly (a VAE whose 16 x 16
latent cells keep only their mean colour scores the k = 16 row). ``--png`` writes the anchor frame
of a red light, a lead car, a crossing car and a curve (day, clear) beside each VAE's
reconstruction of it.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F

from drivelaw.data.synth.events import EVENT_SCENARIOS, EventMix
from drivelaw.data.synth.render import OBJECT_CLASSES
from drivelaw.data.synth.scene import make_scene
from drivelaw.lit.vae_cache import SyntheticVAE
from drivelaw.lit.vae_objects import labelled_clips, reconstruct, region_psnr, to_model
from drivelaw.models.build import build_video_models

REGIONS = ("frame", "objects", *OBJECT_CLASSES)


def box_means(video: torch.Tensor, cell: int) -> torch.Tensor:
    """Each frame of ``(N, 3, T, H, W)`` as its ``cell`` x ``cell`` means, upsampled bilinearly."""
    n, channels, frames, height, width = video.shape
    flat = video.transpose(1, 2).reshape(n * frames, channels, height, width)
    blurred = F.interpolate(F.avg_pool2d(flat, cell), size=(height, width), mode="bilinear", align_corners=False)
    return blurred.reshape(n, frames, channels, height, width).transpose(1, 2)


def row(name: str, psnr: dict) -> str:
    cells = [("-" if psnr[region] is None else f"{psnr[region]:.1f}") for region in REGIONS]
    return f"| {name} | " + " | ".join(cells) + " |"


def event_frames(width: int, height: int) -> np.ndarray:
    """Frame 3 (the 2 Hz anchor) of one day / clear clip per event kind ``uint8 [K, H, W, 3]``."""
    frames = []
    for offset, kind in enumerate(EVENT_SCENARIOS):
        mix = EventMix(**{name: float(name == kind) for name in EVENT_SCENARIOS})
        scene = make_scene(1000 + offset, 12, 2.0, width, height, events=mix, scenario={"variant": "day", "weather": "clear"})
        frames.append(scene.frames[3])
    return np.stack(frames)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vae", action="append", required=True, help="a diffusers VAE folder (repeat to compare)")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--scenes", type=int, default=32, help="held-out clips (the recipe's val split, extended)")
    p.add_argument("--png", help="write anchor frames | reconstructions here")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    data = replace(SyntheticVAE().data, val_scenes=args.scenes)
    rendered, coded, labels = labelled_clips(data)
    target, labels = to_model(coded), torch.from_numpy(labels)
    share = {name: float((labels == i + 1).float().mean()) for i, name in enumerate(OBJECT_CLASSES)}
    print(f"{args.scenes} clips of {tuple(coded.shape[1:4])}; share of pixels: " + ", ".join(f"{k} {v:.2%}" for k, v in share.items()))
    print("| PSNR (dB) | " + " | ".join(REGIONS) + " |\n" + "|---" * (len(REGIONS) + 1) + "|")
    print(row("mp4 codec of the shards", region_psnr(target, to_model(rendered), labels)))
    for cell in (4, 8, 16):
        print(row(f"{cell} x {cell} cell means", region_psnr(box_means(target, cell), target, labels)))
    vaes = [build_video_models(args.preset, None, seed=0, vae=folder).vae for folder in args.vae]
    for folder, vae in zip(args.vae, vaes):
        for single in (False, True):
            psnr = region_psnr(reconstruct(vae, target, single_frames=single), target, labels)
            print(row(f"{folder} ({'frame by frame' if single else 'clips'})", psnr))

    if args.png:
        import cv2

        anchors = event_frames(coded.shape[3], coded.shape[2])
        video = to_model(anchors[:, None])
        columns = [anchors] + [
            ((reconstruct(vae, video)[:, :, 0].permute(0, 2, 3, 1).numpy() + 1) * 127.5).round().astype(np.uint8) for vae in vaes
        ]
        grid = np.concatenate([np.concatenate(list(column), axis=0) for column in columns], axis=1)
        cv2.imwrite(args.png, cv2.resize(grid[..., ::-1], None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST))
        print("wrote", args.png, "(rows:", ", ".join(EVENT_SCENARIOS) + "; columns: anchor frame, then each --vae)")


if __name__ == "__main__":
    main()
