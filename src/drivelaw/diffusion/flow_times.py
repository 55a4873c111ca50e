"""The distribution of the training times ``t`` of the planner's flow (t = 0 data, t = 1 noise).

- ``uniform``: t ~ U[0, 1), what the paper's eq. 10 leaves unsaid and drivelaw's default;
- ``logit_normal``: t = sigmoid(m + s n), n ~ N(0, 1) (SD3's logit-normal, diffusers'
  ``compute_density_for_timestep_sampling``). The released DriveLaW-Act trainer
  (``run_training_videodrive.py``) draws its action times this way through its "shifted
  logit-normal" sampler, whose shift it computes from the sequence length of the 8 trajectory
  poses: m = 0.586, s = 1 (mean t 0.62, 72% of the draws above 0.5: noisier than uniform).

The draws go through :mod:`drivelaw.diffusion.keyed_noise`, so ``training_noise: keyed`` keeps a
sample's times independent of its batch (diffusers' helper draws once per batch on one generator).
"""

from __future__ import annotations

from typing import Literal

import torch

from drivelaw.diffusion.keyed_noise import KeyedDraws, draw_rand, draw_randn

FlowTimeSampling = Literal["uniform", "logit_normal"]
FLOW_TIME_SAMPLINGS = ("uniform", "logit_normal")


def check_flow_time_sampling(sampling: str, logit_std: float) -> None:
    """Refuse an unknown ``sampling`` or a non-positive logit-normal ``logit_std``."""
    if sampling not in FLOW_TIME_SAMPLINGS:
        raise ValueError(f"action_time_sampling={sampling!r}: choose one of {', '.join(FLOW_TIME_SAMPLINGS)}")
    if sampling == "logit_normal" and not logit_std > 0:
        raise ValueError(f"action_time_logit_std={logit_std} must be > 0 (the released trainer's is 1.0)")


def draw_flow_times(
    batch_size: int,
    sampling: FlowTimeSampling,
    logit_mean: float = 0.0,
    logit_std: float = 1.0,
    draws: KeyedDraws | None = None,
    generator: torch.Generator | None = None,
    device=None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Flow times ``(B,)`` in [0, 1] drawn as ``sampling`` says (name ``t`` of ``draws`` when
    given, else one draw from ``generator``)."""
    if sampling == "uniform":
        return draw_rand((batch_size,), "t", draws, generator, device, dtype)
    normal = draw_randn((batch_size,), "t", draws, generator, device, torch.float32)
    return torch.sigmoid(logit_mean + logit_std * normal).to(dtype)
