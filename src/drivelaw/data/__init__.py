"""Data: the ``drivelaw.clip/1`` shard contract, the synthetic world, readers, views and DataModules."""

from drivelaw.data.datamodules import PlanningDataModule, SyntheticData, VideoClipDataModule
from drivelaw.data.features import FeatureDataModule
from drivelaw.data.latents import LatentDataModule
from drivelaw.data.pipeline import ClipStream, expand_shards
from drivelaw.data.planning_latents import PlanningLatentDataModule
from drivelaw.data.schema import SCHEMA

__all__ = ["SCHEMA", "ClipStream", "FeatureDataModule", "LatentDataModule", "PlanningDataModule", "PlanningLatentDataModule", "SyntheticData", "VideoClipDataModule", "expand_shards"]
