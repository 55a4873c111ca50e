"""I3D feature extractors for FVD, each bundled with the preprocessing its weights expect.

Two detectors, chosen by name (``FrechetVideoDistance(detector=...)``):

``"inception_i3d"``
    The in-project :class:`~drivelaw.metrics.i3d.InceptionI3d` loading ``i3d_pretrained_400.pt``
    (the VideoGPT/TATS port of the Kinetics-400 RGB I3D) from a local path. Preprocessing: pixels
    to [0, 1], every frame resized to ``size`` x ``size`` (224; bilinear, ``align_corners=False``,
    no antialias, aspect ratio *not* kept, as the TF FVD reference resizes), scaled to [-1, 1].
    Features: the 400 logits averaged over time. (VideoGPT itself feeds [-0.5, 0.5] after a short-side
    resize and centre crop; its FVD numbers are therefore not directly comparable to TF's.)

``"torchscript"``
    A TorchScript I3D such as StyleGAN-V's ``i3d_torchscript.pt`` (a port of the tf.hub I3D used by
    the original TF FVD), called ``detector(x, rescale=..., resize=..., return_features=True)`` and
    returning the 400 pre-softmax logits ``(B, 400)``. Two documented conventions:

    - ``torchscript_preprocessing="drivelaw"``: the same preprocessing as above, then
      ``rescale=False, resize=False`` with float32 ``x`` in [-1, 1] at 224 (fvd-comparison's check
      against the TF model uses exactly this call);
    - ``"detector"``: StyleGAN-V's call: ``x`` uint8 in [0, 255] at the input size with
      ``rescale=True, resize=True``, so the detector rescales and resizes itself.

Inputs everywhere: ``(B, 3, T, H, W)``, uint8 [0, 255] or float [-1, 1]; 16 frames is the FVD
convention. Weights are read from local files only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import torch
from torch import Tensor, nn

from drivelaw.metrics.i3d import InceptionI3d
from drivelaw.metrics.preprocessing import check_videos, resize_frames, to_unit_range
from drivelaw.metrics.weights import DetectorWeightsError, load_state_dict_strict, require_weights_path

I3D_FEATURES = 400
_I3D_HINT = "i3d_pretrained_400.pt, the Kinetics-400 InceptionI3d state dict distributed with VideoGPT"
_TORCHSCRIPT_HINT = "a TorchScript I3D such as StyleGAN-V's i3d_torchscript.pt"


def _resize_text(size: int) -> str:
    return f"each frame resized to {size}x{size} (bilinear, align_corners=False, no antialias, aspect ratio not kept)"


class I3DFeatures(nn.Module):
    """In-project InceptionI3d with its FVD preprocessing: ``(B, 3, T, H, W)`` -> ``(B, 400)``.

    Args:
        weights: local path of ``i3d_pretrained_400.pt``.
        size: frame size fed to I3D; 224 is the FVD convention (smaller only in smoke tests).
        allow_random_weights: tests only: with ``weights=None`` keep the random initialisation.
    """

    num_features = I3D_FEATURES

    def __init__(self, weights: str | Path | None, size: int = 224, allow_random_weights: bool = False) -> None:
        super().__init__()
        self.size = size
        self.network = InceptionI3d(num_classes=I3D_FEATURES)
        if weights is None and allow_random_weights:
            self.source = "RANDOM WEIGHTS (tests only; scores are meaningless)"
        else:
            path = require_weights_path(weights, "FVD detector 'inception_i3d'", _I3D_HINT)
            load_state_dict_strict(self.network, path, "InceptionI3d")
            self.source = str(path)
        self.eval()

    def describe(self) -> str:
        return (
            f"detector InceptionI3d (Kinetics-400, 400 logits averaged over time) from {self.source}; "
            f"preprocessing: uint8/255 or (x+1)/2 -> [0, 1], {_resize_text(self.size)}, scaled to [-1, 1]"
        )

    def forward(self, videos: Tensor) -> Tensor:
        check_videos(videos)
        x = resize_frames(to_unit_range(videos), self.size) * 2.0 - 1.0  # (B, 3, T, size, size)
        return self.network(x)  # (B, 400)


class TorchScriptI3DFeatures(nn.Module):
    """A TorchScript I3D file (StyleGAN-V's ``i3d_torchscript.pt``): ``(B, 3, T, H, W)`` -> ``(B, 400)``.

    Args:
        weights: local path of the TorchScript file.
        size: frame size for ``preprocessing="drivelaw"`` (224).
        preprocessing: ``"drivelaw"`` or ``"detector"``; see the module docstring.
    """

    num_features = I3D_FEATURES

    def __init__(
        self, weights: str | Path | None, size: int = 224, preprocessing: Literal["drivelaw", "detector"] = "drivelaw"
    ) -> None:
        super().__init__()
        if preprocessing not in ("drivelaw", "detector"):
            raise ValueError(f"torchscript preprocessing must be 'drivelaw' or 'detector', got {preprocessing!r}")
        path = require_weights_path(weights, "FVD detector 'torchscript'", _TORCHSCRIPT_HINT)
        try:
            self.network = torch.jit.load(str(path), map_location="cpu").eval()
        except Exception as error:  # re-raised with the file named
            raise DetectorWeightsError(f"cannot load TorchScript detector {path}: {error}") from error
        self.size, self.preprocessing, self.source = size, preprocessing, str(path)

    def describe(self) -> str:
        if self.preprocessing == "drivelaw":
            steps = (
                f"uint8/255 or (x+1)/2 -> [0, 1], {_resize_text(self.size)}, scaled to [-1, 1], float32; "
                "called with rescale=False, resize=False, return_features=True"
            )
        else:
            steps = (
                "pixels -> uint8 [0, 255] at the input size; called with rescale=True, resize=True, "
                "return_features=True (the detector rescales to [-1, 1] and resizes to 224 itself)"
            )
        return f"detector TorchScript I3D (400 pre-softmax logits) from {self.source}; preprocessing: {steps}"

    def forward(self, videos: Tensor) -> Tensor:
        check_videos(videos)
        unit = to_unit_range(videos)
        if self.preprocessing == "drivelaw":
            x = resize_frames(unit, self.size) * 2.0 - 1.0
            features = self.network(x, rescale=False, resize=False, return_features=True)
        else:
            x = (unit * 255.0).round_().to(torch.uint8)
            features = self.network(x, rescale=True, resize=True, return_features=True)
        return features.reshape(features.shape[0], -1).float()  # (B, 400)


def build_video_detector(
    detector: Literal["inception_i3d", "torchscript"],
    weights: str | Path | None,
    size: int = 224,
    torchscript_preprocessing: Literal["drivelaw", "detector"] = "drivelaw",
    allow_random_weights: bool = False,
) -> nn.Module:
    """The FVD feature extractor named ``detector`` (see the module docstring)."""
    if detector == "inception_i3d":
        return I3DFeatures(weights, size, allow_random_weights)
    if detector == "torchscript":
        return TorchScriptI3DFeatures(weights, size, torchscript_preprocessing)
    raise ValueError(f"unknown FVD detector {detector!r}; use 'inception_i3d' or 'torchscript'")
