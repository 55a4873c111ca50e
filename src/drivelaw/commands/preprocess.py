"""``drivelaw preprocess``: encode clip shards once into ``drivelaw.latents/1`` shards.

The frozen VAE and T5 cost a large part of a stage 1-2 training step; their outputs do not change
between epochs in the deterministic view, so they can be computed once (with a stage-3 config,
:mod:`drivelaw.commands.preprocess_planning` writes planning-latent shards instead)::

    drivelaw preprocess --config configs/stage2.yaml [--config configs/tiny.yaml ...] --out latents/ \\
        [--split train|val|test] [--windows-per-clip N] [--batch-size B] [--num-workers W] \\
        [--device cuda] [--precision 32|bf16-mixed] [--samples-per-shard 100] [--overwrite] \\
        [--data.init_args.train_shards='[data/shards/train-*.tar]' ...]

Model and data come from the same LightningCLI YAMLs a run trains with (``model`` must be a
``VideoWorldModel``, ``data`` a ``VideoClipDataModule``; a synthetic source is generated first, as
in training). Extra ``--model.*``, ``--data.*`` and ``--trainer.*`` arguments override them like
in ``drivelaw fit``; ``trainer.logger`` is turned off (nothing is logged).

For each clip of ``--split`` the video view runs in its deterministic (validation) mode at
``--windows-per-clip`` evenly spaced start frames: 1 (default) is the first window, the one
validation would use; N > 1 spreads N windows from the first to the last valid start (fewer when
the clip has fewer valid starts), a fixed stand-in for the random starts of online training (which
latents cannot reproduce: a run on them sees the same windows every epoch). Each window becomes
one sample ``<clip key>-w<start frame of the source clip>`` in ``<out>/<split>-latents-%06d.tar``; see
:mod:`drivelaw.data.latents` for the layout and for how to train from these shards.

Bad clips are skipped and counted as in training (``data.init_args.max_skip_fraction`` applies).
Shards are written atomically (``.tar.tmp``, renamed when complete), and an output folder that
already holds ``<split>-latents-*.tar`` is refused unless ``--overwrite`` (which deletes them
first), so shards of two runs never mix.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from drivelaw.commands.logging_setup import configure_logging
from drivelaw.commands.shard_encoding import (
    BatchedEncoder,
    UsageError,
    clip_loader,
    fail,
    run_encoding,
    split_urls,
)
from drivelaw.data.clip import parse_clip
from drivelaw.data.datamodules import VideoClipDataModule
from drivelaw.data.latents import LATENT_SCHEMA
from drivelaw.data.prompts import motion_prompt
from drivelaw.data.schema import SPLITS, encode_json, encode_npy
from drivelaw.data.video_view import VideoView, resize_cover, to_model_video
from drivelaw.data.writer import ShardSink

SOURCE = "latents"
"""The ``<source>`` part of the output shard names: ``<split>-latents-%06d.tar``."""
OVERRIDE_PREFIXES = ("--model", "--data", "--trainer", "--seed_everything")


# ---------------------------------------------------------------------------------------------
# Windows of a clip
# ---------------------------------------------------------------------------------------------


def window_starts(timestamps_us: np.ndarray, num_frames: int, fps: float, windows: int) -> np.ndarray:
    """Start frames of ``windows`` evenly spaced ``num_frames``-frame windows at ``fps`` (unique, sorted).

    A start is valid when the window ends by the last frame (the rule of ``VideoView.frame_indices``);
    an empty result means the clip is too short.
    """
    span_us = (num_frames - 1) * 1e6 / fps
    valid = np.flatnonzero(timestamps_us <= timestamps_us[-1] - span_us + 1.0)
    if len(valid) == 0:
        return valid
    picks = np.linspace(0, len(valid) - 1, min(windows, len(valid))).round().astype(int)
    return valid[np.unique(picks)]


@dataclass
class WindowedVideoView:
    """The deterministic video view of a clip at several start frames; the clip is decoded once.

    Returns ``{"key", "meta", "windows": [{"start", "video" (3, T, H, W), "ego" [T, 8], "prompt"}]}``.
    """

    view: VideoView
    """The view with ``train=False`` (its first valid start is the window's start)."""
    windows_per_clip: int = 1

    def __call__(self, sample: dict, epoch: int = 0) -> dict:
        view = self.view
        clip = parse_clip(sample, with_scene=False)
        timestamps = clip.timestamps_us
        starts = window_starts(timestamps, view.num_frames, view.fps, self.windows_per_clip)
        if len(starts) == 0:
            view.frame_indices(timestamps, clip.key, epoch)  # raises the view's "clip too short" error
        frames = clip.frames()
        windows = []
        for start in starts:
            # On the clip cut at ``start``, the deterministic view's first window starts at ``start``.
            indices = start + view.frame_indices(timestamps[start:], clip.key, epoch)
            ego = clip.ego[indices] if clip.ego is not None else None
            windows.append(
                {
                    "start": int(start),
                    "video": to_model_video(resize_cover(frames[indices], view.width, view.height)),
                    "ego": ego if ego is not None else np.zeros((view.num_frames, 8), np.float32),
                    "prompt": motion_prompt(ego, view.fps, view.history_frames, view.motion_window, view.prompt_bins, view.num_frames),
                }
            )
        return {"key": clip.key, "meta": clip.meta, "windows": windows}


# ---------------------------------------------------------------------------------------------
# Encoding and writing
# ---------------------------------------------------------------------------------------------


def latent_sample(clip: dict, window: dict, latent: np.ndarray, embeds: np.ndarray, mask: np.ndarray, provenance: dict) -> dict:
    """The WebDataset sample of one encoded window (layout in :mod:`drivelaw.data.latents`)."""
    meta = {
        **clip["meta"],
        "window_start": window["start"],
        "prompt": window["prompt"],
        "latents": {**provenance, "source_key": clip["key"]},
    }
    return {
        "__key__": f"{clip['key']}-w{window['start']}",
        "latent.npy": encode_npy(latent.astype(np.float16)),
        "prompt.npy": encode_npy(embeds.astype(np.float16)),
        "prompt_mask.npy": encode_npy(mask.astype(np.uint8)),
        "ego.npy": encode_npy(np.asarray(window["ego"], np.float32)),
        "json": encode_json(meta),
    }


class WindowEncoder(BatchedEncoder):
    """Encodes ``(clip, window)`` pairs with the VAE and the text encoder into latent samples."""

    def __init__(self, vae, text, *args) -> None:
        super().__init__(*args)
        self.vae, self.text = vae, text

    def encode(self, batch: list[tuple[dict, dict]]) -> list[dict]:
        video = torch.stack([window["video"] for _, window in batch]).to(self.device)  # (B, 3, T, H, W)
        latents = self.vae.encode(video)  # (B, C, F, h, w)
        embeds, masks = self.text([window["prompt"] for _, window in batch])  # (B, L, D), (B, L)
        latents, embeds = self.float16(latents, embeds)
        masks = masks.cpu().numpy()
        return [
            latent_sample(clip, window, latents[row], embeds[row], masks[row], self.provenance)
            for row, (clip, window) in enumerate(batch)
        ]


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drivelaw preprocess",
        description="Encode drivelaw.clip/1 shards once with the frozen VAE and text encoder into "
        "<out>/<split>-latents-%%06d.tar (drivelaw.latents/1; a stage-3 config writes "
        "<split>-planlatents-%%06d.tar, drivelaw.planning-latents/1). Further --model.*, --data.*, --trainer.* "
        "arguments override the configs as in `drivelaw fit`.",
    )
    parser.add_argument("--config", action="append", required=True, help="a LightningCLI YAML (repeat to stack; later wins)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--split", choices=SPLITS, default="train", help="which split of the data config to encode (default train)")
    parser.add_argument(
        "--windows-per-clip",
        type=int,
        default=1,
        help="evenly spaced windows (stage 3: anchors) per clip, first to last valid one (default 1: the first, as validation)",
    )
    parser.add_argument("--batch-size", type=int, default=4, help="windows per VAE batch (default 4)")
    parser.add_argument("--num-workers", type=int, help="decoding worker processes (default: the data config's num_workers)")
    parser.add_argument("--samples-per-shard", type=int, default=100, help="samples per output shard (default 100)")
    parser.add_argument("--device", help="where the models run (default cuda if available, else cpu)")
    parser.add_argument(
        "--precision", choices=("32", "bf16-mixed"), default="32", help="32 (default) or bf16 autocast while encoding"
    )
    parser.add_argument("--overwrite", action="store_true", help="delete this split's latent shards in --out first")
    return parser


