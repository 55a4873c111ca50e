"""The learning-rate schedule every LightningModule here configures the same way: built on its
optimizer, stepped every optimizer step, and checked against the run's length."""

from __future__ import annotations

import torch
from lightning.pytorch.cli import LRSchedulerCallable

from drivelaw.errors import ConfigError


def scheduler_config(optimizer: torch.optim.Optimizer, lr_scheduler: LRSchedulerCallable, max_steps: int) -> dict:
    """Lightning's scheduler entry for ``lr_scheduler`` built on ``optimizer``, stepped every step.
    A cosine schedule shorter than ``max_steps`` (its ``T_max``) would raise the learning rate again
    after ``T_max`` steps, so it is refused. A ``LinearLR`` shorter than the run needs no such
    guard: past ``total_iters`` it holds ``end_factor`` (a warm-up is meant to be shorter). A
    ``LinearLR`` warm-up (rising) longer than the run never reaches the rate it was given, so it is
    refused too."""
    scheduler = lr_scheduler(optimizer)
    if isinstance(scheduler, torch.optim.lr_scheduler.LinearLR) and scheduler.start_factor < scheduler.end_factor:
        if 0 < max_steps < scheduler.total_iters:
            raise ConfigError(
                f"lr_scheduler LinearLR warms up over total_iters={scheduler.total_iters} steps but trainer.max_steps="
                f"{max_steps}: the run would end before reaching its learning rate. Fix: set "
                f"--model.init_args.lr_scheduler.init_args.total_iters={max_steps} (or less), or lr_scheduler: null"
            )
    period = getattr(scheduler, "T_max", None)
    if period is not None and 0 < period < max_steps:
        raise ConfigError(
            f"lr_scheduler {type(scheduler).__name__} has T_max={period} but trainer.max_steps={max_steps}: after "
            f"step {period} the cosine would raise the learning rate again. Fix: set "
            f"--model.init_args.lr_scheduler.init_args.T_max={max_steps} (or more)"
        )
    return {"scheduler": scheduler, "interval": "step"}


def step_schedule(optimizer: torch.optim.Optimizer, lr_scheduler: LRSchedulerCallable | None, max_steps: int):
    """``configure_optimizers``' return value for one optimizer: the optimizer alone, or with
    :func:`scheduler_config` of ``lr_scheduler``."""
    if lr_scheduler is None:
        return optimizer
    return {"optimizer": optimizer, "lr_scheduler": scheduler_config(optimizer, lr_scheduler, max_steps)}
