"""What every dataset converter shares: the raw clip a converter yields, its encoding into a
``drivelaw.clip/1`` sample, and the resumable, parallel job that writes the shards.

A converter (one module per dataset) only knows its dataset's on-disk format. It lists *units*
(a nuScenes scene, a nuPlan log, a NAVSIM log, an OpenDV video) and, inside a worker process,
turns one unit into :class:`RawClip` objects: image files or a frame loader at the sensor's own
rate, timestamps, world poses, agents. This module does the rest the same way for all of them:

- gaps: a clip is split where two camera frames are more than ``max(2.5 native periods,
  1 / min(fps, native fps))`` apart (:func:`split_at_gaps`); shorter gaps (a dropped frame,
  also where it merges two of nuScenes' 100 ms intervals into 200 ms) are bridged. Parts of a
  split clip shorter than ``EncodeOptions.min_part_seconds`` are skipped and counted;
- resampling to the target rate: query times every ``1 / fps`` from the first frame; each query
  takes the nearest camera frame (images cannot be interpolated; within a bridged gap it is at
  most half the gap, ~1.25 native periods, off), poses are interpolated linearly in time (yaw
  unwrapped), agents at the query times where the converter can place them there
  (``RawClip.agents_at``: nuScenes, nuPlan), else from the nearest frame; ``json``
  ``frame_timestamps_us`` gives each stored image's own time;
- ego velocities, accelerations and yaw rate from the resampled poses by finite differences
  (:func:`ego_from_poses`), unless the converter supplies measured ones;
- driving commands from the future path (:func:`drivelaw.data.ego.driving_commands`);
- sharding: units are sorted by name and grouped ``units_per_shard`` to a shard, so shard ``i``
  of a split always holds the same units. A shard whose final file exists is not rewritten
  (resume), a shard is written to ``.tar.tmp`` and renamed when complete, and a unit or clip
  that fails is skipped, counted and reported with its reason.
"""

from __future__ import annotations

import argparse
import logging
import math
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from functools import partial
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from drivelaw.data.ego import driving_commands, interpolate_poses, nearest_frames, wrap_angle
from drivelaw.data.schema import SCHEMA, SPLITS, EgoShape, SchemaError, shard_name
from drivelaw.data.video_codec import encode_mp4
from drivelaw.data.writer import ShardSink, encode_clip_sample

log = logging.getLogger("drivelaw.data")


class DatasetError(ValueError):
    """The dataset on disk is missing, misplaced or incomplete; the message names what and where."""


@dataclass(frozen=True)
class Unit:
    """One independently convertible piece of a dataset (scene, log or video); picklable."""

    name: str
    split: str
    ref: object = None
    """Converter-specific handle (a path, a token); must be picklable."""


@dataclass
class Skip:
    """A clip a converter had to leave out, with the reason (counted and reported)."""

    key: str
    reason: str


@dataclass
class RawClip:
    """One front-camera clip at the sensor's own rate, before resampling and encoding.

    ``frames`` is either a list of image files (read with OpenCV, in time order) or a callable
    that receives the frame indices to keep and yields their RGB ``uint8 [H, W, 3]`` frames in
    order (video sources decode only what they need; a generator keeps one frame in memory).
    """

    key: str
    """Sample key: unique, stable across runs, no '.' (e.g. ``nuscenes-scene-0061``)."""
    scene: str
    split: str
    timestamps_us: np.ndarray
    """int64 ``[T]`` microseconds, strictly increasing."""
    frames: list[Path] | Callable[[np.ndarray], Iterable[np.ndarray]]
    camera: dict
    """``{"name": ..., "intrinsics": 3x3 list}`` (intrinsics of the stored resolution's source)."""
    poses: np.ndarray | None = None
    """float64 ``[T, 3]`` world x, y (m), yaw (rad); ``None`` for video-only sources."""
    velocity: np.ndarray | None = None
    """Optional measured ego-frame ``[T, 2]`` vx, vy (m/s); else finite differences."""
    acceleration: np.ndarray | None = None
    """Optional measured ego-frame ``[T, 2]`` ax, ay (m/s^2); else finite differences."""
    agents: np.ndarray | None = None
    """float32 ``[T, A, 8]`` valid, x, y, yaw, length, width, vx, vy (world), at ``timestamps_us``;
    the stored clip takes each output frame's from the nearest native frame."""
    agents_at: Callable[[np.ndarray], tuple[np.ndarray, dict]] | None = None
    """Where the dataset can place boxes at any time: query times (int64 us ``[Q]``) -> float32
    ``[Q, A, 8]`` as ``agents`` and the json fields that name its columns. Used instead of
    ``agents``, so boxes sit at the output times the ego poses are interpolated at, not up to
    half a native period off (0.75 m at 15 m/s and 10 Hz, straight into collision metrics)."""
    map_data: dict | None = None
    commands: np.ndarray | None = None
    """Optional int ``[T]`` commands the dataset ships (NAVSIM); else derived from the path."""
    ego_shape: EgoShape | None = None
    """The ego vehicle's box and where its pose sits in it (``json["ego_shape"]``; one of the
    dataset constants of :mod:`drivelaw.data.schema`); ``None`` writes none (readers use the default)."""
    extra: dict = field(default_factory=dict)
    """Extra json fields (dataset tokens, log names): kept in the sample's ``json``."""


