"""The fixed clip sampler of the video evaluation (FVD / FID on nuScenes val), in two modes.

FVD and FID depend on which windows are scored and how many, so the windows follow a fixed,
printed rule. A clip here is one val scene (``drivelaw.clip/1`` sample); a window is ``num_frames``
frames at the target rate ``fps``, taken from the source frames by the video view's nearest-frame
resampling (:class:`~drivelaw.data.video_view.VideoView`). Windows are given by their start frame
in the *source* clip; the nominal source rate (the clip's ``fps``) converts times to frames.

``"vista"``
    Every val scene, one window from its first frame (the scene's start). This is exactly what the
    DataModule's deterministic val view yields, so the test batches are the windows.

``"epona"``
    Non-overlapping windows from each scene's start: window ``k`` starts at source frame
    ``k * round(num_frames * source_fps / fps)`` (the next window starts one target frame period
    after the previous one's last frame), as many as fit in the scene, at most ``per_scene``
    (``None``: no cap). Window 0 is the val view's window; the later ones are built by
    :class:`WindowView` (the same view with the start frame pinned) and keyed ``<key>-w<start>``,
    as ``drivelaw preprocess --windows-per-clip`` names its windows.

This is drivelaw's own fixed rule for each mode, named after the papers whose counts it follows in
spirit (many windows per scene vs one per scene); it is not a copy of either code base's sampler.

A scene whose source rate is below ``fps`` (the view refuses to repeat frames) or which is shorter
than one window gets no window; :func:`describe` says how many scenes that dropped.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from drivelaw.data.ego import nearest_frames
from drivelaw.data.schema import decode_json
from drivelaw.data.video_view import VideoView

SamplerMode = Literal["epona", "vista"]
ClipEntry = tuple[str, int, float]
"""``(key, source frames, source fps)`` of one val scene."""
Window = tuple[str, int]
"""``(clip key, start frame in the source clip)``."""


def window_span(num_frames: int, fps: float, source_fps: float) -> int:
    """Source frames from a window's first to its last frame (nearest-frame resampling)."""
    return round((num_frames - 1) * source_fps / fps)


def window_stride(num_frames: int, fps: float, source_fps: float) -> int:
    """Source frames between the starts of two non-overlapping windows (>= 1)."""
    return max(1, round(num_frames * source_fps / fps))


def evaluation_windows(
    clip_index: Sequence[ClipEntry],
    mode: SamplerMode,
    num_frames: int,
    fps: float,
    per_scene: int | None = None,
) -> list[Window]:
    """The evaluation windows ``[(key, start_frame)]`` of the val scenes, in clip-index order.

    Args:
        clip_index: ``(key, source frames, source fps)`` per val scene.
        mode: ``"epona"`` (non-overlapping windows from each start, at most ``per_scene``) or
            ``"vista"`` (one window from each start); see the module docstring.
        num_frames: frames per window at the target rate.
        fps: target frame rate (Hz).
        per_scene: ``epona`` only: most windows per scene (``None``: all that fit).
    """
    if mode not in ("epona", "vista"):
        raise ValueError(f"sampler mode must be 'epona' or 'vista', got {mode!r}")
    if num_frames < 1 or fps <= 0:
        raise ValueError(f"num_frames={num_frames} must be >= 1 and fps={fps} > 0")
    if per_scene is not None and per_scene < 1:
        raise ValueError(f"per_scene={per_scene} must be >= 1 or None")
    cap = 1 if mode == "vista" else per_scene
    windows: list[Window] = []
    for key, source_frames, source_fps in clip_index:
        if source_fps + 1e-6 < fps:
            continue
        span, stride = window_span(num_frames, fps, source_fps), window_stride(num_frames, fps, source_fps)
        fits = 0 if span >= source_frames else (source_frames - 1 - span) // stride + 1
        for index in range(fits if cap is None else min(fits, cap)):
            windows.append((key, index * stride))
    return windows


def window_key(key: str, start_frame: int) -> str:
    """Key of a window: the clip key for the first window, ``<key>-w<start>`` for later ones."""
    return key if start_frame == 0 else f"{key}-w{start_frame}"


def describe(
    mode: SamplerMode,
    windows: Sequence[Window],
    num_frames: int,
    fps: float,
    per_scene: int | None = None,
    scenes: int | None = None,
) -> str:
    """One line naming the sampler, its rule and the sample count ``n``."""
    used = len({key for key, _ in windows})
    if mode == "vista":
        rule = "one window per val scene, from its first frame"
    else:
        cap = "all that fit" if per_scene is None else f"at most {per_scene} per scene"
        rule = f"non-overlapping windows from each val scene's first frame, {cap}"
    dropped = "" if scenes is None else f"; {scenes - used} of {scenes} scenes too short or too slow for a window"
    return (
        f"sampler {mode}: {rule}; {num_frames} frames at {fps:g} Hz; "
        f"n = {len(windows)} windows from {used} scenes{dropped}"
    )


# ---------------------------------------------------------------------------------------------
# Reading the clip index and building windows from shards
# ---------------------------------------------------------------------------------------------


def read_clip_index(urls: Sequence[str]) -> tuple[list[ClipEntry], dict[str, str]]:
    """``(key, frames, fps)`` of every readable sample in ``urls`` (shard order) and key -> shard url."""
    from drivelaw.data.pipeline import read_shard

    index: list[ClipEntry] = []
    shard_of: dict[str, str] = {}
    for url in urls:
        for sample, failure in read_shard(url):
            if failure is not None or "json" not in sample:
                continue  # the test loop's own stream reports bad samples
            meta = decode_json(sample["json"])
            key = sample.get("__key__", meta.get("scene", "?"))
            index.append((key, int(meta["num_frames"]), float(meta["fps"])))
            shard_of[key] = url
    return index, shard_of


@dataclass
class WindowView(VideoView):
    """The deterministic video view with the window's start frame pinned (``start_frame``, source frames)."""

    start_frame: int = 0

    def frame_indices(self, timestamps_us: np.ndarray, key: str, epoch: int) -> np.ndarray:
        span_us = (self.num_frames - 1) * 1e6 / self.fps
        if self.start_frame >= len(timestamps_us) or timestamps_us[self.start_frame] + span_us > timestamps_us[-1] + 1.0:
            raise ValueError(f"{key}: a {span_us / 1e6:.2f} s window does not fit from frame {self.start_frame}")
        query = timestamps_us[self.start_frame] + np.arange(self.num_frames) * 1e6 / self.fps
        return nearest_frames(timestamps_us, query, tolerance_us=0.5e6 / self.fps)


def window_examples(view: VideoView, windows: Sequence[Window], shard_of: dict[str, str]) -> Iterator[dict]:
    """Video examples of ``windows`` (``key`` set to :func:`window_key`), reading each shard once."""
    from drivelaw.data.pipeline import read_shard

    wanted: dict[str, list[int]] = {}
    for key, start in windows:
        wanted.setdefault(key, []).append(start)
    for url in dict.fromkeys(shard_of[key] for key in wanted):
        for sample, failure in read_shard(url):
            key = None if failure is not None else sample.get("__key__")
            for start in wanted.get(key, []):
                pinned = WindowView(**{f: getattr(view, f) for f in view.__dataclass_fields__}, start_frame=start)
                example = pinned(sample)
                example["key"] = window_key(key, start)
                yield example


def batched(items: Iterator[dict], batch_size: int) -> Iterator[list[dict]]:
    batch: list[dict] = []
    for item in items:
        batch.append(item)
        if len(batch) == batch_size:
            yield batch
            batch = []
    if batch:
        yield batch
