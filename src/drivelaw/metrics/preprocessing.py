"""Input conventions shared by the video and image detectors.

Videos are ``(B, 3, T, H, W)`` and images ``(N, 3, H, W)``, RGB, either ``uint8`` in [0, 255] or
float in [-1, 1] (the model convention of :func:`drivelaw.data.video_view.to_model_video`). Both
are first mapped to float [0, 1]; each detector then resizes and scales as its weights expect.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

_RANGE_SLACK = 1e-3


def to_unit_range(pixels: Tensor) -> Tensor:
    """``uint8`` [0, 255] or float [-1, 1] -> float32 [0, 1] (same shape)."""
    if pixels.dtype == torch.uint8:
        return pixels.float() / 255.0
    if not pixels.is_floating_point():
        raise TypeError(f"pixels must be uint8 in [0, 255] or float in [-1, 1], got {pixels.dtype}")
    low, high = float(pixels.min()), float(pixels.max())
    if low < -1.0 - _RANGE_SLACK or high > 1.0 + _RANGE_SLACK:
        raise ValueError(
            f"float pixels must lie in [-1, 1], got [{low:.3g}, {high:.3g}]; pass uint8 tensors for [0, 255] data"
        )
    return ((pixels.float() + 1.0) / 2.0).clamp_(0.0, 1.0)


def check_videos(videos: Tensor) -> None:
    if videos.ndim != 5 or videos.shape[1] != 3:
        raise ValueError(f"videos must be (B, 3, T, H, W), got {tuple(videos.shape)}")


def check_images(images: Tensor) -> None:
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be (N, 3, H, W), got {tuple(images.shape)}")


def resize_images(images: Tensor, size: int) -> Tensor:
    """``(N, 3, H, W)`` -> ``(N, 3, size, size)``: bilinear, ``align_corners=False``, no antialias."""
    if images.shape[-2:] == (size, size):
        return images
    return F.interpolate(images, size=(size, size), mode="bilinear", align_corners=False, antialias=False)


def resize_frames(videos: Tensor, size: int) -> Tensor:
    """``(B, 3, T, H, W)`` -> ``(B, 3, T, size, size)``, each frame as in :func:`resize_images`."""
    batch, channels, frames, height, width = videos.shape
    flat = videos.permute(0, 2, 1, 3, 4).reshape(batch * frames, channels, height, width)
    flat = resize_images(flat, size)
    return flat.reshape(batch, frames, channels, size, size).permute(0, 2, 1, 3, 4).contiguous()
