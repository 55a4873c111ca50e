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
