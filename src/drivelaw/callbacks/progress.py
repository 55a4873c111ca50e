"""Progress bars that count a step-limited fit's steps.

Every stage config bounds its fit by ``max_steps`` (``max_epochs: -1``), while Lightning's bars count
the batches of one epoch: on the README's main job (16 scenes, batch 2) the bar restarts every few
steps, and the rich bar reads "Epoch 24/-2" (``max_epochs - 1``). These bars put ``step: 193/200``
in front of the metrics and drop the "/-2"; everything else is Lightning's bar as it is. Where stdout
is not a terminal the bar is tqdm's, which writes its updates to a log as they come.
"""

from __future__ import annotations

import sys
from typing import TextIO

from lightning.pytorch.callbacks import ProgressBar, RichProgressBar, TQDMProgressBar
from lightning.pytorch.callbacks.progress.rich_progress import _RICH_AVAILABLE


class _StepCount:
    """Adds the optimizer step out of ``max_steps`` to a bar's metrics while fitting."""

    def get_metrics(self, trainer, pl_module) -> dict:
        items = super().get_metrics(trainer, pl_module)
        if trainer.state.fn == "fit" and trainer.max_steps > 0:
            items = {"step": f"{trainer.global_step}/{trainer.max_steps}", **items}
        return items


class StepTQDMProgressBar(_StepCount, TQDMProgressBar):
    """Lightning's tqdm bar with the step count."""


class StepRichProgressBar(_StepCount, RichProgressBar):
    """Lightning's rich bar with the step count, and "Epoch N" without "/-2" when no epoch limit is set."""

    def _get_train_description(self, current_epoch: int) -> str:
        max_epochs = self.trainer.max_epochs
        if max_epochs is not None and max_epochs < 0:
            return f"{f'Epoch {current_epoch}':{len(self.validation_description)}}"  # padded as Lightning pads it
        return super()._get_train_description(current_epoch)


FILE_REFRESH_STEPS = 10
"""Steps between the tqdm bar's updates when stdout is a file or a pipe (a SLURM log): one line each."""


def step_progress_bar(stream: TextIO | None = None) -> ProgressBar:
    """The bar Lightning would choose (rich when installed, else tqdm), with the step count; tqdm,
    updated every :data:`FILE_REFRESH_STEPS` batches, when ``stream`` (stdout, where both bars write)
    is not a terminal: rich draws nothing there until the fit ends (measured: one line, after 120
    steps), so a SLURM log or a redirected run showed no progress for the whole fit."""
    if not (stream or sys.stdout).isatty():
        return StepTQDMProgressBar(refresh_rate=FILE_REFRESH_STEPS)
    return StepRichProgressBar() if _RICH_AVAILABLE else StepTQDMProgressBar()


def use_step_progress_bar(trainer) -> None:
    """Swap the bar the trainer made itself for :func:`step_progress_bar`; a subclass is left alone.

    A configured ``RichProgressBar`` or ``TQDMProgressBar`` looks the same as the trainer's own, so
    the caller checks the configuration first (``DriveLawCLI.instantiate_trainer``).
    """
    bar = trainer.progress_bar_callback
    if type(bar) in (RichProgressBar, TQDMProgressBar):
        trainer.callbacks[trainer.callbacks.index(bar)] = step_progress_bar()
