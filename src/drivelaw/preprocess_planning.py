"""``drivelaw preprocess`` with a stage-3 config: planning examples encoded once by the frozen VAE and T5.

The stage-3 Video DiT runs on VAE latents of the history (and future) frames and T5 embeddings
of the prompt; with ``video_mode: isolated`` or ``joint`` the DiT trains, so its features change,
but these inputs do not. This writes them to ``<out>/<split>-planlatents-%06d.tar`` (layout and
training recipe in :mod:`drivelaw.data.planning_latents`)::

    drivelaw preprocess --config configs/stage3.yaml [--config configs/tiny.yaml] --out latents/ \\
        --split train --windows-per-clip 4 [--data.init_args.with_future_frames=true]

``--windows-per-clip`` is the number of anchors per clip, evenly spaced over the valid ones.
Future-frame latents are written when the data config has ``with_future_frames: true`` (the
``isolated`` / ``joint`` video loss needs them). The options and the refusal to mix runs are
those of :mod:`drivelaw.preprocess`.
"""

from __future__ import annotations

import argparse
from contextlib import nullcontext
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from drivelaw.data.datamodules import PlanningDataModule
from drivelaw.data.pipeline import expand_shards
from drivelaw.data.planning_latents import (
    PLANNING_LATENT_SCHEMA,
    SOURCE,
    MultiAnchorPlanningView,
    planning_latent_sample,
)
from drivelaw.data.video_view import uint8_to_model
from drivelaw.data.writer import ShardSink
from drivelaw.preprocess import (
    ReportingClipStream,
    _as_is,
    _fail,
    _old_outputs,
    refuse_old_message,
    run_encoding,
)


def _model_frames(frames: torch.Tensor) -> torch.Tensor:
    """History / future frames in [-1, 1] whatever the view's ``uint8_frames`` setting."""
    return uint8_to_model(frames) if frames.dtype == torch.uint8 else frames


class PlanningEncoder:
    """Encodes planning examples in batches with the planner's VAE and text encoder, then writes them."""

    def __init__(self, source, sink: ShardSink, provenance: dict, batch_size: int, device: torch.device, precision: str):
        self.source, self.sink, self.provenance = source, sink, provenance
        self.batch_size, self.device, self.precision = batch_size, device, precision
        self.pending: list[dict] = []
        self.written = 0

    def add(self, example: dict) -> None:
        self.pending.append(example)
        if len(self.pending) >= self.batch_size:
            self.flush()

    @torch.no_grad()
    def flush(self) -> None:
        if not self.pending:
            return
        batch, self.pending = self.pending, []
        autocast = torch.autocast(self.device.type, dtype=torch.bfloat16) if self.precision == "bf16-mixed" else nullcontext()
        with autocast:
            history = self.source.encode_history(torch.stack([_model_frames(e["history"]) for e in batch]).to(self.device))
            future = None
            if self.provenance["future_frames"]:
                future = self.source.encode_history(torch.stack([_model_frames(e["future"]) for e in batch]).to(self.device))
            embeds, masks = self.source.text([e["prompt"] for e in batch])  # (B, L, D), (B, L)
        arrays = [history, embeds] + ([future] if future is not None else [])
        history, embeds, *rest = [a.float().cpu().numpy().astype(np.float16) for a in arrays]
        future = rest[0] if rest else None
        if not all(np.isfinite(a).all() for a in [history, embeds, *rest]):
            raise RuntimeError("latents or prompt embeddings overflow float16 (or are NaN); check the weights and --precision")
        masks = masks.cpu().numpy()
        for row, example in enumerate(batch):
            sample = planning_latent_sample(
                example, history[row], None if future is None else future[row], embeds[row], masks[row], self.provenance
            )
            self.sink.write(sample)
            self.written += 1


def preprocess_planning(args: argparse.Namespace, model, datamodule, out: Path) -> int:
    """The stage-3 mode of ``drivelaw preprocess`` (``model`` is a ``ChainedPlanner``)."""
    from drivelaw.models.fingerprint import model_fingerprint

    if model.hparams.representation != "video":
        return _fail(
            f"representation={model.hparams.representation!r} has no VAE or text encoder to precompute; "
            "planning latents are for representation: video"
        )
    if not isinstance(datamodule, PlanningDataModule):
        return _fail(f"the config's data is {type(datamodule).__name__}; stage-3 preprocess reads a drivelaw.data.PlanningDataModule")
    old = _old_outputs(out, args.split, SOURCE)
    if old and not args.overwrite:
        return _fail(refuse_old_message(out, args.split, SOURCE, old))
    datamodule.prepare_data()
    patterns = datamodule._shards(args.split)
    if not patterns:
        return _fail(f"the data config has no {args.split}_shards (set --data.init_args.{args.split}_shards)")
    urls = expand_shards(patterns)
    for path in old:
        path.unlink()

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
        return _fail(
            f"model history_rate_hz={model.hparams.history_rate_hz} but data history_rate_hz={view.history_rate_hz}: "
            "make them agree (the DiT's RoPE uses the model's)"
        )
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    source.vae.to(device)
    source.text.to(device)
    settings = {f.name: getattr(view, f.name) for f in fields(view)} | {"train": False}
    anchored = MultiAnchorPlanningView(**settings, anchors_per_clip=args.windows_per_clip)
    stream = ReportingClipStream(urls, anchored, shuffle=False, max_skip_fraction=datamodule.max_skip_fraction)
    num_workers = datamodule.num_workers if args.num_workers is None else args.num_workers
    loader = torch.utils.data.DataLoader(stream, batch_size=None, num_workers=num_workers, collate_fn=_as_is)
    print(
        f"drivelaw preprocess (stage 3): {len(urls)} {args.split} shard(s) -> {out}; vae {provenance['vae']}, "
        f"text_encoder {provenance['text_encoder']}; {view.history_frames} history frames at {view.width}x{view.height}, "
        f"{view.history_rate_hz:g} Hz, future latents {'yes' if view.with_future_frames else 'no'}; "
        f"{args.windows_per_clip} anchor(s) per clip on {device}"
    )

    sink = ShardSink(out, args.split, SOURCE, max_count=args.samples_per_shard)
    encoder = PlanningEncoder(source, sink, provenance, args.batch_size, device, args.precision)
    return run_encoding(loader, encoder, sink, out, lambda item: item["examples"], "planning-latent shards")
