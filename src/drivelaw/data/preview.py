"""Contact sheets: a PNG grid of frames from the first clips of some shards, for a quick look."""

from __future__ import annotations

import cv2
import numpy as np
from webdataset.tariterators import tarfile_samples

from drivelaw.data.clip import parse_clip
from drivelaw.data.pipeline import expand_shards


def write_contact_sheet(shards: list[str], path: str, clips: int = 4, frames_per_clip: int = 6) -> np.ndarray:
    """One row per clip (``frames_per_clip`` frames evenly spaced in time); returns the RGB image."""
    rows = []
    for url in expand_shards(shards):
        for sample in tarfile_samples([{"url": url}]):
            frames = parse_clip(sample, with_scene=False).frames()
            picks = np.linspace(0, len(frames) - 1, frames_per_clip).round().astype(int)
            rows.append(np.concatenate([np.pad(frames[i], ((2, 2), (2, 2), (0, 0))) for i in picks], axis=1))
            if len(rows) == clips:
                break
        if len(rows) == clips:
            break
    sheet = np.concatenate(rows, axis=0)
    if not cv2.imwrite(path, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write the preview PNG to {path!r}")
    return sheet