# ---------------------------------------------------------------------------------------------
# Geometry and resampling
# ---------------------------------------------------------------------------------------------


def yaw_from_quaternion(w: float | np.ndarray, x, y, z) -> np.ndarray:
    """Heading (rotation about the up axis, rad) of a ``(w, x, y, z)`` quaternion."""
    return np.arctan2(2.0 * (np.asarray(w) * z + np.asarray(x) * y), 1.0 - 2.0 * (np.asarray(y) ** 2 + np.asarray(z) ** 2))


def ego_from_poses(
    timestamps_us: np.ndarray,
    poses: np.ndarray,
    velocity: np.ndarray | None = None,
    acceleration: np.ndarray | None = None,
) -> np.ndarray:
    """``ego.npy`` float32 ``[T, 8]`` from world poses ``[T, 3]`` at ``timestamps_us``.

    World velocity and acceleration are central finite differences in time (one-sided at the
    ends, ``np.gradient``), rotated into each frame's ego frame (x forward, y left); yaw rate is
    the difference of the unwrapped yaw. ``velocity`` / ``acceleration`` (ego frame ``[T, 2]``)
    replace the differences where a dataset measured them.
    """
    t = np.asarray(timestamps_us, dtype=np.float64) / 1e6
    poses = np.asarray(poses, dtype=np.float64)
    if len(t) < 2:
        raise ValueError("a clip needs at least 2 poses to difference velocities")
    yaw = np.unwrap(poses[:, 2])
    world_v = np.stack([np.gradient(poses[:, 0], t), np.gradient(poses[:, 1], t)], axis=-1)
    world_a = np.stack([np.gradient(world_v[:, 0], t), np.gradient(world_v[:, 1], t)], axis=-1)
    cos, sin = np.cos(yaw), np.sin(yaw)

    def to_ego(vector: np.ndarray) -> np.ndarray:
        return np.stack([cos * vector[:, 0] + sin * vector[:, 1], -sin * vector[:, 0] + cos * vector[:, 1]], axis=-1)

    ego_v = to_ego(world_v) if velocity is None else np.asarray(velocity, dtype=np.float64)
    ego_a = to_ego(world_a) if acceleration is None else np.asarray(acceleration, dtype=np.float64)
    yaw_rate = np.gradient(yaw, t)
    ego = np.concatenate([poses[:, :2], wrap_angle(yaw)[:, None], ego_v, ego_a, yaw_rate[:, None]], axis=-1)
    return ego.astype(np.float32)


def resample_times(timestamps_us: np.ndarray, fps: float) -> np.ndarray:
    """Query times (int64 us) every ``1 / fps`` from the first timestamp up to the last."""
    timestamps = np.asarray(timestamps_us, dtype=np.int64)
    span = float(timestamps[-1] - timestamps[0])
    count = int(math.floor(span * fps / 1e6 + 1e-6)) + 1
    return timestamps[0] + np.round(np.arange(count) * 1e6 / fps).astype(np.int64)


