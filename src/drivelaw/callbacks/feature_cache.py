"""``DenoiseStepLatentCache``: write the planner's Video DiT features at denoise step k to feature shards.

Add it to a ``predict`` run of a ``ChainedPlanner`` over a ``PlanningDataModule`` (what
``drivelaw cache-features`` does); each rank writes ``<out_dir>/<split>-features-r<rank>-%06d.tar``
in the ``drivelaw.features/1`` layout of :mod:`drivelaw.data.features`.

Per batch:

1. ``on_predict_batch_start`` computes the features of the whole batch in one pass, with the
   future-frame noise drawn per feature sample key (:func:`~drivelaw.diffusion.keyed_noise.keyed_randn`,
   as ``drivelaw test`` and ``predict`` draw it), under the trainer's precision, and puts them into
   the batch as ``batch["features"]``; ``predict_step`` then plans from them (no second DiT pass)
   and returns them. So a sample's cached features are
   ``planner.compute_features({**that_example, "key": [feature_key]}, keyed=True)`` up to float
   rounding (batched matmuls), whatever the batch size, rank or worker count. (Online frozen
   training draws fresh noise every step instead; the cache fixes one draw per sample.)
2. ``on_predict_batch_end`` writes the ``features`` that ``predict_step`` returned (or the batch's)
   in ``dtype`` with everything the planner and the metrics need from the example; on several
   ranks, only the real rows (a padding batch evens the ranks' steps: :mod:`drivelaw.data.padding`),
   so the ranks' shards together hold every sample of the split once.

Before the first batch rank 0 prints the split it caches; after the first batch it prints the bytes
per sample (``L x N x D x itemsize`` of the features plus the other members and tar headers) and
the projection for the whole split (samples counted from the clip shards' ``.json`` members
without reading the data: an upper bound, since clips too short for the planning view are
skipped); at the end, the totals over all ranks.
"""

from __future__ import annotations

import io
import logging
import sys
import tarfile
from pathlib import Path
from typing import Literal

import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_warn

from drivelaw.data.features import (
    FEATURE_DTYPES,
    FEATURE_SCHEMA,
    encode_features,
    feature_key,
    feature_sample,
)
from drivelaw.data.padding import PADDING, real_rows
from drivelaw.data.schema import SPLITS
from drivelaw.data.writer import ShardSink, tar_writer

log = logging.getLogger("drivelaw.callbacks")

FeatureDtype = Literal["float16", "bfloat16", "float32"]


def human_bytes(count: float) -> str:
    """``1.23 GB``-style decimal size."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(count) < 1000 or unit == "PB":
            return f"{count:,.0f} {unit}" if unit == "B" else f"{count:,.2f} {unit}"
        count /= 1000
    raise AssertionError


def sample_tar_bytes(sample: dict) -> int:
    """Bytes ``sample`` takes in a shard: its members' data and tar headers, written as ShardSink does."""
    writer = tar_writer(io.BytesIO())
    writer.write(sample)
    return writer.tarstream.offset


def count_samples(urls: list[str]) -> int:
    """Samples in WebDataset shards, counted from their ``<key>.json`` members (headers only)."""
    count = 0
    for url in urls:
        try:
            with tarfile.open(url) as tar:
                count += sum(1 for member in tar if member.isfile() and Path(member.name).name.split(".", 1)[-1] == "json")
        except (OSError, tarfile.TarError, EOFError) as error:
            log.warning("cannot count the samples of %s: %s", url, error)
    return count


def split_urls(trainer) -> list[str]:
    """The shard files the predict run reads (all ranks), when the data module says."""
    datasets = getattr(getattr(trainer, "datamodule", None), "datasets", None) or {}
    stream = datasets.get("predict")
    return list(getattr(stream, "urls", []))


def sample_keys(batch: dict) -> list[str]:
    """The feature sample keys of a batch: ``<clip>-a<anchor>`` when the view says the anchor."""
    metas = batch.get("clip_meta") or [None] * len(batch["key"])
    return [feature_key(key, (meta or {}).get("anchor_index")) for key, meta in zip(batch["key"], metas)]


@torch.no_grad()
def keyed_features(pl_module, batch: dict, keys: list[str]) -> list[torch.Tensor]:
    """``pl_module.compute_features`` of the batch, each example's noise drawn for its feature key: ``[(B, N, D)]``."""
    return pl_module.compute_features({**batch, "key": keys}, keyed=True)


