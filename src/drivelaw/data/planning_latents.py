"""``drivelaw.planning-latents/1`` shards: stage 3's VAE and T5 inputs encoded once.

When the Video DiT trains in stage 3 (``video_mode: isolated`` or ``joint``) its features cannot
be cached, but its inputs can: the VAE latents of the history (and future) frames and the prompt
embeddings do not change, since the VAE and T5 are frozen. ``drivelaw preprocess`` with a stage-3
config (a ``ChainedPlanner`` and a ``PlanningDataModule``) writes ``<split>-planlatents-%06d.tar``;
one sample is one planning example at one anchor, keyed ``<clip key>-a<anchor frame index>``:

========================  ==================================================================
``history_latent.npy``    float16 ``[C, T, h, w]``: one normalized latent frame per history image
                          (``VideoDiTFeatures.encode_history``)
``future_latent.npy``     float16 ``[C, F, h, w]``: the same for the frames at the future pose
                          times; present when the data config has ``with_future_frames: true``
``prompt.npy``            float16 ``[L, D]`` T5 embeddings; ``prompt_mask.npy`` uint8 ``[L]``
``trajectory.npy`` ...    the planning targets, scene and ego box, as in feature shards
                          (:data:`drivelaw.data.features.PLANNING_KEYS`, ``ego_shape.npy``)
``json``                  the clip's meta (``source_schema``, ``source``, ``scene``, ...),
                          ``source_key``, ``anchor_index``, ``anchor_timestamp_us``, ``prompt``,
                          and ``planning_latents``: the provenance record
========================  ==================================================================

``json["planning_latents"]`` holds the fingerprints of the VAE and the text encoder and the
planning view that produced the sample (:data:`PROVENANCE_KEYS`). :class:`PlanningLatentDataModule`
skips samples of another provenance, and ``ChainedPlanner.setup`` refuses shards whose VAE,
text encoder or history rate are not its own, and shards without future latents when its Video
DiT trains. Training from these shards: keep the stage-3 config and swap the data module::

    drivelaw fit --config configs/stage3.yaml \\
        --data drivelaw.data.PlanningLatentDataModule \\
        --data.train_shards='[latents/train-planlatents-*.tar]' \\
        --data.val_shards='[latents/val-planlatents-*.tar]'

The VAE and T5 are still built (their fingerprints are checked, the VAE decodes generated video)
but neither runs on the training inputs. Anchors are fixed at preprocessing
(``--windows-per-clip`` evenly spaced valid anchors per clip), where online training draws a new
one each epoch.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields

import numpy as np
import torch

from drivelaw.data.datamodules import DerivedShardDataModule
from drivelaw.data.features import (
    AnchoredPlanningView,
    decode_planning_fields,
    encode_planning_fields,
    feature_key,
)
from drivelaw.data.latents import typed_array
from drivelaw.data.planning_view import PLANNING_VIEW_FIELDS, PlanningView
from drivelaw.data.provenance import provenance_record, read_first_provenance
from drivelaw.data.schema import SchemaError, decode_json, encode_json, encode_npy

log = logging.getLogger("drivelaw.data")

PLANNING_LATENT_SCHEMA = "drivelaw.planning-latents/1"
SOURCE = "planlatents"
"""The ``<source>`` part of the shard names: ``<split>-planlatents-%06d.tar``."""
PROVENANCE_KEYS = ("schema", "vae", "text_encoder", "history_frames", "history_rate_hz", "future_poses",
                   "future_rate_hz", "width", "height", "future_frames")  # fmt: skip
"""Fields of ``json["planning_latents"]`` that all samples of a run share."""


def planning_latent_provenance(meta: dict) -> dict:
    """``json["planning_latents"]`` of a sample, checked; raises :class:`SchemaError` naming the problem."""
    instead = "a clip shard? encode it with `drivelaw preprocess` and a stage-3 config, or read it with PlanningDataModule"
    return provenance_record(meta, "planning_latents", PLANNING_LATENT_SCHEMA, PROVENANCE_KEYS, instead, "drivelaw preprocess")


def check_same_provenance(found: dict, expected: dict) -> None:
    other = [k for k in PROVENANCE_KEYS if found.get(k) != expected.get(k)]
    if other:
        differ = ", ".join(f"{k}={found.get(k)} (first shard: {expected.get(k)})" for k in other)
        raise SchemaError(f"planning latents of another provenance: {differ}; shards of two preprocess runs are mixed")


def read_provenance(urls: list[str]) -> dict:
    return read_first_provenance(urls, planning_latent_provenance, PLANNING_LATENT_SCHEMA)


# ---------------------------------------------------------------------------------------------
# Writing (used by drivelaw preprocess)
# ---------------------------------------------------------------------------------------------


@dataclass
class MultiAnchorPlanningView(AnchoredPlanningView):
    """The planning view at ``anchors_per_clip`` evenly spaced valid anchors (first to last); the
    clip is decoded once. Returns ``{"key", "examples": [example with clip_meta, ...]}``."""

    anchors_per_clip: int = 1

    @classmethod
    def of(cls, view: PlanningView, anchors_per_clip: int, **changes) -> MultiAnchorPlanningView:
        """``view``'s settings (with ``changes``) at ``anchors_per_clip`` anchors."""
        settings = {f.name: getattr(view, f.name) for f in fields(view)} | changes
        return cls(**settings, anchors_per_clip=anchors_per_clip)

    def __call__(self, sample: dict, epoch: int = 0) -> dict:
        clip = self.parse(sample)
        timestamps = clip.timestamps_us
        valid = self.valid_anchors(timestamps)
        if len(valid) == 0:
            self.anchor_index(timestamps, clip.key, epoch)  # raises the view's "clip too short" error
        picks = np.unique(np.linspace(0, len(valid) - 1, min(self.anchors_per_clip, len(valid))).round().astype(int))
        anchors = [int(a) for a in valid[picks]]
        examples = self.examples(clip, anchors)  # one decode, up to the frames the last anchor needs
        for anchor, example in zip(anchors, examples):
            example["clip_meta"] = self.clip_meta(clip, anchor)
        return {"key": clip.key, "examples": examples}


