"""``drivelaw.latents/1`` shards: clip windows encoded once by the frozen VAE and T5, read for training.

``drivelaw preprocess`` (:mod:`drivelaw.commands.preprocess`) writes ``<split>-latents-%06d.tar``; one
sample is one window of one clip, keyed ``<clip key>-w<start frame>``:

======================  ====================================================================
``latent.npy``          float16 ``[C, F, h, w]``: normalized VAE latents (``VideoVAE.encode``)
``prompt.npy``          float16 ``[L, D]``: T5 embeddings of the prompt, padded to ``L`` tokens
``prompt_mask.npy``     uint8 ``[L]``: 1 for the prompt's tokens, 0 for padding
``ego.npy``             float32 ``[T, 8]``: the window's ego rows (zeros when the clip has none)
``json``                the clip's meta plus ``window_start`` (frame index in the clip),
                        ``prompt`` (text) and ``latents`` (:data:`PROVENANCE_KEYS` + ``source_key``)
======================  ====================================================================

``json["latents"]`` records the fingerprints of the VAE and the text encoder that made the
sample (:func:`drivelaw.models.fingerprint.model_fingerprint`) and the video view (frames, size,
rate). :class:`LatentDataModule` takes the first sample's as :attr:`~LatentDataModule.provenance`,
skips (and counts) samples of another provenance, and ``VideoWorldModel.setup`` refuses to train
when the provenance's models are not its own.

Training from latents: keep the stage config and swap the data module. On the command line
(the stage's video-view fields such as ``num_frames`` are dropped with the class change)::

    drivelaw fit --config configs/stage2.yaml \\
        --data drivelaw.data.LatentDataModule \\
        --data.train_shards='[latents/train-latents-*.tar]' \\
        --data.val_shards='[latents/val-latents-*.tar]'

(``--data.init_args.train_shards=...`` works as well), or as a YAML stacked last
(``--config configs/stage2.yaml --config my_latents.yaml``)::

    data:
      class_path: drivelaw.data.LatentDataModule
      init_args:
        train_shards: [latents/train-latents-*.tar]
        val_shards: [latents/val-latents-*.tar]
        batch_size: 4
        num_workers: 8

Put either after ``configs/tiny.yaml`` when using it: tiny's ``data:`` block sets video-view fields
(``source``, ``width``, ...) that LatentDataModule does not have. The model is built as usual
(the VAE is still needed for decoding at generation and the text encoder for the empty prompt
of ``prompt_dropout``), but neither runs on the training inputs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from drivelaw.data.datamodules import DerivedShardDataModule
from drivelaw.data.pipeline import expand_shards
from drivelaw.data.provenance import provenance_record, read_first_provenance
from drivelaw.data.schema import SchemaError, decode_json, decode_npy, has_ego

log = logging.getLogger("drivelaw.data")

LATENT_SCHEMA = "drivelaw.latents/1"
LATENT_KEYS = ("latent.npy", "prompt.npy", "prompt_mask.npy", "ego.npy", "json")
PROVENANCE_KEYS = ("schema", "vae", "text_encoder", "num_frames", "width", "height", "fps")
"""Fields of ``json["latents"]`` that must agree between all samples a run trains on."""


def latent_provenance(meta: dict) -> dict:
    """``json["latents"]`` of a latent sample, checked; raises :class:`SchemaError` naming the problem."""
    instead = "a drivelaw.clip/1 shard? encode it with `drivelaw preprocess`, or read it with VideoClipDataModule"
    return provenance_record(meta, "latents", LATENT_SCHEMA, PROVENANCE_KEYS, instead, "drivelaw preprocess")


def check_same_provenance(found: dict, expected: dict) -> None:
    """Raise :class:`SchemaError` when ``found`` differs from ``expected`` in :data:`PROVENANCE_KEYS`."""
    models = [k for k in ("vae", "text_encoder") if found[k] != expected[k]]
    if models:
        differ = ", ".join(f"{k} {found[k]} (first shard: {expected[k]})" for k in models)
        raise SchemaError(
            f"latents made by another model: {differ}; shards of two preprocess runs are mixed, keep only one"
        )
    other = [k for k in PROVENANCE_KEYS if found[k] != expected[k]]
    if other:
        differ = ", ".join(f"{k}={found[k]} (first shard: {expected[k]})" for k in other)
        raise SchemaError(f"latents of another video view: {differ}; shards of two preprocess runs are mixed")


def read_provenance(urls: list[str]) -> dict:
    """``json["latents"]`` of the first readable latent sample in ``urls`` (in order)."""
    return read_first_provenance(urls, latent_provenance, LATENT_SCHEMA)


def typed_array(sample: dict, name: str, dtype: type, ndim: int) -> np.ndarray:
    """``sample[name]`` decoded; raises :class:`SchemaError` unless it is an ``ndim``-d ``dtype`` array."""
    array = decode_npy(sample[name])
    if array.dtype != dtype or array.ndim != ndim:
        raise SchemaError(f"{name} is {array.dtype}{list(array.shape)}, expected a {ndim}-d {np.dtype(dtype).name} array")
    return array


@dataclass
class LatentView:
    """Turns a raw latent sample into a training example (no decoding, no model)."""

    provenance: dict | None = None
    """Samples of another provenance (see :data:`PROVENANCE_KEYS`) are refused; ``None`` accepts any."""
    train: bool = True
    """Unused (latents have no random crops); kept so that ``ClipDataModule.make_view`` applies."""
    seed: int = 0

    def __call__(self, sample: dict, epoch: int = 0) -> dict:
        for name in LATENT_KEYS:
            if name not in sample:
                raise SchemaError(f"sample is missing key {name!r} (required by {LATENT_SCHEMA})")
        meta = decode_json(sample["json"])
        provenance = latent_provenance(meta)
        if self.provenance is not None:
            check_same_provenance(provenance, self.provenance)
        latent = typed_array(sample, "latent.npy", np.float16, 4)  # (C, F, h, w)
        prompt = typed_array(sample, "prompt.npy", np.float16, 2)  # (L, D)
        mask = typed_array(sample, "prompt_mask.npy", np.uint8, 1)  # (L,)
        ego = typed_array(sample, "ego.npy", np.float32, 2)  # (T, 8)
        if mask.shape[0] != prompt.shape[0]:
            raise SchemaError(f"prompt_mask.npy has {mask.shape[0]} tokens, prompt.npy {prompt.shape[0]}")
        if ego.shape != (provenance["num_frames"], 8):
            raise SchemaError(f"ego.npy is {list(ego.shape)}, expected [{provenance['num_frames']}, 8]")
        return {
            "key": sample["__key__"],
            "latents": torch.from_numpy(latent.astype(np.float32)),
            "prompt_embeds": torch.from_numpy(prompt.astype(np.float32)),
            "prompt_mask": torch.from_numpy(mask.astype(np.int64)),
            "ego": torch.from_numpy(ego),
            "has_ego": has_ego(meta),
            "prompt": str(meta.get("prompt", "")),
            "fps": float(provenance["fps"]),
        }


class LatentDataModule(DerivedShardDataModule):
    """Stages 1-2 from ``drivelaw.latents/1`` shards: ``latents`` float ``(B, C, F, h, w)``,
    ``prompt_embeds`` float ``(B, L, D)``, ``prompt_mask`` long ``(B, L)``, ``ego`` ``(B, T, 8)``,
    ``prompt`` and ``key`` (lists of str), ``fps``.

    :meth:`setup` reads :attr:`provenance` (``json["latents"]`` of the first sample of the first
    train shard, else val, else test); samples of another provenance are skipped and counted
    like any bad sample.
    """

    view_class = LatentView
    made_by = "drivelaw preprocess"

    def setup(self, stage: str | None = None) -> None:
        if self.provenance is None:
            split = self.splits_with_shards()[0]
            self.provenance = {k: v for k, v in read_provenance(expand_shards(self.shards[split])).items() if k != "source_key"}
            log.info("latent shards: %s", self.provenance)
        self.view = LatentView(self.provenance)
        super().setup(stage)
