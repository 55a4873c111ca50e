"""Lightning callbacks: prediction writers, noise reinjection, feature caches, loggers."""

from drivelaw.callbacks.feature_cache import DenoiseStepLatentCache
from drivelaw.callbacks.noise_reinjection import NoiseReinjection
from drivelaw.callbacks.planning_writer import PlanningPredictionWriter
from drivelaw.callbacks.video_writer import VideoPredictionWriter

__all__ = ["DenoiseStepLatentCache", "NoiseReinjection", "PlanningPredictionWriter", "VideoPredictionWriter"]
