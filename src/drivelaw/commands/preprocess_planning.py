"""``drivelaw preprocess`` with a stage-3 config: planning examples encoded once by the frozen VAE and T5.

The stage-3 Video DiT runs on VAE latents of the history (and future) frames and T5 embeddings
of the prompt; with ``video_mode: isolated`` or ``joint`` the DiT trains, so its features change,
but these inputs do not. This writes them to ``<out>/<split>-planlatents-%06d.tar`` (layout and
training recipe in :mod:`drivelaw.data.planning_latents`)::

    drivelaw preprocess --config configs/stage3.yaml [--config configs/tiny.yaml] --out latents/ \\
        --split train --windows-per-clip 4 [--data.init_args.with_future_frames=true]

``--windows-per-clip`` is the number of anchors per clip, evenly spaced over the valid ones.
Future-frame latents are written when the data config has ``with_future_frames: true`` (the
``isolated`` / ``joint`` video loss needs them). The options are those of
:mod:`drivelaw.commands.preprocess`; the refusal to mix runs and the encoding loop are
:mod:`drivelaw.commands.shard_encoding`'s.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from drivelaw.commands.shard_encoding import (
    BatchedEncoder,
    UsageError,
    clip_loader,
    fail,
    run_encoding,
    split_urls,
)
from drivelaw.data.datamodules import PlanningDataModule
from drivelaw.data.planning_latents import (
    PLANNING_LATENT_SCHEMA,
    SOURCE,
    MultiAnchorPlanningView,
    planning_latent_sample,
)
from drivelaw.data.video_view import uint8_to_model
from drivelaw.data.writer import ShardSink


def _model_frames(frames: torch.Tensor) -> torch.Tensor:
    """History / future frames in [-1, 1] whatever the view's ``uint8_frames`` setting."""
    return uint8_to_model(frames) if frames.dtype == torch.uint8 else frames


class PlanningEncoder(BatchedEncoder):
    """Encodes planning examples with the planner's VAE (history and, when the provenance says so,
    future frames) and text encoder into planning-latent samples."""

    def __init__(self, source, *args) -> None:
        super().__init__(*args)
        self.source = source

    def encode(self, batch: list[dict]) -> list[dict]:
        def latents(name: str) -> torch.Tensor:  # (B, C, T, h, w), one latent frame per image
            return self.source.encode_history(torch.stack([_model_frames(e[name]) for e in batch]).to(self.device))

        future = latents("future") if self.provenance["future_frames"] else None
        embeds, masks = self.source.text([e["prompt"] for e in batch])  # (B, L, D), (B, L)
        history, future, embeds = self.float16(latents("history"), future, embeds)
        masks = masks.cpu().numpy()
        return [
            planning_latent_sample(example, history[row], None if future is None else future[row], embeds[row], masks[row], self.provenance)
            for row, example in enumerate(batch)
        ]


def preprocess_planning(args: argparse.Namespace, model, datamodule, out: Path) -> int:
    """The stage-3 mode of ``drivelaw preprocess`` (``model`` is a ``ChainedPlanner``)."""
    from drivelaw.models.fingerprint import model_fingerprint

    if model.hparams.representation != "video":
        return fail(
            f"representation={model.hparams.representation!r} has no VAE or text encoder to precompute; "
            "planning latents are for representation: video"
        )
    if not isinstance(datamodule, PlanningDataModule):
        return fail(f"the config's data is {type(datamodule).__name__}; stage-3 preprocess reads a drivelaw.data.PlanningDataModule")
    try:
        urls = split_urls(args, datamodule, out, SOURCE)
    except UsageError as error:
        return fail(str(error))

    view = datamodule.view
    source = model.features
    provenance = {
        "schema": PLANNING_LATENT_SCHEMA,
        "vae": model_fingerprint(source.vae),
        "text_encoder": model_fingerprint(source.text),
        "history_frames": view.history_frames,
        "history_rate_hz": float(view.history_rate_hz),
        "future_poses": view.future_poses,
        "future_rate_hz": float(view.future_rate_hz),
        "width": view.width,
        "height": view.height,
        "future_frames": bool(view.with_future_frames),
    }
    if float(model.hparams.history_rate_hz) != provenance["history_rate_hz"]:
        return fail(
            f"model history_rate_hz={model.hparams.history_rate_hz} but data history_rate_hz={view.history_rate_hz}: "
            "make them agree (the DiT's RoPE uses the model's)"
        )
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    source.vae.to(device)
    source.text.to(device)
    anchored = MultiAnchorPlanningView.of(view, args.windows_per_clip, train=False)
    loader = clip_loader(urls, anchored, datamodule, args)
    print(
        f"drivelaw preprocess (stage 3): {len(urls)} {args.split} shard(s) -> {out}; vae {provenance['vae']}, "
        f"text_encoder {provenance['text_encoder']}; {view.history_frames} history frames at {view.width}x{view.height}, "
        f"{view.history_rate_hz:g} Hz, future latents {'yes' if view.with_future_frames else 'no'}; "
        f"{args.windows_per_clip} anchor(s) per clip on {device}"
    )

    sink = ShardSink(out, args.split, SOURCE, max_count=args.samples_per_shard)
    encoder = PlanningEncoder(source, sink, provenance, args.batch_size, device, args.precision)
    return run_encoding(loader, encoder, sink, out, lambda item: item["examples"], "planning-latent shards")
