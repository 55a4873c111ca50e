"""Frechet Inception Distance per image and per video frame, as torchmetrics ``Metric``s.

:class:`InceptionFeatures` is the feature module: the in-project
:class:`~drivelaw.metrics.inception_fid.InceptionV3FID` loading ``pt_inception-2015-12-05-*.pth``
(pytorch-fid's port of the TF FID graph) from a local path, with pytorch-fid's preprocessing:
pixels to [0, 1], resized to 299 x 299 (bilinear, ``align_corners=False``, no antialias), scaled to
[-1, 1]; features are the 2048-d pool. (The TF reference resizes with TF1 bilinear; torch-fidelity
mimics that, pytorch-fid does not, so values match pytorch-fid's to resize round-off.)

:class:`FrechetInceptionDistance` takes images ``(N, 3, H, W)``; :class:`VideoFID` takes videos
``(B, 3, T, H, W)`` and feeds every frame, so it is the FID between the sets of all real and all
generated frames. Both return a float from ``compute()`` (float64, symmetric square root).

torchmetrics' own ``torchmetrics.image.fid.FrechetInceptionDistance(feature=InceptionFeatures(...))``
also works without torch-fidelity (the module exposes ``num_features`` and accepts uint8), but its
``compute`` takes ``eigvals`` of the non-symmetric ``S1 S2``; these classes keep the symmetric
float64 form shared with FVD and the sample-count check. Feed it uint8 images: with a custom
feature module torchmetrics (1.9) ignores ``normalize=True`` and passes floats on unchanged, and
floats here mean [-1, 1], so [0, 1] floats would silently read as mid-grey to white.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from drivelaw.metrics.frechet_metric import FrechetFeatureMetric
from drivelaw.metrics.inception_fid import InceptionV3FID
from drivelaw.metrics.preprocessing import check_images, check_videos, resize_images, to_unit_range
from drivelaw.metrics.weights import load_state_dict_strict, require_weights_path

FID_FEATURES = 2048
_FID_HINT = "pt_inception-2015-12-05-6726825d.pth, pytorch-fid's port of the TF FID Inception"


class InceptionFeatures(nn.Module):
    """FID InceptionV3 with its preprocessing: images ``(N, 3, H, W)`` -> features ``(N, 2048)``.

    Args:
        weights: local path of ``pt_inception-2015-12-05-*.pth``.
        size: input size of the network; 299 is the FID convention (75 is its minimum; tests).
        allow_random_weights: tests only: with ``weights=None`` keep the random initialisation.
    """

    num_features = FID_FEATURES

    def __init__(self, weights: str | Path | None, size: int = 299, allow_random_weights: bool = False) -> None:
        super().__init__()
        self.size = size
        self.network = InceptionV3FID()
        if weights is None and allow_random_weights:
            self.source = "RANDOM WEIGHTS (tests only; scores are meaningless)"
        else:
            path = require_weights_path(weights, "FID detector InceptionV3FID", _FID_HINT)
            load_state_dict_strict(self.network, path, "InceptionV3FID")
            self.source = str(path)
        self.eval()

    def describe(self) -> str:
        return (
            f"detector InceptionV3FID (pt_inception-2015-12-05, 2048-d pool features) from {self.source}; "
            f"preprocessing: uint8/255 or (x+1)/2 -> [0, 1], resized to {self.size}x{self.size} "
            "(bilinear, align_corners=False, no antialias), scaled to [-1, 1]"
        )

    def forward(self, images: Tensor) -> Tensor:
        check_images(images)
        x = resize_images(to_unit_range(images), self.size) * 2.0 - 1.0  # (N, 3, size, size)
        return self.network(x)  # (N, 2048)


class FrechetInceptionDistance(FrechetFeatureMetric):
    """FID over images ``(N, 3, H, W)``, uint8 [0, 255] or float [-1, 1].

    Args:
        weights: local path of ``pt_inception-2015-12-05-*.pth``; nothing is downloaded.
        size: network input size (299).
        allow_random_weights: tests only: ``weights=None`` keeps random weights.
        min_samples: fewest images per side; ``None`` means 2049 (a non-singular 2048-d covariance).
        image_batch: images per detector call (bounds memory).
        verbose: print :meth:`describe` once on rank zero.
    """

    def __init__(
        self,
        weights: str | Path | None = None,
        size: int = 299,
        allow_random_weights: bool = False,
        min_samples: int | None = None,
        image_batch: int = 64,
        verbose: bool = True,
        **kwargs,
    ) -> None:
        extractor = InceptionFeatures(weights, size, allow_random_weights)
        super().__init__(extractor, FID_FEATURES, min_samples=min_samples, verbose=verbose, **kwargs)
        self.image_batch = image_batch

    @torch.no_grad()
    def extract(self, inputs: Tensor) -> Tensor:
        chunks = [self.feature_extractor(chunk) for chunk in inputs.split(self.image_batch)]
        return torch.cat(chunks)


class VideoFID(FrechetInceptionDistance):
    """Per-frame FID: ``update(videos (B, 3, T, H, W), real)`` adds all ``B * T`` frames."""

    def describe(self) -> str:
        return super().describe() + "; every frame of each (B, 3, T, H, W) video is one sample"

    @torch.no_grad()
    def extract(self, inputs: Tensor) -> Tensor:
        check_videos(inputs)
        frames = inputs.permute(0, 2, 1, 3, 4).flatten(0, 1)  # (B * T, 3, H, W)
        return super().extract(frames)
