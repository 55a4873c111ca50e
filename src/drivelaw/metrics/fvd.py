"""Frechet Video Distance (Unterthiner et al. 2018) as a torchmetrics ``Metric``.

FVD = Frechet distance (float64, symmetric square root) between Gaussians fitted to the I3D
features (400 Kinetics logits) of real and generated clips. ``update(videos, real)`` takes
``(B, 3, T, H, W)`` clips, uint8 [0, 255] or float [-1, 1]; ``compute()`` returns a float. The
detector and its preprocessing are chosen together (:mod:`drivelaw.metrics.fvd_detectors`) and
printed once at construction (:meth:`describe`). FVD values depend on the clip length, frame rate,
clip sampler and number of clips: report them with the score.

States (``real_sum/outer/count``, ``fake_*``) are float64 sums, so FVD over several processes
equals FVD over the union of their clips.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from drivelaw.metrics.frechet_metric import FrechetFeatureMetric
from drivelaw.metrics.fvd_detectors import build_video_detector


class FrechetVideoDistance(FrechetFeatureMetric):
    """FVD over I3D features.

    Args:
        detector: ``"inception_i3d"`` (in-project module, ``i3d_pretrained_400.pt``) or
            ``"torchscript"`` (e.g. StyleGAN-V's ``i3d_torchscript.pt``).
        weights: local path of the detector's weights; nothing is downloaded.
        size: frame size fed to I3D (224 is the FVD convention).
        torchscript_preprocessing: ``"drivelaw"`` (resize and scale here, call with
            ``rescale=False, resize=False``) or ``"detector"`` (uint8 in, ``rescale=True, resize=True``).
        allow_random_weights: tests only: ``weights=None`` keeps random I3D weights.
        min_samples: fewest clips per side; ``None`` means 401 (a non-singular 400-d covariance).
        verbose: print :meth:`describe` once on rank zero.
    """

    def __init__(
        self,
        detector: Literal["inception_i3d", "torchscript"] = "inception_i3d",
        weights: str | Path | None = None,
        size: int = 224,
        torchscript_preprocessing: Literal["drivelaw", "detector"] = "drivelaw",
        allow_random_weights: bool = False,
        min_samples: int | None = None,
        verbose: bool = True,
        **kwargs,
    ) -> None:
        extractor = build_video_detector(detector, weights, size, torchscript_preprocessing, allow_random_weights)
        super().__init__(extractor, extractor.num_features, min_samples=min_samples, verbose=verbose, **kwargs)


FVD = FrechetVideoDistance
