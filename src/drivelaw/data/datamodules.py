"""LightningDataModules over ``drivelaw.clip/1`` shards: the video view (stages 1-2) and the
planning view (stage 3).

Each is a bundle of config fields that LightningCLI fills from YAML; the rank and world size
arrive from the trainer in :meth:`setup`. With ``source: synthetic`` the shards are generated on
first use (in :meth:`prepare_data`, on one process per node) into a cache folder keyed by the
synthetic parameters, so ``drivelaw fit --config configs/tiny.yaml`` needs no data preparation.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import lightning as L
import numpy as np
import torch

from drivelaw.data.collate import collate_clips
from drivelaw.data.pipeline import RANK_SPLITS, ClipStream, EpochLoader, RankSplit, Transform, expand_shards
from drivelaw.data.planning_view import PlanningView
from drivelaw.data.prompts import MotionWindow
from drivelaw.data.schema import SchemaError
from drivelaw.data.synth.events import EventMix
from drivelaw.data.synthetic import SynthSpec, clip_timestamps_us, synthetic_shards
from drivelaw.data.video_view import VideoView, uint8_to_model
from drivelaw.data.worker_batches import WorkerCollate
from drivelaw.distributed import any_rank
from drivelaw.errors import ConfigError

log = logging.getLogger(__name__)

Stage = Literal["train", "val", "test"]
FRAME_KEYS = ("video", "history", "future")
"""Batch entries that hold frames ``(B, 3, T, H, W)``."""
PREFETCH_FACTOR = 2
"""Batches each DataLoader worker prepares ahead (torch's default)."""


def training_epoch(trainer: L.Trainer) -> int:
    """The epoch of the training pass the fit loop asks its loader for: ``current_epoch``, or the
    next one when it restores a checkpoint written at ``on_train_batch_end`` of an epoch's last batch
    (``ModelCheckpoint(every_n_train_steps)``): Lightning (2.6) then makes the pass's iterator
    first and moves ``current_epoch`` on after. The rule is Lightning's own (``_FitLoop.reset``)."""
    epoch, loop = trainer.current_epoch, trainer.fit_loop
    total = loop.epoch_loop.batch_progress.total
    at_batch_end = total.ready == total.started == total.processed == total.completed + 1
    if loop.restarting and at_batch_end and loop.epoch_loop.batch_progress.is_last_batch:
        return epoch + 1
    return epoch


@dataclass(frozen=True)
class SyntheticData:
    """Parameters of the synthetic shards used when ``source: synthetic``."""

    train_scenes: int = 64
    """Clips in the train split."""
    val_scenes: int = 16
    """Clips in the val split."""
    test_scenes: int | None = None
    """Clips in the test split, scenes of their own (null: as many as ``val_scenes``)."""
    frames: int = 49
    """Frames per clip (49 at 8 Hz = 6 s covers both the video and the planning view)."""
    fps: float = 8.0
    """Frame rate of the clips (Hz)."""
    width: int = 256
    """Rendered width (pixels)."""
    height: int = 128
    """Rendered height (pixels)."""
    seed: int = 0
    """World seed."""
    scenes_per_shard: int = 8
    """Clips per shard (more shards let more ranks x workers read in parallel)."""
    workers: int = 1
    """Processes that render on first use."""
    events: EventMix = field(default_factory=EventMix)
    """Share of scenes built around an event only the camera shows (red light, lead stopping,
    crossing car, curve at speed); ``drivelaw.data.synth.events``."""
    draw_future_frames: bool = True
    """False: draw only the frames a planning view without ``with_future_frames`` reads (its
    history), in about 60 % of the time; the later frames of the clips are black. Poses, agents and
    map are unchanged, and so are the history frames, pixel for pixel."""

    def spec(self, split: str, drawn_frames: int | None = None) -> SynthSpec:
        """The shards of ``split``, their first ``drawn_frames`` frames drawn (None: all)."""
        scenes = {"train": self.train_scenes, "val": self.val_scenes}.get(split)
        if scenes is None:
            scenes = self.val_scenes if self.test_scenes is None else self.test_scenes
        return SynthSpec(scenes, self.seed, split, self.frames, self.fps, self.width, self.height, self.scenes_per_shard,
                         self.events, drawn_frames)  # fmt: skip


class ClipDataModule(L.LightningDataModule):
    """Shared plumbing of the two DataModules below, which differ only in their view."""

    def __init__(
        self,
        train_shards: list[str] | None = None,
        val_shards: list[str] | None = None,
        test_shards: list[str] | None = None,
        source: Literal["shards", "synthetic"] = "shards",
        synthetic: SyntheticData | None = None,
        cache_dir: str | None = None,
        batch_size: int = 4,
        num_workers: int = 4,
        shuffle_buffer: int = 64,
        seed: int = 0,
        max_skip_fraction: float = 0.1,
        predict_split: Stage = "val",
        rank_split: RankSplit = "shard",
        memory_cache_gb: float = 0.0,
    ) -> None:
        """
        Args:
            train_shards: Shard patterns of the train split (brace patterns, globs or folders).
            val_shards: Shard patterns of the validation split.
            test_shards: Shard patterns of the test split (defaults to ``val_shards``).
            source: ``shards`` reads the patterns above; ``synthetic`` generates shards on first use.
            synthetic: Parameters of the synthetic shards (``source: synthetic``).
            cache_dir: Where synthetic shards are cached (default ``$DRIVELAW_CACHE`` or ``~/.cache/drivelaw``).
            batch_size: Examples per batch on each rank.
            num_workers: DataLoader worker processes per rank (decoding happens there).
            shuffle_buffer: Samples held for shuffling in each worker (train only).
            seed: Seed of the shard order, shuffling and random crops (mixed with the epoch).
            max_skip_fraction: Stop when more than this fraction of samples is bad.
            predict_split: Split that ``predict`` reads, always in the deterministic (validation)
                view and in shard order: ``drivelaw cache-features --split train`` sets ``train``.
            rank_split: How several ranks share a split: ``shard`` (each rank reads its own shards)
                or ``batch`` (each reads one process's stream and keeps its slice of every global
                batch: N ranks at ``batch_size`` b see exactly one process's batches at N x b, at N
                times the reading; for checks against one process, see ``drivelaw.data.pipeline``).
            memory_cache_gb: Raw shard bytes each reader (the process, or each DataLoader worker)
                keeps in memory per split after reading them once, so later epochs skip the tar
                parsing (:class:`~drivelaw.data.pipeline.ShardMemo`); 0 (default): none. For a split
                read many times that fits in memory (1024 tiny feature samples: 0.3 GB).
        """
        super().__init__()
        if predict_split not in ("train", "val", "test"):
            raise ValueError(f"predict_split must be train, val or test, got {predict_split!r}")
        if source not in ("shards", "synthetic"):
            raise ValueError(f"source must be 'shards' or 'synthetic', got {source!r}")
        if source == "shards" and not train_shards and not val_shards and not test_shards:
            raise ValueError("source: shards needs train_shards/val_shards patterns (or set source: synthetic)")
        if source == "synthetic" and (train_shards or val_shards or test_shards):
            given = [name for name, value in (("train_shards", train_shards), ("val_shards", val_shards),
                                              ("test_shards", test_shards)) if value]  # fmt: skip
            log.warning(
                "source: synthetic generates its own shards and ignores %s; set data.init_args.source: shards to "
                "read them", ", ".join(given),
            )
        if rank_split not in RANK_SPLITS:
            raise ValueError(f"rank_split must be 'shard' or 'batch', got {rank_split!r}")
        if batch_size < 1 or num_workers < 0:
            raise ValueError(f"batch_size={batch_size} must be >= 1 and num_workers={num_workers} >= 0")
        if not memory_cache_gb >= 0:
            raise ValueError(f"memory_cache_gb={memory_cache_gb} must be >= 0 (GB of shard bytes kept per reader; 0: none)")
        self.save_hyperparameters()
        self.shards = {"train": train_shards, "val": val_shards, "test": test_shards or val_shards}
        self.source = source
        self.synthetic = synthetic or SyntheticData()
        self.cache_dir = cache_dir
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.shuffle_buffer = shuffle_buffer
        self.seed = seed
        self.max_skip_fraction = max_skip_fraction
        self.predict_split: Stage = predict_split
        self.rank_split: RankSplit = rank_split
        self.memory_cache_gb = memory_cache_gb
        self.datasets: dict[str, ClipStream] = {}
        self.expand_examples = False
        """Set by tools whose view returns several examples per clip (``drivelaw cache-features --anchors all``)."""
        self.drawn_frames = None if source != "synthetic" or self.synthetic.draw_future_frames else self.frames_read()
        """Frames drawn from each synthetic clip's start (``synthetic.draw_future_frames: false``); None: all."""

    view: VideoView | PlanningView
    """Set by the subclass before ``super().__init__``: how a raw sample becomes an example."""

    def make_view(self, split: Stage) -> Transform:
        """The view for ``split``: random crops / anchors only for train."""
        return replace(self.view, train=split == "train", seed=self.seed)

    # -- Lightning hooks ------------------------------------------------------------------------

    def split_shards(self, split: Stage) -> list[str] | None:
        """The shard patterns ``split`` reads (synthetic ones are rendered first, once)."""
        if self.source == "synthetic":  # each split, test included, has scenes of its own
            return synthetic_shards(self.synthetic.spec(split, self.drawn_frames), self.cache_dir, self.synthetic.workers)
        return self.shards[split]

    def frames_read(self) -> int:
        """How many frames from a synthetic clip's start the view reads (``draw_future_frames: false``):
        a video view reads them all, so it refuses the flag."""
        raise ConfigError(
            f"data.init_args.synthetic.draw_future_frames: false is for a planning view (PlanningDataModule without "
            f"with_future_frames); {type(self).__name__} reads every frame: remove it"
        )

    def prepare_data(self) -> None:
        if self.source == "synthetic":
            state = getattr(getattr(self, "trainer", None), "state", None)
            fn = str(getattr(getattr(state, "fn", None), "value", "fit"))
            splits = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",)}.get(fn, (self.predict_split,))
            for split in splits:
                self.split_shards(split)

    def setup(self, stage: str | None = None) -> None:
        predicting = stage == "predict"
        splits: tuple[Stage, ...] = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",)}.get(
            stage, (self.predict_split,) if predicting else ("val",)
        )
        rank, world_size = (self.trainer.global_rank, self.trainer.world_size) if self.trainer else (0, 1)
        for split in splits:
            shards = self.split_shards(split)
            if not shards:
                if split == "train" and not predicting:
                    raise ValueError("training needs train_shards (or source: synthetic)")
                continue
            view = replace(self.make_view(split), train=False) if predicting else self.make_view(split)
            many = bool(getattr(view, "many_examples", False))  # a planning view at every anchor
            stream = ClipStream(
                shards,
                view,
                shuffle=split == "train" and not predicting,
                shuffle_buffer=self.shuffle_buffer,
                seed=self.seed,
                max_skip_fraction=self.max_skip_fraction,
                expand_examples=self.expand_examples or many,
                memory_cache_bytes=int(self.memory_cache_gb * 2**30),
            )
            stream.set_distributed(rank, world_size, self.batch_size, self.rank_split, scored=stage != "fit")
            self.datasets["predict" if predicting else split] = stream

    def _loader(self, split: Stage) -> EpochLoader | list:
        if split not in self.datasets:
            return []
        collate, worker_init = collate_clips, None
        if self.num_workers > 0:
            # Slots per worker: its batches in flight, plus those the consumer holds (the current one
            # and the one Lightning fetched ahead, which come from two workers unless there is one).
            slots = PREFETCH_FACTOR + (2 if self.num_workers == 1 else 1)
            collate = WorkerCollate(collate_clips, FRAME_KEYS, self.num_workers, slots, self.batch_size)
            worker_init = collate.activate
        return EpochLoader(
            self.datasets[split],
            batch_size=self.batch_size,
            num_workers=self.num_workers,
            collate_fn=collate,
            worker_init_fn=worker_init,
            persistent_workers=self.num_workers > 0,  # started once per run; the epoch reaches them (EpochLoader)
            prefetch_factor=PREFETCH_FACTOR if self.num_workers > 0 else None,
            pin_memory=False,
            epoch_source=self._training_epoch if split == "train" else self._epoch,
            progress_source=self._trained_batches if split == "train" else None,
            any_rank=self._any_rank if self.datasets[split].uneven_ranks else None,
        )

    def _any_rank(self, flag: bool) -> bool:
        """Whether ``flag`` holds on any rank (every rank calls it at the same step)."""
        return any_rank(self.trainer.strategy, flag)

    def _epoch(self) -> int:
        return self.trainer.current_epoch if self.trainer else 0

    def _training_epoch(self) -> int:
        return training_epoch(self.trainer) if self.trainer else 0

    def _trained_batches(self) -> int:
        """Batches the trainer has trained on in this run, resumes included (for exact resume):
        Lightning's total, which, unlike its count of the epoch's batches, is never left stale."""
        return self.trainer.fit_loop.epoch_loop.batch_progress.total.processed if self.trainer else 0

    def on_after_batch_transfer(self, batch: dict, dataloader_idx: int) -> dict:
        """uint8 frames (``uint8_frames: true``) become [-1, 1] floats here, on the device."""
        for name in FRAME_KEYS:
            value = batch.get(name) if isinstance(batch, dict) else None
            if isinstance(value, torch.Tensor) and value.dtype == torch.uint8:
                batch[name] = uint8_to_model(value)
        return batch

    def train_dataloader(self):
        return self._loader("train")

    def val_dataloader(self):
        return self._loader("val")

    def test_dataloader(self):
        return self._loader("test")

    def predict_dataloader(self):
        return self._loader("predict")


