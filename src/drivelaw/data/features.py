"""``drivelaw.features/1`` shards: the planner's video features at one denoise step, cached once.

With a frozen Video DiT (``video_mode: frozen``) the features of a planning example never change,
so ``drivelaw cache-features`` (:mod:`drivelaw.commands.cache_features`, through the
:class:`~drivelaw.callbacks.DenoiseStepLatentCache` callback) computes them once and stage 3 then
trains from these shards without running the VAE, T5 or the DiT. Shards are
``<split>-features-r<rank>-%06d.tar`` (one writer per rank); one sample is one planning example
(the deterministic view: the first anchor of the clip), keyed ``<clip key>-a<anchor frame index>``:

======================  ====================================================================
``features.npy``        ``[L, N, D]`` per-level token features (L blocks, N tokens in
                        (frame, row, column) order after pooling, D channels); float16 or
                        float32, or the raw bits of bfloat16 as uint16 (``dtype`` says which)
``trajectory.npy``      float32 ``[H, 3]``: future poses x, y (m), heading (rad), anchor ego frame
``ego_status.npy``      float32 ``[8]``: velocity (2), acceleration (2), command one-hot (4)
``velocity.npy``        float32 ``[2]`` (m/s, ego frame); ``acceleration.npy`` float32 ``[2]`` (m/s^2)
``command.npy``         float32 ``[4]``: left, straight, right, unknown (one-hot)
``history_poses.npy``   float32 ``[T, 3]``: the history poses in the anchor ego frame
``agents.npy``          float32 ``[1 + H, A, 8]``: agents at the anchor and each future time (anchor ego frame)
``ego_shape.npy``       float32 ``[3]``: the ego box, length, width, pose to box centre (m); shards
                        written before it existed read the box of their json's ``source``
                        (:func:`drivelaw.data.schema.ego_shape_of`)
``map.json``            ``drivable_area`` / ``lane_centerlines`` in the anchor ego frame (m)
``json``                ``key``, ``prompt``, the source clip's meta (``source_schema``, ``source``,
                        ``scene``, ``split``, ``fps``, ...; when the cache ran through
                        :class:`AnchoredPlanningView`), ``source_key``, ``anchor_index``,
                        ``anchor_timestamp_us``, and ``features``: the provenance record
======================  ====================================================================

``json["features"]`` holds ``schema`` (``drivelaw.features/1``), the fingerprints ``dit``, ``vae``
and ``text_encoder`` (:func:`drivelaw.models.fingerprint.model_fingerprint`; for the ``image`` /
``vlm`` representations ``dit`` is the backbone's and the others are null), ``representation``,
``denoise_step``, ``sampling_steps``, ``blocks``, ``pool``, ``future_latent_frames``,
``history_rate_hz``, the storage ``dtype``, the shape ``levels`` / ``tokens`` / ``dim``, the
planning view (``history_frames``, ``width``, ``height``, ``future_poses``, ``future_rate_hz``, and
``view_history_rate_hz``, the history frames' rate, which ``history_rate_hz``, the planner's RoPE
rate, need not be) and the trainer ``precision``. :class:`FeatureDataModule` takes the first sample's record as
:attr:`~FeatureDataModule.provenance` and skips (and counts) samples whose record differs, naming the
field; ``ChainedPlanner.setup`` refuses to train when the fields of :data:`PLANNER_FIELDS` are not
its own (:func:`drivelaw.lit.shard_provenance.check_feature_provenance`).

The future-frame noise of the denoise step is drawn per sample key
(``drivelaw.diffusion.keyed_noise``), so a sample's features do not depend on the batch, the rank
or the worker count, and can be recomputed online:
``planner.compute_features({**one_example_batch, "key": [feature_key]}, keyed=True)``.

Training from features: keep the stage config, freeze the DiT and swap the data module. The
planning-view fields such as ``width`` are dropped with the class change, but ``train_shards`` /
``val_shards`` carry over: give both (stage 3's clip ``val_shards`` would be refused at setup), or
``--data.val_shards=null --trainer.limit_val_batches=0``::

    drivelaw fit --config configs/stage3.yaml --config configs/ablations/video_mode_frozen.yaml \\
        --data drivelaw.data.FeatureDataModule \\
        --data.train_shards='[features/train-features-*.tar]' \\
        --data.val_shards='[features/val-features-*.tar]'

Put ``configs/tiny.yaml`` before ``--data ...`` when using it, and repeat any ``--model.init_args.*``
override the cache was made with (``feature_blocks``, ``feature_pool``, ``denoise_step``): the
planner's start-up check names the ones that differ. The DiT is still built (its fingerprint is
checked) but never runs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from drivelaw.data.datamodules import DerivedShardDataModule
from drivelaw.data.planning_view import PLANNING_VIEW_FIELDS, PlanningView, anchor_key
from drivelaw.data.provenance import provenance_record, read_first_provenance
from drivelaw.data.schema import SchemaError, decode_json, decode_npy, ego_shape_of, encode_json, encode_npy

log = logging.getLogger("drivelaw.data")

FEATURE_SCHEMA = "drivelaw.features/1"
FEATURE_DTYPES = {"float16": np.float16, "float32": np.float32, "bfloat16": np.uint16}
"""Storage dtype name -> numpy dtype of ``features.npy`` (bfloat16 is stored as its raw uint16 bits)."""
ARRAY_KEYS = ("trajectory.npy", "ego_status.npy", "velocity.npy", "acceleration.npy", "command.npy", "history_poses.npy")
PLANNING_KEYS = (*ARRAY_KEYS, "agents.npy", "map.json")
"""The planning example's targets and scene, shared by feature and planning-latent samples."""
EGO_SHAPE_KEY = "ego_shape.npy"
"""The ego box ``[3]``: written beside :data:`PLANNING_KEYS`, optional on read (older shards lack it)."""
FEATURE_KEYS = ("features.npy", *PLANNING_KEYS, "json")
PROVENANCE_KEYS = ("schema", "dit", "representation", "denoise_step", "sampling_steps", "blocks", "pool",
                   "future_latent_frames", "dtype", "levels", "tokens", "dim")  # fmt: skip
