"""Noise-level schedules for Euler sampling (conventions in ``flow.py``: s = 1 noise, s = 0 clean).

The schedule is LTX-Video's, read from the model folder's ``scheduler/scheduler_config.json``
(diffusers ``FlowMatchEulerDiscreteScheduler``) by :meth:`FlowSchedule.from_folder`:

1. ``N`` levels uniform in time, ``1, 1 - 1/N, ..., 1/N``;
2. time shift. A shift ``k`` maps a level ``s`` to ``s' = k s / (1 + (k - 1) s)``, which fixes 0
   and 1 and for ``k > 1`` spends more steps at high noise. With ``use_dynamic_shifting`` the
   shift depends on the number of latent tokens: ``k = exp(mu)``, ``mu`` linear in the token
   count through ``(base_image_seq_len, base_shift)`` and ``(max_image_seq_len, max_shift)``
   (extrapolated outside, as diffusers does); otherwise ``k`` is the config's ``shift``;
3. terminal stretch (``shift_terminal``): ``1 - s`` is rescaled so that the last level before
   the final step is exactly ``shift_terminal`` (LTX-Video 0.9.1: 0.1), instead of whatever the
   shift left there (0.23 at 30 steps and 4400 tokens);
4. a final 0.

:data:`LTX_VIDEO_091` holds LTX-Video 0.9.1's values, used when a run has no model folder.

:class:`LinearQuadraticSchedule` is the other family a run can pick (``sampling_schedule:
linear_quadratic``): LTX-Video's linear-quadratic levels, which diffusers' ``LTXConditionPipeline``
and the official DriveLaW pipelines hand to 0.9.5's unshifted scheduler as custom timesteps, so they
are used as they are (no token-count shift, no terminal stretch).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Literal

import torch
from torch import Tensor

SCHEDULER_CONFIG = Path("scheduler") / "scheduler_config.json"
"""Where a diffusers pipeline folder keeps its scheduler config."""


def time_shift(sigma: Tensor, shift: float) -> Tensor:
    """Apply ``s' = k s / (1 + (k - 1) s)`` elementwise."""
    return shift * sigma / (1 + (shift - 1) * sigma)


def stretch_to_terminal(sigmas: Tensor, terminal: float) -> Tensor:
    """Rescale ``1 - s`` so that the last entry of ``sigmas`` becomes ``terminal`` (first stays 1)."""
    one_minus = 1.0 - sigmas
    scale = one_minus[-1] / (1.0 - terminal)
    return 1.0 - one_minus / scale


@dataclass(frozen=True)
class FlowSchedule:
    """The fields of a diffusers ``FlowMatchEulerDiscreteScheduler`` config that shape the levels."""

    use_dynamic_shifting: bool = True
    """Shift by ``exp(mu)`` from the token count (LTX) instead of the fixed ``shift``."""
    base_image_seq_len: int = 1024
    base_shift: float = 0.95
    max_image_seq_len: int = 4096
    max_shift: float = 2.05
    shift: float = 1.0
    """Fixed shift, used when ``use_dynamic_shifting`` is false."""
    shift_terminal: float | None = 0.1
    """Last level before the final step (null: no stretch)."""

    def __post_init__(self) -> None:
        if self.shift <= 0:
            raise ValueError(f"scheduler shift must be > 0, got {self.shift}")
        if self.shift_terminal is not None and not 0.0 < self.shift_terminal < 1.0:
            raise ValueError(f"scheduler shift_terminal must be in (0, 1) or null, got {self.shift_terminal}")
        if self.max_image_seq_len <= self.base_image_seq_len:
            raise ValueError(
                f"scheduler max_image_seq_len={self.max_image_seq_len} must exceed base_image_seq_len={self.base_image_seq_len}"
            )

    @classmethod
    def from_config(cls, config: dict) -> FlowSchedule:
        """From a ``scheduler_config.json`` dict; refuses sigma families drivelaw does not implement."""
        for unsupported in ("use_karras_sigmas", "use_exponential_sigmas", "use_beta_sigmas", "invert_sigmas"):
            if config.get(unsupported):
                raise ValueError(f"scheduler config sets {unsupported}: drivelaw's sampler follows LTX-Video's schedule only")
        if config.get("time_shift_type", "exponential") != "exponential":
            raise ValueError(f"scheduler time_shift_type {config['time_shift_type']!r}: only 'exponential' (LTX) is supported")
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in config.items() if k in known})

    @classmethod
    def from_folder(cls, pretrained: str | Path | None, preset: str | None = None) -> FlowSchedule:
        """``<pretrained>/scheduler/scheduler_config.json`` when there is one, else the preset's LTX-Video
        version's (``paper-0.9.5``: 0.9.5's; any other: 0.9.1's)."""
        if pretrained:
            path = Path(pretrained).expanduser() / SCHEDULER_CONFIG
            if path.is_file():
                return cls.from_config(json.loads(path.read_text()))
        return LTX_VIDEO_095 if preset == "paper-0.9.5" else LTX_VIDEO_091

    def to_config(self) -> dict:
        """A ``FlowMatchEulerDiscreteScheduler`` config with these values."""
        return {**asdict(self), "num_train_timesteps": 1000, "time_shift_type": "exponential"}

    def shift_for(self, num_tokens: int) -> float:
        """The time shift for ``num_tokens`` latent tokens (``exp(mu)`` or the fixed ``shift``)."""
        if not self.use_dynamic_shifting:
            return self.shift
        slope = (self.max_shift - self.base_shift) / (self.max_image_seq_len - self.base_image_seq_len)
        mu = self.base_shift + slope * (num_tokens - self.base_image_seq_len)
        return math.exp(mu)

    def sigmas(self, num_steps: int, num_tokens: int, shift: float | None = None, dtype: torch.dtype = torch.float32) -> Tensor:
        """Levels ``[num_steps + 1]`` from 1 down to 0, strictly decreasing (computed in float64).

        ``shift`` overrides the token-count rule (a run's ``sampling_shift``); the terminal stretch
        still applies.
        """
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        shift = self.shift_for(num_tokens) if shift is None else shift
        if shift <= 0:
            raise ValueError(f"shift must be > 0, got {shift}")
        levels = torch.linspace(1.0, 1.0 / num_steps, num_steps, dtype=torch.float64)  # (N,)
        levels = time_shift(levels, shift)
        if self.shift_terminal is not None and num_steps > 1:  # one step: the only level is 1
            levels = stretch_to_terminal(levels, self.shift_terminal)
        return torch.cat([levels, levels.new_zeros(1)]).to(dtype)


