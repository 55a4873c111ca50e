import functools

import pytest
import torch

from drivelaw.errors import ConfigError
from drivelaw.lit.lr_schedules import step_schedule


def optimizer():
    return torch.optim.AdamW([torch.nn.Parameter(torch.zeros(2))], lr=1e-3)


def test_no_scheduler_is_the_optimizer_alone():
    opt = optimizer()
    assert step_schedule(opt, None, max_steps=100) is opt


def test_a_cosine_as_long_as_the_run_is_stepped_every_step():
    cosine = functools.partial(torch.optim.lr_scheduler.CosineAnnealingLR, T_max=100, eta_min=1e-5)
    config = step_schedule(optimizer(), cosine, max_steps=100)
    assert config["lr_scheduler"]["interval"] == "step"
    assert isinstance(config["lr_scheduler"]["scheduler"], torch.optim.lr_scheduler.CosineAnnealingLR)


def test_a_cosine_shorter_than_the_run_names_t_max_and_the_fix():
    cosine = functools.partial(torch.optim.lr_scheduler.CosineAnnealingLR, T_max=50)
    with pytest.raises(ConfigError, match=r"T_max=50 but trainer.max_steps=200.*T_max=200"):
        step_schedule(optimizer(), cosine, max_steps=200)


def test_a_linear_decay_shorter_than_the_run_is_accepted_and_holds_its_end_factor():
    """Unlike a cosine, a LinearLR never raises the rate again past ``total_iters`` (and warm-ups are
    shorter than the run by design), so it needs no guard."""
    linear = functools.partial(torch.optim.lr_scheduler.LinearLR, start_factor=1.0, end_factor=0.1, total_iters=10)
    config = step_schedule(optimizer(), linear, max_steps=30)
    scheduler = config["lr_scheduler"]["scheduler"]
    rates = []
    for _ in range(30):
        scheduler.optimizer.step()
        scheduler.step()
        rates.append(scheduler.get_last_lr()[0])
    assert rates[9] == pytest.approx(1e-4) and rates[-1] == pytest.approx(1e-4)
    assert all(a >= b for a, b in zip(rates, rates[1:]))