def planning_latent_sample(
    example: dict,
    history_latent: np.ndarray,
    future_latent: np.ndarray | None,
    prompt: np.ndarray,
    mask: np.ndarray,
    provenance: dict,
) -> dict:
    """The WebDataset sample of one encoded planning example (layout in the module docstring)."""
    meta = example["clip_meta"]
    key = feature_key(meta["source_key"], meta["anchor_index"])
    record = {**meta, "key": key, "prompt": str(example["prompt"]), "future_events": str(example.get("events", "")),
              "planning_latents": provenance}  # fmt: skip
    sample = {
        "__key__": key,
        "history_latent.npy": encode_npy(history_latent.astype(np.float16)),
        "prompt.npy": encode_npy(prompt.astype(np.float16)),
        "prompt_mask.npy": encode_npy(mask.astype(np.uint8)),
        **encode_planning_fields(example),
        "json": encode_json(record),
    }
    if future_latent is not None:
        sample["future_latent.npy"] = encode_npy(future_latent.astype(np.float16))
    return sample


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


def _latent(sample: dict, name: str, dtype: type, ndim: int) -> np.ndarray:
    if name not in sample:
        raise SchemaError(f"sample is missing key {name!r} (required by {PLANNING_LATENT_SCHEMA})")
    return typed_array(sample, name, dtype, ndim)


@dataclass
class PlanningLatentView:
    """Turns a raw planning-latent sample into a planning example with ``history_latents``
    ``(C, T, h, w)``, ``future_latents`` ``(C, F, h, w)`` (when stored), ``prompt_embeds`` ``(L, D)``
    and ``prompt_mask`` ``(L,)`` in place of frames and text (no decoding, no model)."""

    provenance: dict | None = None
    train: bool = True
    """Train-split examples leave out ``map`` (``decode_planning_fields``); anchors are fixed in the shards."""
    seed: int = 0

    def __call__(self, sample: dict, epoch: int = 0) -> dict:
        if "json" not in sample:
            raise SchemaError(f"sample is missing key 'json' (required by {PLANNING_LATENT_SCHEMA})")
        meta = decode_json(sample["json"])
        record = planning_latent_provenance(meta)
        if self.provenance is not None:
            check_same_provenance(record, self.provenance)
        history = _latent(sample, "history_latent.npy", np.float16, 4)
        if history.shape[1] != record["history_frames"]:
            raise SchemaError(f"history_latent.npy has {history.shape[1]} frames, json says {record['history_frames']}")
        prompt = _latent(sample, "prompt.npy", np.float16, 2)
        mask = _latent(sample, "prompt_mask.npy", np.uint8, 1)
        if mask.shape[0] != prompt.shape[0]:
            raise SchemaError(f"prompt_mask.npy has {mask.shape[0]} tokens, prompt.npy {prompt.shape[0]}")
        example = {
            "key": sample["__key__"],
            "history_latents": torch.from_numpy(history.astype(np.float32)),
            "prompt_embeds": torch.from_numpy(prompt.astype(np.float32)),
            "prompt_mask": torch.from_numpy(mask.astype(np.int64)),
            **decode_planning_fields(sample, meta, with_map=not self.train),
            "prompt": str(meta.get("prompt", "")),
            "events": str(meta.get("future_events", "")),
        }
        if record["future_frames"]:
            future = _latent(sample, "future_latent.npy", np.float16, 4)
            if future.shape[1] != record["future_poses"] or future.shape[0] != history.shape[0]:
                raise SchemaError(f"future_latent.npy is {list(future.shape)}, expected [{history.shape[0]}, {record['future_poses']}, h, w]")
            example["future_latents"] = torch.from_numpy(future.astype(np.float32))
        return example


class PlanningLatentDataModule(DerivedShardDataModule):
    """Stage 3 from ``drivelaw.planning-latents/1`` shards: a PlanningDataModule batch with
    ``history_latents`` ``(B, C, T, h, w)``, optional ``future_latents`` ``(B, C, F, h, w)``,
    ``prompt_embeds`` ``(B, L, D)`` and ``prompt_mask`` ``(B, L)`` instead of ``history`` / ``future``.

    :meth:`setup` reads :attr:`provenance` from the first sample (train, else val, else test) and
    checks the other splits against it; ``ChainedPlanner.setup`` checks it against the planner.
    """

    view_class = PlanningLatentView
    made_by = "drivelaw preprocess (with a stage-3 config)"

    @property
    def planning_view(self) -> dict:
        """The planning view the latents were encoded from, as the shards record it (empty before :meth:`setup`)."""
        record = self.provenance or {}
        return {name: record[name] for name in PLANNING_VIEW_FIELDS if name in record}

    def setup(self, stage: str | None = None) -> None:
        if self.provenance is None:
            self.provenance = self.read_split_provenance(read_provenance, check_same_provenance)
            log.info("planning-latent shards: %s", self.provenance)
        self.view = PlanningLatentView(self.provenance)
        super().setup(stage)