class DenoiseStepLatentCache(Callback):
    def __init__(
        self,
        out_dir: str,
        split: Literal["train", "val", "test"] = "train",
        dtype: FeatureDtype = "float16",
        samples_per_shard: int = 100,
        overwrite: bool = False,
    ) -> None:
        """
        Args:
            out_dir: Folder of the feature shards.
            split: Name of the split in the shard names; must be the data module's ``predict_split``.
            dtype: Storage dtype of ``features.npy``: float16, bfloat16 (stored as raw uint16 bits) or float32.
            samples_per_shard: Samples per output shard.
            overwrite: Delete this split's feature shards in ``out_dir`` first (else they are refused).
        """
        super().__init__()
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if dtype not in FEATURE_DTYPES:
            raise ValueError(f"dtype must be one of {list(FEATURE_DTYPES)}, got {dtype!r}")
        if samples_per_shard < 1:
            raise ValueError(f"samples_per_shard={samples_per_shard} must be >= 1")
        self.out_dir = Path(out_dir).expanduser()
        self.split, self.dtype = split, dtype
        self.samples_per_shard = samples_per_shard
        self.overwrite = overwrite
        self.provenance: dict | None = None
        self.sink: ShardSink | None = None
        self.written = 0
        self.bytes_per_sample: int | None = None
        self.split_samples: int | None = None

    # -- set-up ---------------------------------------------------------------------------------

    def old_outputs(self) -> list[Path]:
        """This split's shards (all ranks; finished or ``.tar.tmp``) already in :attr:`out_dir`."""
        pattern = f"{self.split}-features-*"
        return sorted(self.out_dir.glob(f"{pattern}.tar")) + sorted(self.out_dir.glob(f"{pattern}.tar.tmp"))

    def setup(self, trainer, pl_module, stage: str) -> None:
        if stage != "predict":
            return
        if not hasattr(pl_module, "compute_features"):
            raise ValueError(f"DenoiseStepLatentCache needs a drivelaw.lit.planner.ChainedPlanner, got {type(pl_module).__name__}")
        datamodule = getattr(trainer, "datamodule", None)
        predict_split = getattr(datamodule, "predict_split", self.split)
        if predict_split != self.split:
            raise ValueError(
                f"the data module predicts its {predict_split!r} split but the cache names its shards {self.split!r}: "
                f"set data.init_args.predict_split: {self.split} (or the callback's split: {predict_split})"
            )
        if getattr(pl_module.hparams, "video_mode", "frozen") != "frozen":
            rank_zero_warn(
                f"video_mode={pl_module.hparams.video_mode!r}: feature shards serve only frozen training "
                "(configs/ablations/video_mode_frozen.yaml); they hold the features of the DiT as it is now"
            )
        old = self.old_outputs()  # every rank looks before rank 0 deletes anything
        if old and not self.overwrite:
            raise FileExistsError(
                f"{self.out_dir} already holds {len(old)} {self.split}-features shard file(s) (from an earlier or "
                "interrupted run); pass overwrite (cache-features --overwrite) to replace them, or choose another folder"
            )
        if trainer.is_global_zero:
            for path in old:
                path.unlink(missing_ok=True)
        trainer.strategy.barrier("feature-cache-setup")
        # Fingerprints of the models as the config built them, before the strategy moves or casts them
        # (imported here: the fingerprints import diffusers, which `import drivelaw.callbacks` need not).
        from drivelaw.lit.shard_provenance import feature_source_provenance

        view = getattr(datamodule, "view", None)
        self.provenance = {
            "schema": FEATURE_SCHEMA,
            **feature_source_provenance(pl_module),
            "dtype": self.dtype,
            **{name: getattr(view, name) for name in ("history_frames", "width", "height", "future_poses", "future_rate_hz") if hasattr(view, name)},
            # The frames' rate; the source's history_rate_hz above is the planner's RoPE rate (imported official weights: 1.0).
            **({"view_history_rate_hz": float(view.history_rate_hz)} if hasattr(view, "history_rate_hz") else {}),
            "precision": str(trainer.precision),
        }

    def on_predict_start(self, trainer, pl_module) -> None:
        self.sink = ShardSink(self.out_dir, self.split, f"features-r{trainer.global_rank}", max_count=self.samples_per_shard)
        self.written, self.bytes_per_sample = 0, None
        if trainer.is_global_zero:
            urls = split_urls(trainer)
            clips = count_samples(urls) if urls else None
            # With --anchors all a clip becomes one sample per valid anchor: the clip count is no bound.
            per_clip = bool(getattr(getattr(trainer, "datamodule", None), "expand_examples", False))
            self.split_samples = None if per_clip else clips
            p = self.provenance
            where = (f"{clips} clip(s) in {len(urls)} shard(s)" + (", every valid anchor of each" if per_clip else "")
                     if urls else "the predict split")  # fmt: skip
            print(
                f"feature cache: {self.split} split, {where} -> {self.out_dir}; {p['representation']} features of "
                f"blocks {p['blocks']} at denoise step {p['denoise_step']}/{p['sampling_steps']}, pool {p['pool']}, "
                f"stored as {self.dtype}"
            )
            sys.stdout.flush()

    # -- per batch ------------------------------------------------------------------------------

    def on_predict_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0) -> None:
        if "features" in batch:
            return
        with trainer.precision_plugin.predict_step_context():
            batch["features"] = keyed_features(pl_module, batch, sample_keys(batch))

    def on_predict_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        features = outputs.get("features") if isinstance(outputs, dict) else None
        if features is None:
            features = batch.get("features")
        keys = sample_keys(batch)
        if features is None:
            with trainer.precision_plugin.predict_step_context():
                features = keyed_features(pl_module, batch, keys)
        stacked = torch.stack([level.detach().float().cpu() for level in features], dim=1)  # (B, L, N, D)
        metas = batch.get("clip_meta") or [None] * len(keys)
        if self.provenance.get("levels") is None:
            _, levels, tokens, dim = stacked.shape
            self.provenance.update(levels=int(levels), tokens=int(tokens), dim=int(dim))
            # The noise level the denoise step sits at for these frames (informational: not compared on read).
            sigma = getattr(pl_module.features, "last_feature_sigma", None)
            if sigma is not None:
                self.provenance["feature_sigma"] = float(sigma)
        real = real_rows(batch)  # several ranks: padding rows (drivelaw.data.padding) were computed, are not written
        for row, (key, meta) in enumerate(zip(keys, metas)):
            if real is not None and not bool(real[row]):
                continue
            example = {name: value[row] for name, value in batch.items() if name not in ("features", PADDING)}
            sample = feature_sample(key, example, encode_features(stacked[row], self.dtype), self.provenance, meta)
            if self.bytes_per_sample is None:
                self._report_size(trainer, sample)
            self.sink.write(sample)
            self.written += 1

    def _report_size(self, trainer, sample: dict) -> None:
        p = self.provenance
        itemsize = FEATURE_DTYPES[self.dtype]().itemsize
        features = p["levels"] * p["tokens"] * p["dim"] * itemsize
        self.bytes_per_sample = sample_tar_bytes(sample)
        rest = self.bytes_per_sample - features
        if not trainer.is_global_zero:
            return
        print(
            f"feature cache: {self.bytes_per_sample:,} bytes per sample = features {p['levels']} x {p['tokens']} x "
            f"{p['dim']} x {itemsize} B ({self.dtype}) = {features:,} B + {rest:,} B other members and tar headers"
        )
        if self.split_samples is not None:
            total = self.split_samples * self.bytes_per_sample
            print(
                f"feature cache: projected size of the {self.split} split: {self.split_samples:,} sample(s) x "
                f"{self.bytes_per_sample:,} B = {human_bytes(total)} (at most: clips too short for the planning view are skipped)"
            )
        sys.stdout.flush()

    # -- end ------------------------------------------------------------------------------------

    def on_predict_end(self, trainer, pl_module) -> None:
        written = self.sink.close() if self.sink is not None else []
        local = torch.tensor([self.written, sum(path.stat().st_size for path in written), len(written)], dtype=torch.float64)
        totals = trainer.strategy.reduce(local.to(pl_module.device), reduce_op="sum").cpu().long().tolist()
        self.sink = None
        if trainer.is_global_zero:
            samples, size, shards = totals
            per_sample = f", {size / samples:,.0f} bytes per sample" if samples else ""
            print(f"feature cache: {samples} sample(s) in {shards} shard(s), {human_bytes(size)}{per_sample} -> {self.out_dir}")

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        if self.sink is not None:
            self.sink.abort()
            self.sink = None
