"""OpenDV-YouTube (GenAD; OpenDriveLab/DriveAGI ``opendv/``): raw YouTube driving videos, no ego data."""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from drivelaw.data.convert.common import Converter, DatasetError, RawClip, Skip, Unit, path_option

log = logging.getLogger("drivelaw.data")

META_NAME = "OpenDV-YouTube.json"
VIDEO_EXTENSIONS = ("mp4", "webm", "mkv")
"""What DriveAGI's youtube-dl / yt-dlp download may produce, tried in this order."""
SPLIT_NAMES = {"train": "train", "val": "val"}
"""The meta's ``split`` values ("Train" / "Val"), lower-cased, to drivelaw splits."""
VIDEO_ID = re.compile(r"[A-Za-z0-9_-]+")
SEEK_AHEAD_S = 4.0
"""A wanted frame at most this far ahead is reached by grabbing forward; farther, by seeking."""
DEFAULT_DISCARD_S = {"start_discard": 90.0, "end_discard": 60.0}
"""Seconds cut where an entry has no discard field: DriveAGI's own defaults
(``opendv/utils/frame_extraction.py``: ``video_info.get("start_discard", 90)``, ``.get("end_discard",
60)``), so a hand-made subset is cut as the released frames were, channel intros and outros off."""
CAMERA = {"name": "front", "intrinsics": None}
"""Consumer dash cams of many channels: the intrinsics are unknown."""


@dataclass(frozen=True)
class VideoRef:
    """Where one meta entry's video is and what to cut from it (the picklable ``Unit.ref``)."""

    videoid: str
    youtuber: str
    path: str | None
    """The downloaded file, ``None`` when none of ``VIDEO_EXTENSIONS`` exists."""
    expected: str
    """``videos/<folder>/<videoid>`` relative to the root (for the skip reason)."""
    start_discard: float
    end_discard: float
    """Seconds cut from the start / end (intros, outros, overlays)."""