MAX_GAP_PERIODS = 2.5
"""A gap between two camera frames up to this many mean native periods is bridged by taking the
nearest frame; a longer one splits the clip. 2.5 lets one dropped frame through on every
dataset: nuPlan's 10 Hz gives 200 ms (2 periods), nuScenes' 100/100/50 ms grid at ~12 Hz up to
200 ms (2.4 periods of 83 ms); two dropped frames (300 ms at 10 Hz) split."""


def max_bridged_gap_us(native_hz: float, fps: float) -> float:
    """Longest gap (us) between two native frames that resampling to ``fps`` bridges.

    Never less than one output period, so a low target rate keeps the old tolerance of half an
    output period per query.
    """
    return 1e6 * max(MAX_GAP_PERIODS / native_hz, 1.0 / min(fps, native_hz))


def native_fps(timestamps_us: np.ndarray) -> float:
    """The sensor's mean frame rate (Hz): ``(T - 1) / span``.

    Not the median gap: nuScenes' CAM_FRONT sweeps sit on the 50 ms lidar grid, 100, 100, 50 ms
    apart, so the median (100 ms, 10 Hz) understates the ~12 Hz camera and refused ``--fps 12``.
    """
    timestamps = np.asarray(timestamps_us, dtype=np.float64)
    return (len(timestamps) - 1) * 1e6 / float(timestamps[-1] - timestamps[0])


def read_image(path: Path) -> np.ndarray:
    """RGB ``uint8 [H, W, 3]`` of an image file; a missing or unreadable file raises."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path} (missing or corrupt; is the sensor download complete?)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def fit_size(frame: np.ndarray, width: int | None, height: int | None) -> np.ndarray:
    """Resize to ``width x height`` (area filter); ``None`` keeps the native size."""
    if width is None or height is None or (frame.shape[1], frame.shape[0]) == (width, height):
        return frame
    return cv2.resize(frame, (width, height), interpolation=cv2.INTER_AREA)


@dataclass(frozen=True)
class EncodeOptions:
    source: str
    fps: float
    """Target frame rate (Hz)."""
    width: int | None = None
    height: int | None = None
    """Stored size; ``None`` keeps the camera's native resolution."""
    min_frames: int = 2
    min_part_seconds: float = 3.0
    """A clip split at a gap in its frames keeps the parts at least this long (s); the others are
    skipped and counted. 3 s is the video view's default 25 frames at 8 Hz: a shorter part is of
    no use to it. A clip without a gap is kept down to ``min_frames``, as the converter cut it."""


def _check_timestamps(raw: RawClip) -> np.ndarray:
    timestamps = np.asarray(raw.timestamps_us, dtype=np.int64)
    if len(timestamps) < 2 or (np.diff(timestamps) <= 0).any():
        raise ValueError(f"timestamps of {raw.key} must be at least 2 and strictly increasing")
    return timestamps


def split_at_gaps(raw: RawClip, options: EncodeOptions) -> tuple[list[tuple[RawClip, float]], list[Skip]]:
    """``raw`` cut at the gaps longer than :func:`max_bridged_gap_us` of its mean native rate.

    Returns ``(part, max bridged gap in us)`` pairs for :func:`encode_raw_clip` and the
    :class:`Skip` of each part shorter than ``options.min_part_seconds``. Without such a gap it is
    ``[(raw, limit)], []``; a split clip's parts are keyed ``<key>-part<n>`` (n counts every part,
    kept or not, so keys are stable) and their ``json`` names the clip (``split_from``) and part.
    """
    timestamps = _check_timestamps(raw)
    limit = max_bridged_gap_us(native_fps(timestamps), options.fps)
    gaps = np.diff(timestamps)
    breaks = np.flatnonzero(gaps > limit) + 1
    if len(breaks) == 0:
        return [(raw, limit)], []
    bounds = [0, *breaks.tolist(), len(timestamps)]
    parts, skips = [], []
    for number, (start, end) in enumerate(zip(bounds, bounds[1:])):
        key = f"{raw.key}-part{number}"
        span_s = (timestamps[end - 1] - timestamps[start]) / 1e6
        after = f", then a {gaps[end - 1] / 1e6:.3f} s gap" if end < len(timestamps) else ""
        if end - start < 2 or span_s < options.min_part_seconds:
            skips.append(Skip(key, f"{span_s:.2f} s of frames between gaps longer than {limit / 1e6:.3f} s in {raw.key}"
                                   f"{after}: shorter than {options.min_part_seconds:g} s"))
        else:
            parts.append((_slice_clip(raw, start, end, key, number), limit))
    return parts, skips