def preprocess_main(argv: list[str]) -> int:
    parser = _parser()
    args, overrides = parser.parse_known_args(argv)
    unknown = [a for a in overrides if a.startswith("-") and not a.startswith(OVERRIDE_PREFIXES)]
    if unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)} (config overrides start with --model, --data or --trainer)")
    if args.windows_per_clip < 1 or args.batch_size < 1 or args.samples_per_shard < 1:
        parser.error("--windows-per-clip, --batch-size and --samples-per-shard must be >= 1")
    out = Path(args.out).expanduser()

    # The model stack (diffusers, transformers) loads only when the command runs.
    from drivelaw.commands.lightning import DriveLawCLI
    from drivelaw.lit.planner import ChainedPlanner
    from drivelaw.lit.video import VideoWorldModel
    from drivelaw.models.fingerprint import model_fingerprint

    cli_args = [a for config in args.config for a in ("--config", config)] + overrides + ["--trainer.logger=false"]
    cli = DriveLawCLI(args=cli_args, run=False)
    model, datamodule = cli.model, cli.datamodule
    if isinstance(model, ChainedPlanner):
        from drivelaw.commands.preprocess_planning import preprocess_planning

        return preprocess_planning(args, model, datamodule, out)
    if not isinstance(model, VideoWorldModel):
        return fail(
            f"the config's model is {type(model).__name__}; preprocess needs a drivelaw.lit.video.VideoWorldModel "
            "(stages 1-2) or a drivelaw.lit.planner.ChainedPlanner (stage 3)"
        )
    if not isinstance(datamodule, VideoClipDataModule):
        return fail(
            f"the config's data is {type(datamodule).__name__}; preprocess reads a drivelaw.data.VideoClipDataModule "
            "(clip shards or source: synthetic)"
        )
    try:
        urls = split_urls(args, datamodule, out, SOURCE)
    except UsageError as error:
        return fail(str(error))

    # Fingerprints of the models as the config builds them, before any move or cast.
    provenance = {
        "schema": LATENT_SCHEMA,
        "vae": model_fingerprint(model.vae),
        "text_encoder": model_fingerprint(model.text),
        "num_frames": datamodule.view.num_frames,
        "width": datamodule.view.width,
        "height": datamodule.view.height,
        "fps": float(datamodule.view.fps),
    }
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    vae, text = model.vae.to(device), model.text.to(device)
    view = WindowedVideoView(replace(datamodule.view, train=False), args.windows_per_clip)
    loader = clip_loader(urls, view, datamodule, args)
    print(
        f"drivelaw preprocess: {len(urls)} {args.split} shard(s) -> {out}; vae {provenance['vae']}, "
        f"text_encoder {provenance['text_encoder']}; {provenance['num_frames']} frames at {provenance['width']}x"
        f"{provenance['height']}, {provenance['fps']:g} Hz; {args.windows_per_clip} window(s) per clip on {device}"
    )

    sink = ShardSink(out, args.split, SOURCE, max_count=args.samples_per_shard)
    encoder = WindowEncoder(vae, text, sink, provenance, args.batch_size, device, args.precision)
    return run_encoding(loader, encoder, sink, out, lambda item: ((item, window) for window in item["windows"]), "latent shards")


def main() -> int:  # pragma: no cover - `python -m drivelaw.commands.preprocess`
    configure_logging()
    return preprocess_main(sys.argv[1:])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