class VideoClipDataModule(ClipDataModule):
    """Stages 1-2: ``video`` float ``(B, 3, T, H, W)`` in [-1, 1], ``ego`` ``(B, T, 8)``, ``prompt`` text, ``key``."""

    def __init__(
        self,
        num_frames: int = 25,
        width: int = 1280,
        height: int = 704,
        fps: float = 8.0,
        history_frames: int = 9,
        motion_window: MotionWindow = "past",
        uint8_frames: bool = False,
        **kwargs,
    ) -> None:
        """
        Args:
            num_frames: Frames per example; the causal VAE needs 8k+1.
            width: Frame width; a multiple of 32 (clips are scaled to cover it and center-cropped).
            height: Frame height; a multiple of 32.
            fps: Target frame rate (Hz); clips are resampled from their own rate.
            history_frames: Conditioning (past) frames; the prompt's "past T_h seconds".
            motion_window: Whether the prompt describes the past frames or the frames to generate.
            uint8_frames: Move frames through the DataLoader as uint8 and convert them to [-1, 1]
                after the batch reached the device (4x less inter-process traffic).
            **kwargs: The shared fields of :class:`ClipDataModule`.
        """
        self.view = VideoView(
            num_frames, width, height, fps, history_frames, motion_window=motion_window, uint8_frames=uint8_frames
        )
        super().__init__(**kwargs)