def _slice_clip(raw: RawClip, start: int, end: int, key: str, number: int) -> RawClip:
    def cut(values):
        return None if values is None else np.asarray(values)[start:end]

    frames = raw.frames[start:end] if not callable(raw.frames) else partial(_offset_frames, raw.frames, start)
    return replace(
        raw, key=key, timestamps_us=np.asarray(raw.timestamps_us)[start:end], frames=frames, poses=cut(raw.poses),
        velocity=cut(raw.velocity), acceleration=cut(raw.acceleration), agents=cut(raw.agents),
        commands=cut(raw.commands), extra={**raw.extra, "split_from": raw.key, "part": number},
    )  # fmt: skip


def _offset_frames(frames: Callable[[np.ndarray], Iterable[np.ndarray]], start: int, indices: np.ndarray):
    return frames(np.asarray(indices) + start)


def encode_raw_clip(raw: RawClip, options: EncodeOptions, max_gap_us: float | None = None) -> dict:
    """Resample, load, encode: the WebDataset sample dict of one :class:`RawClip`.

    ``max_gap_us``: the longest gap between frames to bridge (:func:`split_at_gaps` gives it for
    its parts; default :func:`max_bridged_gap_us` of this clip); a longer one raises ValueError.
    """
    timestamps = _check_timestamps(raw)
    query = resample_times(timestamps, options.fps)
    if len(query) < options.min_frames:
        raise ValueError(f"{raw.key}: {len(query)} frames at {options.fps} Hz, need at least {options.min_frames}")
    native = native_fps(timestamps)
    if options.fps > 1.1 * native:
        raise ValueError(f"{raw.key}: --fps {options.fps:g} is above the camera's {native:.1f} Hz, frames would repeat; use --fps {native:.0f} or less")
    max_gap_us = max_bridged_gap_us(native, options.fps) if max_gap_us is None else max_gap_us
    worst = int(np.diff(timestamps).max())
    if worst > max_gap_us:
        raise ValueError(f"{raw.key}: a {worst / 1e6:.3f} s gap between frames, longer than {max_gap_us / 1e6:.3f} s (split_at_gaps first)")
    # Every query lies in a gap of at most max_gap_us, so its nearest frame is at most half that off.
    index = nearest_frames(timestamps, query, tolerance_us=0.5 * max_gap_us + 1)
    # Each frame is resized as it arrives: a clip of full-size camera frames would not fit in memory.
    loaded = raw.frames(index) if callable(raw.frames) else (read_image(raw.frames[i]) for i in index)
    frames = np.stack([fit_size(frame, options.width, options.height) for frame in loaded])
    height, width = frames.shape[1:3]

    ego = commands = None
    if raw.poses is not None:
        poses = interpolate_poses(timestamps, np.asarray(raw.poses, dtype=np.float64), query)
        velocity = None if raw.velocity is None else _interp_columns(timestamps, raw.velocity, query)
        acceleration = None if raw.acceleration is None else _interp_columns(timestamps, raw.acceleration, query)
        ego = ego_from_poses(query, poses, velocity, acceleration)
        commands = driving_commands(ego, query) if raw.commands is None else np.asarray(raw.commands)[index]
    else:
        commands = np.full(len(query), 3, dtype=np.int64)
    agent_fields: dict = {}
    if raw.agents_at is not None:
        agents, agent_fields = raw.agents_at(query)
        agents = np.asarray(agents, dtype=np.float32)
    else:
        agents = None if raw.agents is None else np.asarray(raw.agents, dtype=np.float32)[index]
    meta = {
        "schema": SCHEMA,
        "source": options.source,
        "scene": raw.scene,
        "split": raw.split,
        "fps": float(options.fps),
        "width": int(width),
        "height": int(height),
        "num_frames": len(query),
        "timestamps_us": [int(t) for t in query],
        # The image of each frame is the nearest native one (images cannot be interpolated):
        # its own time, so a reader can tell how far it is from the pose and boxes.
        "frame_timestamps_us": [int(t) for t in timestamps[index]],
        "command": [int(c) for c in commands],
        "camera": raw.camera,
        "has_ego": ego is not None,
        **({"ego_shape": raw.ego_shape.to_json()} if ego is not None and raw.ego_shape is not None else {}),
        **raw.extra,
        **agent_fields,
    }
    mp4 = encode_mp4(np.ascontiguousarray(frames), options.fps)
    return encode_clip_sample(raw.key, meta, mp4, ego, agents, raw.map_data)