class OpenDVConverter(Converter):
    """OpenDV-YouTube raw videos (GenAD / DriveAGI), video only: cut into fixed-length clips.

    Layout (as DriveAGI's opendv/scripts/youtube_download.py and configs/download.json write
    it): <root>/videos/<youtuber>/<videoid>.{mp4,webm,mkv}, where the channel folder is the
    meta's "youtuber" with spaces replaced by underscores, plus the meta file made by
    opendv/scripts/meta_preprocess.py from the OpenDV-YouTube Google sheet: a JSON list of
    entries with "videoid", "youtuber", "split" ("Train" / "Val"), "start_discard" and
    "end_discard" (seconds; missing: 90 and 60, DriveAGI's defaults in utils/frame_extraction.py;
    NaN, "N/A" or negative: that video is skipped and counted), "length" and more. The meta is required (--meta; default
    <root>/OpenDV-YouTube.json, else <root>/meta/OpenDV-YouTube.json): it alone says which
    videos are validation and how much intro/outro to cut, so guessing both would leak
    validation videos into training and train on channel intros. Rules: one unit = one meta
    entry (video); files under videos/ that the meta does not list are ignored; a listed video
    with no file is skipped as "not downloaded" and one OpenCV cannot open or decode is skipped
    too. After the discards a video is cut into consecutive, non-overlapping clips of
    --clip-seconds (frames with times in [start, start + clip)); a shorter tail is dropped.
    Keys are opendv-<videoid>-<clip index, 4 digits>, the scene is the video id, timestamps
    are frame number / video fps in microseconds from the video start (the first clip starts
    at start_discard). Frames are decoded with OpenCV, seeking once to a video's first clip
    and grabbing forward, so only the clips' frames are ever held (a 10 s clip of 1080p
    frames at the stored rate, about 0.5 GB per worker). There are no poses: no ego.npy,
    "has_ego": false, every command "unknown", and the video view prompts with the template
    without motion terms. The videos are 720p-1080p 16:9: store them smaller with e.g.
    --width 640 --height 360 (a plain resize, so keep 16:9); GEM's zero-shot OpenDV protocol
    crops and resizes at evaluation time anyway, and the video view scales to cover and
    center-crops at training time. Camera intrinsics are unknown (null).
    """

    source = "opendv"
    default_fps = 8.0
    units_per_shard = 4

    def __init__(self, root: str | Path, meta: str | None = None, clip_seconds: float = 10.0, **options):
        if not clip_seconds > 0:
            raise DatasetError(f"--clip-seconds must be positive, got {clip_seconds}")
        super().__init__(root, meta=path_option(meta), clip_seconds=float(clip_seconds), **options)
        self.meta = None if meta is None else Path(meta)
        self.clip_seconds = float(clip_seconds)

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        default = f"<root>/{META_NAME} or <root>/meta/{META_NAME}"
        parser.add_argument("--meta", help=f"the meta JSON of meta_preprocess.py (default: {default})")
        parser.add_argument("--clip-seconds", type=float, default=10.0, help="clip length in s (default 10)")

    # -- layout ---------------------------------------------------------------------------------

    def meta_path(self) -> Path:
        if self.meta is not None:
            if not self.meta.is_file():
                raise DatasetError(f"meta file {self.meta} (--meta) does not exist")
            return self.meta
        candidates = [self.root / META_NAME, self.root / "meta" / META_NAME]
        for path in candidates:
            if path.is_file():
                return path
        raise DatasetError(
            f"no OpenDV-YouTube meta file: looked for {' and '.join(map(str, candidates))}. Download the "
            "OpenDV-YouTube Google sheet as csv, convert it with DriveAGI's opendv/scripts/meta_preprocess.py "
            "and put the json there or pass --meta FILE (it holds the train/val split and the discards)"
        )

    @staticmethod
    def load_meta(path: Path) -> list[dict]:
        """The meta file's entries (a JSON list of objects, one per video)."""
        try:
            entries = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise DatasetError(f"cannot read the meta file {path}: {error}") from None
        if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
            raise DatasetError(f"meta file {path} must be a JSON list of video objects (meta_preprocess.py's)")
        return entries

    def units(self, split: str | None) -> list[Unit]:
        videos = self.root / "videos"
        if not videos.is_dir():
            raise DatasetError(
                f"no videos/ folder under {self.root}: the raw videos must be at "
                "<root>/videos/<youtuber>/<videoid>.mp4 (DriveAGI's youtube_download.py, root <root>/videos)"
            )
        meta_file = self.meta_path()
        self.listing_skips = []  # this listing's (a second call must not count them twice)
        units: dict[str, Unit] = {}
        for number, entry in enumerate(self.load_meta(meta_file)):
            ref, entry_split, problem = self._parse_entry(entry, number, meta_file, videos)
            if split not in (None, entry_split):
                continue
            if problem is not None:  # one bad row of the sheet costs its video, not the listing
                self.listing_skips.append((f"{self.source}-{ref.videoid}", problem))
                continue
            if ref.videoid in units:
                log.warning("%s lists video %s twice; the first entry is used", meta_file, ref.videoid)
                continue
            units[ref.videoid] = Unit(ref.videoid, entry_split, ref)
        found = [u for u in units.values() if u.ref.path is not None]
        if units and not found:
            example = next(iter(units.values())).ref.expected
            raise DatasetError(
                f"none of the {len(units)} {split or 'train/val'} videos in {meta_file} is under {videos}: "
                f"expected e.g. {self.root / example}.{{{','.join(VIDEO_EXTENSIONS)}}} (channel folder = "
                "youtuber, spaces as underscores). Is --root the OpenDV-YouTube folder and the download done?"
            )
        return list(units.values())

    def _parse_entry(self, entry: dict, number: int, meta_file: Path, videos: Path) -> tuple[VideoRef, str, str | None]:
        """The entry's video, split, and why it cannot be cut (a NaN, "N/A" or negative discard;
        ``meta_preprocess.py`` writes the sheet's empty cells so) or ``None``. A malformed entry
        (no id, youtuber or split) still raises: that is not the meta file the converter reads."""
        where = f"{meta_file} entry {number}"
        missing = [name for name in ("videoid", "youtuber", "split") if name not in entry]
        if missing:
            raise DatasetError(f"{where} has no {', '.join(missing)} (is this meta_preprocess.py output?)")
        videoid, youtuber = str(entry["videoid"]), str(entry["youtuber"])
        if not VIDEO_ID.fullmatch(videoid):
            raise DatasetError(f"{where} has videoid {videoid!r}: YouTube ids are letters, digits, '-' and '_'")
        split = SPLIT_NAMES.get(str(entry["split"]).strip().lower())
        if split is None:
            raise DatasetError(f"{where} ({videoid}) has split {entry['split']!r}, expected 'Train' or 'Val'")
        discards, problem = [], None
        for name, default in DEFAULT_DISCARD_S.items():
            try:
                value = float(entry.get(name, default))  # a hand-made subset may leave them out
            except (TypeError, ValueError):
                value = math.nan
            if not value >= 0:
                problem = problem or f"{where} has {name}={entry.get(name)!r}, expected seconds >= 0"
                value = 0.0
            discards.append(value)
        folder = youtuber.replace(" ", "_")  # DriveAGI's youtuber_formatize
        stem = videos / folder / videoid
        path = next((f"{stem}.{ext}" for ext in VIDEO_EXTENSIONS if Path(f"{stem}.{ext}").is_file()), None)
        return VideoRef(videoid, youtuber, path, f"videos/{folder}/{videoid}", *discards), split, problem

    # -- clips ----------------------------------------------------------------------------------

    def clips(self, unit: Unit) -> Iterator[RawClip | Skip]:
        ref: VideoRef = unit.ref
        prefix = f"{self.source}-{ref.videoid}"
        if ref.path is None:
            folder = (self.root / ref.expected).parent
            parts = sorted(p.name for p in folder.glob(f"{ref.videoid}.*part"))  # youtube-dl's unfinished files
            detail = f" (only {', '.join(parts)})" if parts else ""
            yield Skip(prefix, f"not downloaded: no {ref.expected}.{{{','.join(VIDEO_EXTENSIONS)}}}{detail}")
            return
        reader = VideoFrames(Path(ref.path))
        try:
            if not reader.ok:
                yield Skip(prefix, f"unreadable video {ref.path}: {reader.error}")
                return
            fps, count = reader.fps, reader.count
            usable_s = count / fps - ref.start_discard - ref.end_discard
            total = int(math.floor(usable_s / self.clip_seconds + 1e-9)) if usable_s > 0 else 0
            if total == 0:
                yield Skip(
                    prefix,
                    f"{count / fps:.1f} s long, {ref.start_discard:g} + {ref.end_discard:g} s discarded: "
                    f"no full {self.clip_seconds:g} s clip",
                )
                return
            for index in range(total):
                if reader.error is not None:  # a decode error: the rest of the file is not worth trying
                    yield Skip(f"{prefix}-{index:04d}..", f"{total - index} clip(s) left after: {reader.error}")
                    return
                start_s = ref.start_discard + index * self.clip_seconds
                first = math.ceil(start_s * fps - 1e-6)
                stop = min(math.ceil((start_s + self.clip_seconds) * fps - 1e-6), count)
                numbers = np.arange(first, stop, dtype=np.int64)
                yield RawClip(
                    key=f"{prefix}-{index:04d}",
                    scene=ref.videoid,
                    split=unit.split,
                    timestamps_us=np.round(numbers * 1e6 / fps).astype(np.int64),
                    frames=partial(reader.read_from, first),
                    camera=CAMERA,
                    extra={"videoid": ref.videoid, "youtuber": ref.youtuber, "start_s": round(first / fps, 6)},
                )
        finally:
            reader.close()


