"""MP4 encoding and decoding of clip frames with OpenCV's FFmpeg backend.

Frames are RGB ``uint8 [T, H, W, 3]`` everywhere in drivelaw; OpenCV works in BGR, so the
conversion happens here and nowhere else. Decoding reads the mp4 bytes from memory (OpenCV >= 4.10
accepts a buffered stream), so DataLoader workers never touch a temporary file.
"""

from __future__ import annotations

import io
import os
import tempfile

import cv2
import numpy as np

# MPEG-4 part 2 is the codec that OpenCV's bundled FFmpeg can both write and read on every
# platform (its wheels carry no H.264 encoder).
FOURCC = "mp4v"

# Errors only: a corrupt clip is reported by drivelaw's skip log, not by OpenCV's warnings.
cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)


class VideoDecodeError(ValueError):
    """The mp4 bytes could not be decoded (truncated, not an mp4, or an unexpected frame count)."""


def encode_mp4(frames: np.ndarray, fps: float, quality: int = 95) -> bytes:
    """Encode RGB ``uint8 [T, H, W, 3]`` frames at ``fps`` (Hz) to mp4 bytes."""
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be uint8 [T, H, W, 3], got {frames.dtype}{list(frames.shape)}")
    num_frames, height, width, _ = frames.shape
    fd, path = tempfile.mkstemp(suffix=".mp4")
    os.close(fd)
    try:
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*FOURCC), float(fps), (width, height))
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV could not open an {FOURCC} mp4 writer for {width}x{height}")
        writer.set(cv2.VIDEOWRITER_PROP_QUALITY, quality)
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()
        with open(path, "rb") as handle:
            return handle.read()
    finally:
        os.unlink(path)


def decode_mp4(data: bytes, expected_frames: int | None = None, stop_after: int | None = None) -> np.ndarray:
    """Decode mp4 bytes to RGB ``uint8 [T, H, W, 3]``.

    Raises :class:`VideoDecodeError` when nothing decodes, or when ``expected_frames`` is given
    and the stream holds a different number of frames (a truncated upload decodes partially).
    With ``stop_after``, decoding stops after that many frames (a training window rarely needs
    the clip's tail); the count check then only asks for ``stop_after`` frames.
    """
    # OpenCV does not keep the stream alive: hold it in a local for the capture's lifetime,
    # or the capture reads freed memory.
    stream = io.BytesIO(data)
    capture = cv2.VideoCapture(stream, cv2.CAP_FFMPEG, [])
    if not capture.isOpened():
        raise VideoDecodeError("not a decodable mp4 stream")
    frames = []
    while stop_after is None or len(frames) < stop_after:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    capture.release()
    if not frames:
        raise VideoDecodeError("mp4 stream holds no decodable frame")
    wanted = expected_frames if stop_after is None or expected_frames is None else min(stop_after, expected_frames)
    if wanted is not None and len(frames) != wanted:
        raise VideoDecodeError(f"mp4 holds {len(frames)} frames, json says num_frames={expected_frames}")
    return np.stack(frames)