"""Fields every ``json["features"]`` record must have."""
PLANNER_FIELDS = {
    "representation": "representation",
    "dit": None,
    "vae": None,
    "text_encoder": None,
    "denoise_step": "denoise_step",
    "sampling_steps": "sampling_steps",
    "blocks": "feature_blocks",
    "pool": "feature_pool",
    "future_latent_frames": "future_latent_frames",
    "history_rate_hz": "history_rate_hz",
    "sampling_shift": "sampling_shift",
    "schedule": None,
    "feature_tokens": "feature_tokens",
    "constant_prompt": "constant_prompt",
}
"""Provenance fields a planner must share with the shards -> its hyperparameter (None: a model
fingerprint or, for ``schedule``, the scheduler config of the pretrained folder)."""


# ---------------------------------------------------------------------------------------------
# Keys, noise, provenance
# ---------------------------------------------------------------------------------------------


def feature_key(clip_key: str, anchor_index: int | None) -> str:
    """``<clip key>-a<anchor index>``, or the clip key when the anchor is unknown (the planning
    view's :func:`~drivelaw.data.planning_view.anchor_key`, so that a cached sample and the example
    it was cached from, evaluated at every anchor, share their key)."""
    return anchor_key(clip_key, anchor_index)


def feature_provenance(meta: dict) -> dict:
    """``json["features"]`` of a feature sample, checked; raises :class:`SchemaError` naming the problem."""
    instead = "a drivelaw.clip/1 shard? cache it with `drivelaw cache-features`, or read it with PlanningDataModule"
    provenance = provenance_record(meta, "features", FEATURE_SCHEMA, PROVENANCE_KEYS, instead, "drivelaw cache-features")
    if provenance["dtype"] not in FEATURE_DTYPES:
        raise SchemaError(f"json['features'] dtype is {provenance['dtype']!r}, expected one of {list(FEATURE_DTYPES)}")
    return provenance