class PlanningDataModule(ClipDataModule):
    """Stage 3: history frames, ego status, the 8x3 future trajectory, agents and map (see PlanningView)."""

    def __init__(
        self,
        history_frames: int = 4,
        history_rate_hz: float = 2.0,
        future_poses: int = 8,
        future_rate_hz: float = 2.0,
        width: int = 512,
        height: int = 256,
        with_future_frames: bool = False,
        uint8_frames: bool = False,
        eval_anchors: Literal["first", "all"] = "first",
        anchor_rate_hz: float | None = None,
        prompt_future_s: float | None = None,
        agent_categories: list[str] | None = None,
        **kwargs,
    ) -> None:
        """
        Args:
            history_frames: Camera frames up to and including the anchor (NAVSIM: 4).
            history_rate_hz: Rate of the history frames (Hz).
            future_poses: Future poses to predict (NAVSIM: 8).
            future_rate_hz: Rate of the future poses (Hz); 8 at 2 Hz cover 4 s.
            width: History frame width (multiple of 32).
            height: History frame height (multiple of 32).
            with_future_frames: Also yield ``future`` frames at the pose times (the video loss of
                ``video_mode: isolated`` needs them).
            uint8_frames: Move frames through the DataLoader as uint8 and convert them to [-1, 1]
                after the batch reached the device.
            eval_anchors: Validation / test / predict examples per clip: ``first`` (the first anchor
                with enough history and future; NAVSIM's clips hold one) or ``all`` (every valid
                anchor on the ``anchor_rate_hz`` grid, keyed ``<clip key>-a<anchor index>``: the
                keyframes of a nuScenes scene, ``configs/nuscenes_eval.yaml``). Training always
                draws one anchor at random.
            anchor_rate_hz: Rate of the ``eval_anchors: all`` grid from each clip's first frame (Hz;
                nuScenes keyframes: 2); null: every frame.
            prompt_future_s: Future (s) the motion prompt names; null: ``future_poses / future_rate_hz``.
                Scoring a planner trained at 4 s on a 3 s horizon, keep 4: its prompts as in training.
            agent_categories: Category prefixes of the agents the metrics see (the clip json's
                ``agent_categories``); the others are marked invalid. Null: every agent.
                ``configs/nuscenes_eval.yaml`` keeps ``vehicle.`` and ``human.``, the boxes ST-P3 /
                UniAD / VAD rasterise for collision (no barriers, cones, debris, bicycle racks, animals).
            **kwargs: The shared fields of :class:`ClipDataModule`.
        """
        self.view = PlanningView(
            history_frames, history_rate_hz, future_poses, future_rate_hz, width, height, with_future_frames,
            uint8_frames=uint8_frames, eval_anchors=eval_anchors, anchor_rate_hz=anchor_rate_hz,
            prompt_future_s=prompt_future_s, agent_categories=None if agent_categories is None else tuple(agent_categories),
        )
        super().__init__(**kwargs)

    @property
    def planning_view(self) -> dict:
        """The planning view (:data:`~drivelaw.data.planning_view.PLANNING_VIEW_FIELDS`) these batches come from."""
        return self.view.record

    def frames_read(self) -> int:
        """The frames up to the last anchor's history: no anchor reads a later one without ``with_future_frames``."""
        spec = self.synthetic
        if self.view.with_future_frames:
            raise ConfigError(
                "data.init_args.synthetic.draw_future_frames: false leaves the future frames black, and "
                "with_future_frames: true (the video loss) reads them: set draw_future_frames: true"
            )
        timestamps = np.asarray(clip_timestamps_us(spec.frames, spec.fps))
        anchors = self.view.valid_anchors(timestamps)
        return spec.frames if len(anchors) == 0 else self.view.frames_needed(timestamps, int(anchors[-1]))

    def fit_trajectories(self, count: int) -> dict[str, torch.Tensor]:
        """``trajectory`` ``(N <= count, future_poses, 3)`` and ``ego_status`` ``(N, 8)`` of this rank's
        first training examples (the training view's anchors, epoch 0), read from ``ego.npy`` and
        ``json`` only: fitting the planner's trajectory statistics decodes no frame."""
        view = self.make_view("train")
        stream = ClipStream(self.split_shards("train"), view.trajectory_only, shuffle=True, shuffle_buffer=self.shuffle_buffer,
                            seed=self.seed, max_skip_fraction=self.max_skip_fraction)  # fmt: skip
        rank, world_size = (self.trainer.global_rank, self.trainer.world_size) if self.trainer else (0, 1)
        stream.set_distributed(rank, world_size, self.batch_size, self.rank_split)
        examples = list(itertools.islice(stream, count))
        if not examples:
            raise ValueError("no training example to fit the trajectory statistics on: check data.init_args.train_shards")
        return {name: torch.stack([example[name] for example in examples]) for name in ("trajectory", "ego_status")}


