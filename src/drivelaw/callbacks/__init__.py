"""Lightning callbacks: prediction writers, noise reinjection, feature caches, test reports, loggers, the skip and out-of-memory reports, a step-counting progress bar."""

from drivelaw.callbacks.feature_cache import DenoiseStepLatentCache
from drivelaw.callbacks.loggers import FVDLogger, TrajectoryPlotLogger
from drivelaw.callbacks.noise_reinjection import NoiseReinjection
from drivelaw.callbacks.oom_report import OOMReport
from drivelaw.callbacks.planning_report import PlanningMetricsReport
from drivelaw.callbacks.planning_writer import PlanningPredictionWriter
from drivelaw.callbacks.progress import StepRichProgressBar, StepTQDMProgressBar
from drivelaw.callbacks.skip_report import SkipReport
from drivelaw.callbacks.video_report import VideoMetricsReport
from drivelaw.callbacks.video_writer import VideoPredictionWriter

__all__ = [
    "DenoiseStepLatentCache",
    "FVDLogger",
    "NoiseReinjection",
    "OOMReport",
    "PlanningMetricsReport",
    "PlanningPredictionWriter",
    "SkipReport",
    "StepRichProgressBar",
    "StepTQDMProgressBar",
    "TrajectoryPlotLogger",
    "VideoMetricsReport",
    "VideoPredictionWriter",
]