def check_same_provenance(found: dict, expected: dict) -> None:
    """Raise :class:`SchemaError` naming every field in which ``found`` differs from ``expected``."""
    names = list(dict.fromkeys([*expected, *found]))
    other = [k for k in names if found.get(k) != expected.get(k)]
    if other:
        differ = ", ".join(f"{k}={found.get(k)} (first shard: {expected.get(k)})" for k in other)
        raise SchemaError(f"features of another provenance: {differ}; shards of two cache-features runs are mixed, keep only one")


def read_provenance(urls: list[str]) -> dict:
    """``json["features"]`` of the first readable feature sample in ``urls`` (in order)."""
    return read_first_provenance(urls, feature_provenance, FEATURE_SCHEMA)


# ---------------------------------------------------------------------------------------------
# Encoding
# ---------------------------------------------------------------------------------------------


def encode_features(features: torch.Tensor, dtype: str) -> np.ndarray:
    """``[L, N, D]`` float tensor -> the array stored in ``features.npy`` (see :data:`FEATURE_DTYPES`)."""
    features = features.detach().cpu()
    if dtype == "bfloat16":
        return features.to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    array = features.float().numpy().astype(FEATURE_DTYPES[dtype])
    if not np.isfinite(array).all():
        raise RuntimeError(f"the features overflow {dtype} (or are NaN): cache with --dtype bfloat16 or float32")
    return array


def decode_features(array: np.ndarray, dtype: str) -> torch.Tensor:
    """The stored ``features.npy`` array -> float32 ``[L, N, D]``."""
    if array.dtype != FEATURE_DTYPES[dtype]:
        raise SchemaError(f"features.npy is {array.dtype}, json['features'] says {dtype} (stored as {np.dtype(FEATURE_DTYPES[dtype]).name})")
    if dtype == "bfloat16":
        return torch.from_numpy(array.view(np.int16).copy()).view(torch.bfloat16).float()
    return torch.from_numpy(array.astype(np.float32))


def _numpy(value) -> np.ndarray:
    return value.detach().cpu().float().numpy() if isinstance(value, torch.Tensor) else np.asarray(value, np.float32)


def _json_points(points) -> list[list[float]]:
    """``[N, 2]`` float32 points as short JSON numbers that read back as the same float32: each value
    rounded to the fewest decimals (0-9) that keep it, else float32's shortest repr. Vectorized: a
    ``str`` per value made this 60 % of a cached sample's encoding (a map holds ~10k values)."""
    values = _numpy(points).astype(np.float32).reshape(-1)
    wide = values.astype(np.float64)
    out, pending = wide.copy(), np.ones(values.shape, dtype=bool)
    for decimals in range(10):
        rounded = np.round(wide, decimals)
        exact = pending & (rounded.astype(np.float32) == values)
        out[exact] = rounded[exact]
        pending &= ~exact
    for index in np.flatnonzero(pending):  # very small values, NaN, inf
        out[index] = float(str(values[index]))
    return out.reshape(-1, 2).tolist()


def encode_planning_fields(example: dict) -> dict:
    """The planning example's targets and scene (:data:`PLANNING_KEYS`) as sample entries (suffix -> bytes)."""
    map_data = example.get("map") or {}
    sample = {name: encode_npy(_numpy(example[name.removesuffix(".npy")]).astype(np.float32)) for name in ARRAY_KEYS}
    sample["agents.npy"] = encode_npy(_numpy(example["agents"]).astype(np.float32))
    if "ego_shape" in example:
        sample[EGO_SHAPE_KEY] = encode_npy(_numpy(example["ego_shape"]).astype(np.float32))
    sample["map.json"] = encode_json({name: [_json_points(item) for item in map_data.get(name, [])]
                                      for name in ("drivable_area", "lane_centerlines")})  # fmt: skip
    return sample


