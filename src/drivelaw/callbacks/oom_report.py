"""``OOMReport``: an out-of-memory error says which batch it met and which knobs lower the memory.

CUDA's message names bytes, not the cause. On ``torch.OutOfMemoryError`` in a fit, validation,
test or predict step this callback logs (on the rank that ran out) the batch's keys and the
shapes of its tensors, and the settings that trade memory for speed: the batch size, gradient
(activation) checkpointing, the clip length and size, FSDP2 sharding.
"""

from __future__ import annotations

import logging

import lightning as L
import torch

from drivelaw.data.padding import real_count, real_rows

log = logging.getLogger("drivelaw")

KNOBS = (
    "data.init_args.batch_size (lower it; keep the global batch with trainer.accumulate_grad_batches)",
    "model.init_args.gradient_checkpointing: true, or trainer.strategy.init_args.activation_checkpointing: true under FSDP2",
    "data.init_args.num_frames / width / height (shorter or smaller clips)",
    "--config configs/trainer/fsdp.yaml (shard the models over the GPUs)",
)


def describe_batch(batch) -> str:
    """``keys [...]; video (2, 3, 25, 704, 1280) uint8, ...`` of a batch dict."""
    if not isinstance(batch, dict):
        return type(batch).__name__
    keys = list(batch.get("key", []))
    padding = f" ({len(keys) - real_count(batch)} padding rows)" if real_rows(batch) is not None and keys else ""
    shapes = [f"{name} {tuple(value.shape)} {str(value.dtype).removeprefix('torch.')}"
              for name, value in batch.items() if isinstance(value, torch.Tensor)]  # fmt: skip
    return f"keys {keys[:8]}{' ...' if len(keys) > 8 else ''}{padding}; " + ", ".join(shapes)


class OOMReport(L.Callback):
    def __init__(self) -> None:
        self.batch = "no batch yet"
        self.where = "start-up"

    def _remember(self, trainer, batch, where: str) -> None:
        # The description, not the batch: holding its tensors would keep them on the GPU a step longer.
        self.batch, self.where = describe_batch(batch), f"{where} step {trainer.global_step}"

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._remember(trainer, batch, "training")

    def on_validation_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0) -> None:
        self._remember(trainer, batch, "validation")

    def on_test_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0) -> None:
        self._remember(trainer, batch, "test")

    def on_predict_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0) -> None:
        self._remember(trainer, batch, "predict")

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        if not isinstance(exception, torch.OutOfMemoryError):
            return
        log.error(
            "out of memory on rank %d at %s, batch %s. Lower the memory with: %s",
            trainer.global_rank, self.where, self.batch, "; ".join(KNOBS),
        )
