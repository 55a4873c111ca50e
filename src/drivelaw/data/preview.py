"""A quick look at shards: their clips in order, and contact sheets (a PNG grid of frames from the first clips)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
from webdataset.tariterators import tarfile_samples

from drivelaw.data.clip import Clip, parse_clip
from drivelaw.data.pipeline import expand_shards


def iter_clips(shards: str | Sequence[str], limit: int | None = None, with_scene: bool = True) -> Iterator[Clip]:
    """The clips of ``shards`` (files, folders, globs or brace patterns) in order, at most ``limit``;
    ``clip.frames()`` decodes the video (see :func:`~drivelaw.data.clip.parse_clip` for ``with_scene``)."""
    count = 0
    for url in expand_shards([shards] if isinstance(shards, (str, Path)) else list(shards)):
        for sample in tarfile_samples([{"url": str(url)}]):
            if limit is not None and count >= limit:
                return
            yield parse_clip(sample, with_scene=with_scene)
            count += 1


def write_contact_sheet(shards: list[str], path: str, clips: int = 4, frames_per_clip: int = 6) -> np.ndarray:
    """One row per clip (``frames_per_clip`` frames evenly spaced in time); returns the RGB image."""
    rows = []
    for clip in iter_clips(shards, limit=clips, with_scene=False):
        frames = clip.frames()
        picks = np.linspace(0, len(frames) - 1, frames_per_clip).round().astype(int)
        rows.append(np.concatenate([np.pad(frames[i], ((2, 2), (2, 2), (0, 0))) for i in picks], axis=1))
    sheet = np.concatenate(rows, axis=0)
    if not cv2.imwrite(path, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write the preview PNG to {path!r}")
    return sheet