def feature_sample(key: str, example: dict, features: np.ndarray, provenance: dict, meta: dict | None = None) -> dict:
    """The WebDataset sample of one planning example (its batch row) and its stored features."""
    record = {
        **(meta or {}),
        "key": key,
        "prompt": str(example.get("prompt", "")),
        "future_events": str(example.get("events", "")),
        "features": provenance,
    }
    return {"__key__": key, "features.npy": encode_npy(features), **encode_planning_fields(example), "json": encode_json(record)}


# ---------------------------------------------------------------------------------------------
# The view that tags an example with its source (used while caching)
# ---------------------------------------------------------------------------------------------


@dataclass
class AnchoredPlanningView(PlanningView):
    """:class:`PlanningView` plus ``clip_meta``: the source clip's meta (``source_schema`` instead of
    ``schema``), ``source_key``, ``anchor_index`` and ``anchor_timestamp_us``, for the feature cache."""

    def __call__(self, sample: dict, epoch: int = 0) -> dict:
        clip = self.parse(sample)
        anchor = self.anchor_index(clip.timestamps_us, clip.key, epoch)
        example = self.example(clip, anchor)
        example["clip_meta"] = self.clip_meta(clip, anchor)
        return example

    @staticmethod
    def clip_meta(clip, anchor: int) -> dict:
        """The source clip's meta tagged with the anchor (see the class docstring)."""
        meta = dict(clip.meta)
        meta["source_schema"] = meta.pop("schema", None)
        return {**meta, "source_key": clip.key, "anchor_index": int(anchor),
                "anchor_timestamp_us": int(clip.timestamps_us[anchor])}  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


def _array(sample: dict, name: str, ndim: int, shape: tuple[int | None, ...] = ()) -> np.ndarray:
    array = decode_npy(sample[name])
    if array.dtype != np.float32 or array.ndim != ndim or any(s is not None and s != a for s, a in zip(shape, array.shape)):
        expected = "x".join("?" if s is None else str(s) for s in shape) if shape else f"{ndim}-d"
        raise SchemaError(f"{name} is {array.dtype}{list(array.shape)}, expected a float32 [{expected}] array")
    return array


@dataclass
class FeatureView:
    """Turns a raw feature sample into a planning example with ``features`` (no decoding, no model)."""

    provenance: dict | None = None
    """Samples of another provenance are refused; ``None`` accepts any."""
    train: bool = True
    """Train-split examples leave out ``map`` (see :func:`decode_planning_fields`); cached features
    have one anchor, so nothing else differs."""
    seed: int = 0

    def __call__(self, sample: dict, epoch: int = 0) -> dict:
        if "json" not in sample:
            raise SchemaError(f"sample is missing key 'json' (required by {FEATURE_SCHEMA})")
        meta = decode_json(sample["json"])
        provenance = feature_provenance(meta)  # a clip sample fails here, saying so
        if self.provenance is not None:
            check_same_provenance(provenance, self.provenance)
        for name in FEATURE_KEYS:
            if name not in sample:
                raise SchemaError(f"sample is missing key {name!r} (required by {FEATURE_SCHEMA})")
        stored = decode_npy(sample["features.npy"])
        shape = (provenance["levels"], provenance["tokens"], provenance["dim"])
        if stored.shape != shape:
            raise SchemaError(f"features.npy is {list(stored.shape)}, json['features'] says levels x tokens x dim = {list(shape)}")
        features = decode_features(stored, provenance["dtype"])  # (L, N, D)
        return {
            "key": sample["__key__"],
            "features": list(features.unbind(0)),  # L x (N, D)
            **decode_planning_fields(sample, meta, with_map=not self.train),
            "prompt": str(meta.get("prompt", "")),
            "events": str(meta.get("future_events", "")),
        }