class VideoFrames:
    """Decodes chosen frames of one video file with OpenCV, in order, seeking only for jumps.

    Frame ``n`` is the ``n``-th decoded frame, at ``n / fps`` seconds. Consecutive clips of a
    video are read by grabbing forward (every frame of an inter-coded stream has to be decoded
    anyway); a jump of more than :data:`SEEK_AHEAD_S` (the start discard) seeks with
    ``CAP_PROP_POS_FRAMES``, which OpenCV's FFmpeg backend makes frame-exact for constant-rate
    streams.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.capture = cv2.VideoCapture(str(path))
        self.error: str | None = None
        self.position = 0
        """Number of the frame the next ``read`` returns."""
        self.fps = float(self.capture.get(cv2.CAP_PROP_FPS)) if self.capture.isOpened() else 0.0
        self.count = int(self.capture.get(cv2.CAP_PROP_FRAME_COUNT)) if self.capture.isOpened() else 0
        if not self.capture.isOpened():
            self.error = "OpenCV cannot open it (corrupt, truncated or an unsupported codec)"
        elif not (math.isfinite(self.fps) and self.fps > 0 and self.count > 0):
            self.error = f"OpenCV reports fps={self.fps}, {self.count} frames"

    @property
    def ok(self) -> bool:
        return self.error is None

    def read_from(self, first: int, indices: np.ndarray) -> Iterator[np.ndarray]:
        """RGB ``uint8 [H, W, 3]`` frames ``first + indices`` (ascending), one at a time."""
        try:
            for i in indices:
                yield self._read(first + int(i))
        except OSError as error:
            self.error = str(error)
            raise

    def _read(self, number: int) -> np.ndarray:
        if number < self.position or number - self.position > SEEK_AHEAD_S * self.fps:
            self.capture.set(cv2.CAP_PROP_POS_FRAMES, number)
            self.position = number
        while self.position < number:
            if not self.capture.grab():
                break
            self.position += 1
        ok, frame = self.capture.read() if self.position == number else (False, None)
        if not ok:
            raise OSError(f"cannot decode frame {number} of {self.count} in {self.path} (truncated download?)")
        self.position += 1
        return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self.capture.release()
