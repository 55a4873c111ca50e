"""Skip training steps whose loss is not finite, count them, and stop a run that keeps producing them.

A NaN or inf loss (a bad batch, an fp16/bf16 overflow, a diverging step) would otherwise write NaN
into every weight in one optimizer step, and a multi-day run would go on training a dead model.
:class:`NonFiniteLossGuard` is a LightningModule mixin: ``training_step`` passes its loss through
:meth:`~NonFiniteLossGuard.finite_loss`, which returns ``None`` for a non-finite one (Lightning
then runs no backward and no optimizer step). On several ranks the decision is all-reduced, so
every rank skips the same step and none waits in a collective the others never enter. The skips
are logged as ``train/nonfinite_skipped`` (the run's total, kept in the checkpoint, so a resumed
run goes on counting); ``max_nonfinite_steps`` in a row stop the run with an error that names the
step and the batch keys.
"""

from __future__ import annotations

import torch
from lightning.pytorch.utilities import rank_zero_warn

from drivelaw.distributed import any_rank
from drivelaw.errors import ConfigError


class NonFiniteLossError(RuntimeError):
    """Too many non-finite losses in a row: the run stops."""


def check_max_nonfinite_steps(value: int) -> None:
    if value < 1:
        raise ConfigError(f"max_nonfinite_steps={value}; it must be >= 1 (the non-finite losses in a row that stop a run)")


class NonFiniteLossGuard:
    """Mixin for LightningModules whose ``hparams`` hold ``max_nonfinite_steps``."""

    _nonfinite_total = 0
    _nonfinite_in_a_row = 0

    def finite_loss(self, loss: torch.Tensor, batch: dict) -> torch.Tensor | None:
        """``loss`` when it is finite on every rank; else ``None`` (the step is skipped), or
        :class:`NonFiniteLossError` after ``max_nonfinite_steps`` such steps in a row."""
        bad = ~torch.isfinite(loss.detach()).all()
        trainer = self._trainer  # None when a test or a script calls training_step directly
        if trainer is not None and trainer.world_size > 1:
            bad = any_rank(trainer.strategy, bool(bad))
        if not bool(bad):
            self._nonfinite_in_a_row = 0
            return loss
        self._nonfinite_total += 1
        self._nonfinite_in_a_row += 1
        if trainer is not None:
            self.log("train/nonfinite_skipped", float(self._nonfinite_total), batch_size=len(batch["key"]))
        keys = list(batch["key"])
        where = f"step {self.global_step}, batch keys {keys[:8]}{' ...' if len(keys) > 8 else ''}"
        limit = self.hparams.max_nonfinite_steps
        if self._nonfinite_in_a_row >= limit:
            raise NonFiniteLossError(
                f"{self._nonfinite_in_a_row} non-finite losses in a row (model.init_args.max_nonfinite_steps={limit}), "
                f"the last at {where}: lower the learning rate, train in float32 or bf16 instead of fp16, or check these samples"
            )
        rank_zero_warn(f"non-finite loss at {where}: step skipped ({self._nonfinite_in_a_row} in a row, {self._nonfinite_total} in this run)")
        return None

    # A module that defines these hooks too calls ``super()`` in them.
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["nonfinite_steps"] = {"total": self._nonfinite_total, "in_a_row": self._nonfinite_in_a_row}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        counts = checkpoint.get("nonfinite_steps", {})
        self._nonfinite_total = int(counts.get("total", 0))
        self._nonfinite_in_a_row = int(counts.get("in_a_row", 0))