def decode_planning_fields(sample: dict, meta: dict, with_map: bool = True) -> dict:
    """The :data:`PLANNING_KEYS` (and ``ego_shape.npy``) of a derived sample as a planning example's
    tensors (shapes checked); ``meta`` is the sample's decoded ``json``, whose source names the ego
    box of a sample without ``ego_shape.npy``.

    ``with_map=False`` leaves out ``map``: only evaluation draws on it, and its JSON is most of a
    sample's decoding (a synthetic clip's 134 KB map: 75 % of 13 ms)."""
    trajectory = _array(sample, "trajectory.npy", 2, (None, 3))  # (H, 3)
    velocity = _array(sample, "velocity.npy", 1, (2,))
    acceleration = _array(sample, "acceleration.npy", 1, (2,))
    command = _array(sample, "command.npy", 1, (4,))
    ego_status = _array(sample, "ego_status.npy", 1, (8,))
    history_poses = _array(sample, "history_poses.npy", 2, (None, 3))
    agents = _array(sample, "agents.npy", 3, (trajectory.shape[0] + 1, None, 8))
    example = {
        "history_poses": torch.from_numpy(history_poses),
        "velocity": torch.from_numpy(velocity),
        "acceleration": torch.from_numpy(acceleration),
        "command": torch.from_numpy(command),
        "ego_status": torch.from_numpy(ego_status),
        "trajectory": torch.from_numpy(trajectory),
        "agents": torch.from_numpy(agents),
        "ego_shape": torch.from_numpy(_ego_shape(sample, meta)),  # (3,)
    }
    if with_map:
        map_data = decode_json(sample["map.json"])
        example["map"] = {name: [np.asarray(item, np.float32).reshape(-1, 2) for item in map_data.get(name, [])]
                          for name in ("drivable_area", "lane_centerlines")}  # fmt: skip
    return example


def _ego_shape(sample: dict, meta: dict) -> np.ndarray:
    """float32 ``(3,)``: the stored ``ego_shape.npy``, else the box of the json's clip meta."""
    if EGO_SHAPE_KEY in sample:
        shape = _array(sample, EGO_SHAPE_KEY, 1, (3,))
        if not np.isfinite(shape).all() or (shape[:2] <= 0).any():
            raise SchemaError(f"{EGO_SHAPE_KEY} is {shape.tolist()}: length and width must be positive, all finite (m)")
        return shape
    return ego_shape_of(meta).as_array()


class FeatureDataModule(DerivedShardDataModule):
    """Stage 3 from ``drivelaw.features/1`` shards: a PlanningDataModule batch without ``history``
    (``trajectory`` ``(B, H, 3)``, ``ego_status`` ``(B, 8)``, ``velocity``, ``acceleration``,
    ``command``, ``history_poses``, ``agents`` ``(B, 1 + H, A, 8)``, ``ego_shape`` ``(B, 3)``,
    ``map``, ``prompt``, ``key``)
    plus ``features``: a list of L float32 tensors ``(B, N, D)``.

    :meth:`setup` reads :attr:`provenance` (``json["features"]`` of the first sample of the first
    train shard, else val, else test); samples of another provenance are skipped and counted like
    any bad sample, and ``ChainedPlanner.setup`` checks it against the planner.
    """

    view_class = FeatureView
    made_by = "drivelaw cache-features"

    @property
    def planning_view(self) -> dict:
        """The planning view the cached features came from, as far as the shards record it (empty before
        :meth:`setup`). The record's ``history_rate_hz`` is the planner's RoPE rate; the frames' rate is
        ``view_history_rate_hz`` (caches written before it existed: unknown)."""
        record = self.provenance or {}
        view = {name: record[name] for name in PLANNING_VIEW_FIELDS if name in record and name != "history_rate_hz"}
        if "view_history_rate_hz" in record:
            view["history_rate_hz"] = record["view_history_rate_hz"]
        return view

    def setup(self, stage: str | None = None) -> None:
        if self.provenance is None:
            # Fails now, not at the first validation, when a split holds other shards (stage 3's clip
            # val_shards that survived the class change, or a cache of another run).
            self.provenance = self.read_split_provenance(read_provenance, check_same_provenance)
            log.info("feature shards: %s", self.provenance)
        self.view = FeatureView(self.provenance)
        super().setup(stage)
