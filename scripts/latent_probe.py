"""Do a VAE's latents know where the vehicles are, even where its decoder draws an empty road?

    python scripts/latent_probe.py --vae "$DRIVELAW_CACHE/vae/tiny-<digest>" [--vae DIR ...] [--vae random] [--scenes 256]

Renders ``--scenes`` held-out clips of ``vae: synthetic``'s own data with their object labels
(``drivelaw.lit.vae_objects``), encodes every frame on its own (as the planner's history frames are
encoded) and trains a small MLP probe, per latent cell, to tell how much of the cell's patch (16 x 16
pixels in the tiny preset) shows a vehicle (and any object). It prints the probe's R^2 on the last fifth of the clips,
measured against the per-position mean (0: the probe knows no more than where objects usually
are), for the latent cell (64 numbers), the cell's raw pixels (768: what a lossless encoder would
give) and its mean colour (3: what a blur keeps).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import torch

from drivelaw.lit.vae_cache import SyntheticVAE
from drivelaw.lit.vae_objects import as_single_frames, labelled_clips, to_model
from drivelaw.models.build import build_video_models
from drivelaw.models.pixel_features import PixelPatchFeatures


def cell_share(mask: torch.Tensor, cell: int) -> torch.Tensor:
    """``(F, H, W)`` bool -> the share of each ``cell`` x ``cell`` patch's pixels that are set ``(F, h * w)``."""
    frames, height, width = mask.shape
    return mask.float().reshape(frames, height // cell, cell, width // cell, cell).mean((2, 4)).flatten(1)


def probe_r2(features: torch.Tensor, target: torch.Tensor, train: torch.Tensor, steps: int = 1500) -> float:
    """R^2 on the held-out rows of a 2-layer MLP probe from ``features`` ``(F, cells, D)`` (plus the
    cell's position) to ``target`` ``(F, cells)``, relative to the per-position mean; ``train``
    ``(F,)`` marks the training frames."""
    frames, cells, _ = features.shape
    position = torch.eye(cells).expand(frames, cells, cells)
    x = torch.cat([features, position], -1).reshape(frames * cells, -1).float()
    x = (x - x.mean(0)) / x.std(0).clamp_min(1e-4)
    y = target.reshape(-1, 1).float()
    rows = train.repeat_interleave(cells)
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.GELU(), torch.nn.Linear(256, 256), torch.nn.GELU(),
                              torch.nn.Linear(256, 1))
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    x_train, y_train = x[rows], y[rows]
    for _ in range(steps):
        batch = torch.randint(0, len(x_train), (512,))
        loss = (net(x_train[batch]) - y_train[batch]).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        error = (net(x[~rows]) - y[~rows]).pow(2).sum()
    per_position = y[rows].reshape(-1, cells).mean(0)  # (cells,)
    baseline = (y[~rows].reshape(-1, cells) - per_position).pow(2).sum()
    return float(1 - error / baseline)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vae", action="append", required=True,
                   help="a diffusers VAE folder (repeat to compare); 'random': the preset's untrained VAE, the control")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--scenes", type=int, default=256, help="held-out clips (the recipe's val split, extended)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    vaes = {folder: build_video_models(args.preset, None, seed=0, vae=None if folder == "random" else folder).vae for folder in args.vae}
    cell = next(iter(vaes.values())).spatial_compression  # pixels per latent cell side (16 for the tiny preset)
    _, coded, labels = labelled_clips(replace(SyntheticVAE().data, val_scenes=args.scenes))
    video = to_model(coded)  # (N, 3, T, H, W)
    n, channels, length, height, width = video.shape
    frames = as_single_frames(video)  # (N * T, 3, 1, H, W)
    labels = torch.from_numpy(labels).reshape(n * length, height, width)
    targets = {"vehicle": cell_share(labels == 1, cell), "objects": cell_share(labels > 0, cell)}
    train = torch.arange(n).repeat_interleave(length) < int(0.8 * n)
    patches = PixelPatchFeatures(cell)(frames)[0]  # (F, cells, 3 * cell * cell)
    sources = {"the cell's mean colour (3)": patches.reshape(*patches.shape[:2], channels, -1).mean(-1),
               f"the cell's raw pixels ({patches.shape[-1]})": patches}
    for folder, vae in vaes.items():
        with torch.no_grad():
            latents = torch.cat([vae.encode(frames[i : i + 64]) for i in range(0, len(frames), 64)])  # (F, C, 1, h, w)
        sources[f"{folder}: latent cell ({latents.shape[1]})"] = latents[:, :, 0].flatten(2).transpose(1, 2)
    print(f"{n} clips x {length} frames; probe R^2 over the per-position mean, held-out fifth")
    print("| features | " + " | ".join(targets) + " |\n" + "|---" * (len(targets) + 1) + "|")
    for name, features in sources.items():
        print(f"| {name} | " + " | ".join(f"{probe_r2(features, target, train):.2f}" for target in targets.values()) + " |", flush=True)


if __name__ == "__main__":
    main()
