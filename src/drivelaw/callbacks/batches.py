"""Batches a callback reads itself (not from the loop) made as the loop hands them to the model."""

from __future__ import annotations

import torch
from lightning.pytorch.utilities import move_data_to_device


def on_device(trainer, batch: dict, device: torch.device) -> dict:
    """``batch`` on ``device``, then through the data module's ``on_after_batch_transfer``, as
    Lightning's loops do: with ``uint8_frames: true`` (the stage configs) that is where uint8 frames
    become [-1, 1] floats, and a batch that skips it reaches the VAE and the detectors as 0-255."""
    batch = move_data_to_device(batch, device)
    datamodule = getattr(trainer, "datamodule", None)
    return datamodule.on_after_batch_transfer(batch, 0) if datamodule is not None else batch
