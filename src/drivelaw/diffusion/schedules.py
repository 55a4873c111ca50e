"""Noise-level schedules for Euler sampling (conventions in ``flow.py``: s = 1 noise, s = 0 clean).

Time shift. A shift ``k`` maps a noise level ``s`` to

    s' = k s / (1 + (k - 1) s),

which fixes 0 and 1, is monotone, and for ``k > 1`` pushes levels towards 1, so more of a fixed
number of steps are spent at high noise (where large video latents need them). ``k = 1`` is the
identity. This is the shift of SD3 / Flux / LTX-Video (with ``k = exp(mu)``).

Resolution-dependent shift. LTX-Video's scheduler config (``use_dynamic_shifting``) picks ``mu``
by linear interpolation in the number of latent tokens between ``(base_image_seq_len=1024,
base_shift=0.95)`` and ``(max_image_seq_len=4096, max_shift=2.05)`` and shifts with ``exp(mu)``;
:func:`resolution_shift` reproduces that rule (the defaults below are those config values).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

# LTX-Video scheduler config (scheduler/scheduler_config.json): dynamic-shift interpolation points.
LTX_BASE_TOKENS = 1024
LTX_MAX_TOKENS = 4096
LTX_BASE_SHIFT = 0.95
LTX_MAX_SHIFT = 2.05


def time_shift(sigma: Tensor, shift: float) -> Tensor:
    """Apply ``s' = k s / (1 + (k - 1) s)`` elementwise."""
    return shift * sigma / (1 + (shift - 1) * sigma)


def inverse_time_shift(sigma: Tensor, shift: float) -> Tensor:
    """Inverse of :func:`time_shift`: ``s = s' / (k - (k - 1) s')``."""
    return sigma / (shift - (shift - 1) * sigma)


def shifted_sigmas(
    num_steps: int, shift: float = 1.0, end: float = 0.0, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Noise levels for ``num_steps`` Euler steps: a tensor ``[num_steps + 1]`` (computed in float64).

    The levels are uniform in *unshifted* time between 1 and the unshifted image of ``end``, then
    shifted (see the module docstring), so they run exactly from 1 to ``end``, strictly decreasing.
    ``end = 0`` is ordinary sampling down to clean latents; ``end = t1 > 0`` stops the latent
    schedule at ``t1`` for hybrid decoding (the decoder takes the last step in pixel space).
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if shift <= 0:
        raise ValueError(f"shift must be > 0, got {shift}")
    if not 0.0 <= end < 1.0:
        raise ValueError(f"end must be in [0, 1), got {end}")
    unshifted_end = inverse_time_shift(torch.tensor(end, dtype=torch.float64), shift)
    grid = torch.linspace(1.0, 0.0, num_steps + 1, dtype=torch.float64)  # (N + 1,)
    unshifted = unshifted_end + (1.0 - unshifted_end) * grid
    sigmas = time_shift(unshifted, shift)
    sigmas[0], sigmas[-1] = 1.0, end  # exact endpoints despite rounding
    return sigmas.to(dtype)


def resolution_shift(
    num_tokens: int,
    base_tokens: int = LTX_BASE_TOKENS,
    max_tokens: int = LTX_MAX_TOKENS,
    base_shift: float = LTX_BASE_SHIFT,
    max_shift: float = LTX_MAX_SHIFT,
) -> float:
    """LTX-Video's resolution-dependent time shift ``exp(mu)`` for ``num_tokens`` latent tokens.

    ``mu`` is linear in ``num_tokens`` through ``(base_tokens, base_shift)`` and
    ``(max_tokens, max_shift)``; like the LTX/diffusers rule it extrapolates outside that range
    (for example 1280x704 with 33 frames is 40 * 22 * 5 = 4400 tokens, a little past 4096).
    """
    slope = (max_shift - base_shift) / (max_tokens - base_tokens)
    mu = base_shift + slope * (num_tokens - base_tokens)
    return math.exp(mu)
