"""Does a VAE keep what a planner must see? Reconstruction PSNR on the synthetic world's objects.

Whole-frame PSNR is dominated by sky, road and grass: a VAE that paints every frame as an empty
road scores 23 dB on the tiny clips. The synthetic renderer knows which pixels show a vehicle,
the signal or a stop line (``make_scene(object_labels=True)``), so :func:`object_reconstruction`
re-renders held-out clips of a :class:`~drivelaw.data.datamodules.SyntheticData` split with those
labels and scores the VAE on them, per object class. The frames go through the shards' mp4 codec
first (what the VAE is trained and scored on), and the codec's own loss is reported beside them.

``single_frames=True`` encodes every frame as its own image, as the planner's feature source
encodes the history frames (``VideoDiTFeatures.encode_history``); otherwise whole clips.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from drivelaw.data.datamodules import SyntheticData
from drivelaw.data.synth.render import OBJECT_CLASSES
from drivelaw.data.synth.scene import make_scene
from drivelaw.data.synthetic import scene_seed
from drivelaw.data.video_codec import decode_mp4, encode_mp4
from drivelaw.data.video_view import to_model_video


def labelled_clips(data: SyntheticData, split: str = "val", scenes: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first ``scenes`` clips of ``split`` (default: all of them): the rendered frames and the
    same after the shards' mp4 round trip, ``uint8 [N, T, H, W, 3]`` each, and their object
    labels ``uint8 [N, T, H, W]`` (index + 1 in ``OBJECT_CLASSES``, 0: background)."""
    spec = data.spec(split)
    count = spec.scenes if scenes is None else min(scenes, spec.scenes)
    rendered, coded, labels = [], [], []
    for index in range(count):
        scene = make_scene(scene_seed(spec, index), spec.frames, spec.fps, spec.width, spec.height,
                           events=spec.events, object_labels=True)
        rendered.append(scene.frames)
        coded.append(decode_mp4(encode_mp4(scene.frames, spec.fps), expected_frames=spec.frames))
        labels.append(scene.object_labels)
    return np.stack(rendered), np.stack(coded), np.stack(labels)


def _psnr_db(squared_error_sum: float, count: int) -> float | None:
    """PSNR in dB of [-1, 1] pixels from a summed squared error over ``count`` values (None: no values)."""
    if count == 0:
        return None
    mse = squared_error_sum / count
    return math.inf if mse == 0 else 10 * math.log10(4.0 / mse)


def region_psnr(reconstruction: torch.Tensor, target: torch.Tensor, labels: torch.Tensor) -> dict[str, float | None]:
    """PSNR in dB, pooled over the batch, of the whole frames, of every object pixel and of each
    object class: ``reconstruction`` / ``target`` ``(N, 3, T, H, W)`` in [-1, 1], ``labels``
    ``(N, T, H, W)``. A class without pixels gives None."""
    error = (reconstruction.float() - target.float()).pow(2).sum(dim=1)  # (N, T, H, W), summed over RGB
    regions = {"frame": torch.ones_like(labels, dtype=torch.bool), "objects": labels > 0}
    regions |= {name: labels == index + 1 for index, name in enumerate(OBJECT_CLASSES)}
    return {name: _psnr_db(float(error[mask].sum()), 3 * int(mask.sum())) for name, mask in regions.items()}


def to_model(frames: np.ndarray) -> torch.Tensor:
    """``uint8 [N, T, H, W, 3]`` -> float ``(N, 3, T, H, W)`` in [-1, 1], as the video view converts a clip."""
    return torch.stack([to_model_video(clip) for clip in frames])


def as_single_frames(video: torch.Tensor) -> torch.Tensor:
    """``(N, 3, T, H, W)`` -> every frame as a one-frame clip ``(N * T, 3, 1, H, W)``."""
    n, channels, frames, height, width = video.shape
    return video.transpose(1, 2).reshape(n * frames, channels, 1, height, width)


@torch.no_grad()
def reconstruct(vae, video: torch.Tensor, single_frames: bool = False, batch_size: int = 8) -> torch.Tensor:
    """``vae`` (:class:`~drivelaw.models.vae.VideoVAE`) encode + decode of ``video`` ``(N, 3, T, H, W)``:
    whole clips, or (``single_frames``) every frame as a one-frame clip."""
    n, channels, frames, height, width = video.shape
    clips = as_single_frames(video) if single_frames else video
    out = torch.cat([vae.decode(vae.encode(clips[i : i + batch_size])) for i in range(0, len(clips), batch_size)])
    return out.reshape(n, frames, channels, height, width).transpose(1, 2) if single_frames else out


def object_reconstruction(vae, data: SyntheticData, split: str = "val", scenes: int | None = None,
                          single_frames: bool = False) -> dict[str, dict[str, float | None]]:
    """``{"vae": region PSNRs, "codec": the mp4 round trip's}`` (see :func:`region_psnr`) on the
    first ``scenes`` clips of ``data``'s ``split``, re-rendered with their object labels."""
    rendered, coded, labels = labelled_clips(data, split, scenes)
    target, labels = to_model(coded), torch.from_numpy(labels)
    return {
        "vae": region_psnr(reconstruct(vae, target, single_frames), target, labels),
        "codec": region_psnr(target, to_model(rendered), labels),
    }