def _interp_columns(timestamps: np.ndarray, values: np.ndarray, query: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    return np.stack([np.interp(query, timestamps, values[:, c]) for c in range(values.shape[1])], axis=-1)


# ---------------------------------------------------------------------------------------------
# Converters and the job
# ---------------------------------------------------------------------------------------------


def path_option(path: str | Path | None) -> str | None:
    """A path option as the manifest records it: absolute, so a rerun from another folder matches."""
    return None if path is None else str(Path(path).resolve())


class Converter(ABC):
    """Base of the dataset converters; subclasses set the class fields and implement two methods."""

    source: str = ""
    """Source name in the shard names and ``json`` (``nuscenes``, ``nuplan``, ...)."""
    default_fps: float = 8.0
    units_per_shard: int = 8

    def __init__(self, root: str | Path, **options) -> None:
        """``options``: every converter-specific option that changes what is written (clip
        length, camera, radius, meta file, ...), as plain values (paths via :func:`path_option`).
        They are recorded in the output folder's manifest, so a rerun with another one is refused
        instead of resuming the old shards; a subclass passes all of its own here."""
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"dataset root {self.root} does not exist or is not a folder (--root)")
        self.options = options
        self.listing_skips: list[tuple[str, str]] = []
        """(key, reason) of items :meth:`units` had to leave out (reported on every run, resumed or not)."""

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Converter-specific command-line options (``drivelaw data convert <name> --help``); none by default."""
        return None

    def check_encoding(self, options: EncodeOptions) -> None:
        """Raise :class:`DatasetError` if ``options`` cannot work with this converter's options;
        :func:`run_conversion` calls it once, before listing, so a bad pair fails up front and not
        once per unit. The converter never sees ``--fps`` otherwise: it is an encoding option."""
        return None

    @abstractmethod
    def units(self, split: str | None) -> list[Unit]:
        """Every unit of ``split`` (``None``: all splits), after checking the layout on disk."""

    @abstractmethod
    def clips(self, unit: Unit) -> Iterator[RawClip | Skip]:
        """The clips of one unit (runs in a worker process)."""


@dataclass
class ConvertReport:
    written: list[Path] = field(default_factory=list)
    resumed: list[Path] = field(default_factory=list)
    """Shards that already existed and were kept."""
    clips: Counter = field(default_factory=Counter)
    """Clips written per split."""
    skipped: list[tuple[str, str]] = field(default_factory=list)
    """(unit or clip key, reason)."""

    def format(self) -> str:
        lines = [
            f"{sum(self.clips.values())} clip(s) in {len(self.written)} new shard(s); "
            f"{len(self.resumed)} finished shard(s) kept; {len(self.skipped)} skipped"
        ]
        lines += [f"  {split:>5}: {count} clips" for split, count in sorted(self.clips.items())]
        lines += [f"  SKIPPED {key}: {reason}" for key, reason in self.skipped]
        return "\n".join(lines)


@dataclass(frozen=True)
class ShardJob:
    converter: Converter
    options: EncodeOptions
    out_dir: Path
    split: str
    index: int
    units: tuple[Unit, ...]


def _write_shard(job: ShardJob) -> tuple[Path | None, int, list[tuple[str, str]]]:
    """Convert the units of one shard in a worker; returns (shard or None, clips, skipped)."""
    skipped: list[tuple[str, str]] = []
    clips = 0
    sink = ShardSink(job.out_dir, job.split, job.options.source, max_count=10**9, start_index=job.index)
    try:
        for unit in job.units:
            try:
                for raw in job.converter.clips(unit):
                    if isinstance(raw, Skip):
                        skipped.append((raw.key, raw.reason))
                        continue
                    try:
                        parts, short = split_at_gaps(raw, job.options)
                        skipped.extend((skip.key, skip.reason) for skip in short)
                    except ValueError as error:
                        skipped.append((raw.key, f"{type(error).__name__}: {error}"))
                        continue
                    if len(parts) + len(short) > 1:
                        log.info("%s split at gaps in its frames: %d part(s) kept, %d too short", raw.key, len(parts), len(short))
                    for part, max_gap_us in parts:
                        try:
                            sink.write(encode_raw_clip(part, job.options, max_gap_us))
                            clips += 1
                        except (ValueError, OSError, SchemaError) as error:
                            skipped.append((part.key, f"{type(error).__name__}: {error}"))
            except (ValueError, OSError, KeyError, SchemaError) as error:
                skipped.append((f"{unit.name}", f"{type(error).__name__}: {error}"))
        written = sink.close()
    except BaseException:
        sink.abort()
        raise
    return (written[0] if written else None), clips, skipped


def plan_shards(units: list[Unit], units_per_shard: int) -> dict[str, list[tuple[int, tuple[Unit, ...]]]]:
    """Per split: ``(shard index, units)`` with units sorted by name; stable across reruns."""
    plan: dict[str, list[tuple[int, tuple[Unit, ...]]]] = {}
    for split in SPLITS:
        members = sorted((u for u in units if u.split == split), key=lambda u: u.name)
        groups = [tuple(members[i : i + units_per_shard]) for i in range(0, len(members), units_per_shard)]
        if groups:
            plan[split] = list(enumerate(groups))
    return plan


def run_conversion(
    converter: Converter,
    out_dir: str | Path,
    split: str | None = None,
    workers: int = 1,
    options: EncodeOptions | None = None,
    units_per_shard: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> ConvertReport:
    """Convert every unit of ``split`` into shards under ``out_dir`` (see the module docstring).

    A :class:`~drivelaw.data.convert.manifest.ConversionManifest` in ``out_dir`` remembers the
    parameters, the source listing and each shard's clips and skips: a rerun with other parameters
    or another listing raises :class:`DatasetError` naming the difference (``overwrite``: delete
    this source's shards of the planned splits and convert again); a rerun with the same ones
    resumes and reports the skips of the kept shards too.
    """
    from drivelaw.data.convert.manifest import ConversionManifest

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    options = options or EncodeOptions(converter.source, converter.default_fps)
    converter.check_encoding(options)
    units = converter.units(split)
    if not units:
        raise DatasetError(f"no {converter.source} units found under {converter.root} for split {split or 'any'}")
    plan = plan_shards(units, units_per_shard or converter.units_per_shard)
    manifest = ConversionManifest.open(out_dir, converter, options, units_per_shard or converter.units_per_shard, plan, overwrite)
    report = ConvertReport(skipped=list(converter.listing_skips))
    jobs = []
    for shard_split, groups in plan.items():
        for index, group in groups:
            final = out_dir / (shard_name(shard_split, options.source) % index)
            if final.exists():
                report.resumed.append(final)
                report.clips[shard_split] += manifest.clips_of(final)
                report.skipped.extend(manifest.skips_of(final))
            else:
                jobs.append(ShardJob(converter, options, out_dir, shard_split, index, group))
    bar = tqdm(total=sum(len(job.units) for job in jobs), desc=f"convert {converter.source}", unit="unit", disable=not progress)

    def collect(job: ShardJob, result: tuple[Path | None, int, list[tuple[str, str]]]) -> None:
        shard, clips, skipped = result
        if shard is not None:
            report.written.append(shard)
            manifest.record_shard(shard, clips, skipped)
        report.clips[job.split] += clips
        report.skipped.extend(skipped)
        bar.update(len(job.units))

    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=get_context("spawn")) as pool:
            for job, result in zip(jobs, pool.map(_write_shard, jobs)):
                collect(job, result)
    else:
        for job in jobs:
            collect(job, _write_shard(job))
    bar.close()
    report.written.sort()
    return report
