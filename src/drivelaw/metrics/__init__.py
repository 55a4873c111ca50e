"""Evaluation metrics: FVD and per-frame FID for the video model, L2 / collision / a local
PDMS-style score for the planner (see DESIGN.md section 7).

- :mod:`~drivelaw.metrics.frechet`: Frechet distance (float64, symmetric square root) and the
  streaming :class:`GaussianStats`.
- :mod:`~drivelaw.metrics.fvd`, :mod:`~drivelaw.metrics.fid`: torchmetrics metrics over I3D and
  InceptionV3 features; detector weights come from local paths only.
- :mod:`~drivelaw.metrics.planning`: ``PlanningL2``, ``CollisionRate`` (ST-P3 and UniAD protocols)
  and ``PDMSLocal`` (PDMS-style, local; not the official NAVSIM score).
"""

from drivelaw.metrics.fid import FrechetInceptionDistance, InceptionFeatures, VideoFID
from drivelaw.metrics.frechet import GaussianStats, NotEnoughSamplesError, frechet_distance
from drivelaw.metrics.frechet_metric import FrechetFeatureMetric
from drivelaw.metrics.fvd import FVD, FrechetVideoDistance
from drivelaw.metrics.planning import CollisionRate, PDMSLocal, PlanningL2
from drivelaw.metrics.weights import DetectorWeightsError

__all__ = [
    "FVD",
    "CollisionRate",
    "DetectorWeightsError",
    "FrechetFeatureMetric",
    "FrechetInceptionDistance",
    "FrechetVideoDistance",
    "GaussianStats",
    "InceptionFeatures",
    "NotEnoughSamplesError",
    "PDMSLocal",
    "PlanningL2",
    "VideoFID",
    "frechet_distance",
]