LTX_VIDEO_091 = FlowSchedule()
"""LTX-Video 0.9.1's ``scheduler_config.json`` (diffusers' conversion script writes these values)."""

LTX_VIDEO_095 = FlowSchedule(use_dynamic_shifting=False, shift=1.0, shift_terminal=None)
"""LTX-Video 0.9.5's ``scheduler_config.json``: ``FlowMatchEulerDiscreteScheduler(use_dynamic_shifting=False)``,
as diffusers' conversion script writes it (the same levels as :data:`PLAIN`)."""

PLAIN = FlowSchedule(use_dynamic_shifting=False, shift=1.0, shift_terminal=None)
"""Uniform levels ``1, 1 - 1/N, ..., 0`` (no shift, no stretch)."""


# --------------------------------------------------------------------------------------------------
# Linear-quadratic levels (LTX-Video's ``rf.py``; diffusers' ``LTXConditionPipeline`` default)
# --------------------------------------------------------------------------------------------------


def linear_quadratic_sigmas(
    steps: int, threshold_noise: float = 0.025, linear_steps: int | None = None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """LTX-Video's linear-quadratic sigma schedule, ``steps`` values from 1 down (no final 0).

    The first ``linear_steps`` (default half) fall linearly to ``1 - threshold_noise``, the rest
    quadratically towards 0; at 10 steps: 1, .995, .99, .985, .98, .975, .932, .813, .618, .347.
    Computed with Python floats (float64), as the reference does, then cast to ``dtype``."""
    if steps < 2:
        return torch.tensor([1.0], dtype=dtype)
    linear_steps = steps // 2 if linear_steps is None else linear_steps
    linear = [i * threshold_noise / linear_steps for i in range(linear_steps)]
    step_diff = linear_steps - threshold_noise * steps
    quadratic_steps = steps - linear_steps
    quadratic_coef = step_diff / (linear_steps * quadratic_steps**2)
    linear_coef = threshold_noise / linear_steps - 2 * step_diff / quadratic_steps**2
    const = quadratic_coef * linear_steps**2
    quadratic = [quadratic_coef * i**2 + linear_coef * i + const for i in range(linear_steps, steps)]
    return torch.tensor([1.0 - x for x in linear + quadratic], dtype=dtype)


@dataclass(frozen=True)
class LinearQuadraticSchedule:
    """Levels of :func:`linear_quadratic_sigmas`, then 0: the same for any token count.

    The official pipelines pass them to LTX-Video 0.9.5's scheduler (no dynamic shift, shift 1, no
    terminal), which leaves them unchanged; a ``sampling_shift`` has no meaning here and is refused."""

    family: Literal["linear_quadratic"] = "linear_quadratic"
    """Names the family where a schedule is recorded (feature-shard provenance)."""
    threshold_noise: float = 0.025
    """``1 - threshold_noise`` is the level where the linear part ends."""
    linear_steps: int | None = None
    """Steps of the linear part (null: half of them)."""
    base_image_seq_len: int = 1024
    """Only the sampler's default token count (unused by the levels)."""

    def sigmas(self, num_steps: int, num_tokens: int, shift: float | None = None, dtype: torch.dtype = torch.float32) -> Tensor:
        """Levels ``[num_steps + 1]`` from 1 down to 0, strictly decreasing; ``num_tokens`` is ignored."""
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        if shift is not None:
            raise ValueError(f"sampling_shift={shift} does not apply to the linear-quadratic schedule (it is never shifted); set it to null")
        levels = linear_quadratic_sigmas(num_steps, self.threshold_noise, self.linear_steps, dtype=torch.float64)  # (N,)
        return torch.cat([levels, levels.new_zeros(1)]).to(dtype)


SamplingSchedule = Literal["scheduler", "linear_quadratic"]
"""``scheduler``: the model folder's :class:`FlowSchedule` (uniform in time, then its shift and
terminal); ``linear_quadratic``: :class:`LinearQuadraticSchedule` (the official DriveLaW pipelines')."""


def build_sampling_schedule(
    name: SamplingSchedule, scheduler: FlowSchedule, shift: float | None = None
) -> FlowSchedule | LinearQuadraticSchedule:
    """The schedule a run's ``sampling_schedule`` names (``scheduler``: the folder's own ``scheduler``);
    ``shift`` is the run's ``sampling_shift``, refused with the linear-quadratic levels."""
    if name == "scheduler":
        return scheduler
    if name == "linear_quadratic":
        if shift is not None:
            raise ValueError(f"sampling_shift={shift} with sampling_schedule: linear_quadratic, which is never shifted; set it to null")
        return LinearQuadraticSchedule()
    raise ValueError(f"sampling_schedule must be 'scheduler' or 'linear_quadratic', got {name!r}")