class DerivedShardDataModule(ClipDataModule):
    """Shared fields of the DataModules over derived shards (latent shards, feature shards).

    Subclasses name their view (``view_class``, built with the shards' provenance in ``setup``)
    and the command that writes their shards (``made_by``, for the error message).
    """

    view_class: type
    made_by: str

    def __init__(
        self,
        train_shards: list[str] | None = None,
        val_shards: list[str] | None = None,
        test_shards: list[str] | None = None,
        batch_size: int = 4,
        num_workers: int = 4,
        shuffle_buffer: int = 64,
        seed: int = 0,
        max_skip_fraction: float = 0.1,
        predict_split: Stage = "val",
        rank_split: RankSplit = "shard",
        memory_cache_gb: float = 0.0,
    ) -> None:
        """
        Args:
            train_shards: Shard patterns of the train split (brace patterns, globs or folders).
            val_shards: Shard patterns of the validation split.
            test_shards: Shard patterns of the test split (defaults to ``val_shards``).
            batch_size: Examples per batch on each rank.
            num_workers: DataLoader worker processes per rank.
            shuffle_buffer: Samples held for shuffling in each worker (train only).
            seed: Seed of the shard order and shuffling (mixed with the epoch).
            max_skip_fraction: Stop when more than this fraction of samples is bad.
            predict_split: Split that ``predict`` reads.
            rank_split: How several ranks share a split (:class:`ClipDataModule`).
            memory_cache_gb: Raw shard bytes kept in memory per reader and split after their first
                read (:class:`ClipDataModule`); 0 (default): none.
        """
        if not train_shards and not val_shards and not test_shards:
            raise ValueError(f"{type(self).__name__} needs train_shards/val_shards: shards written by `{self.made_by}`")
        self.view = self.view_class()
        super().__init__(
            train_shards=train_shards,
            val_shards=val_shards,
            test_shards=test_shards,
            source="shards",
            batch_size=batch_size,
            num_workers=num_workers,
            shuffle_buffer=shuffle_buffer,
            seed=seed,
            max_skip_fraction=max_skip_fraction,
            predict_split=predict_split,
            rank_split=rank_split,
            memory_cache_gb=memory_cache_gb,
        )
        self.provenance: dict | None = None
        """The provenance record of the first sample (set in ``setup``); every sample must match it."""

    def splits_with_shards(self) -> list[Stage]:
        """The splits that have shard patterns, train first."""
        return [split for split in ("train", "val", "test") if self.shards[split]]

    def read_split_provenance(self, read: Callable[[list[str]], dict], check: Callable[[dict, dict], None]) -> dict:
        """The provenance record (``read(urls)``) of the first split's shards, after ``check(other,
        first)`` found every other split's the same; a mismatch names the split."""
        splits = self.splits_with_shards()
        first = read(expand_shards(self.shards[splits[0]]))
        for split in splits[1:]:
            try:
                check(read(expand_shards(self.shards[split])), first)
            except (ValueError, SchemaError) as error:
                raise ValueError(f"{split}_shards {self.shards[split]} do not match the {splits[0]}_shards: {error}") from None
        return first
