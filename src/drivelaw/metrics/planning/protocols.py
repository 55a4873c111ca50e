"""The two open-loop nuScenes planning protocols, as reductions of a per-step series.

Planned and GT poses come every ``step_s`` seconds (0.5 s: indices 0..5 are 0.5..3.0 s), so the
horizon ``t`` is the index ``round(t / step_s) - 1``: 1, 3, 5 for 1, 2, 3 s.

- **ST-P3** (also VAD and most later papers): the value at ``t`` is the *mean of the per-step values
  from the first step up to t*. For L2 this averages the displacement over 0.5..t s; for collision it
  is the fraction of steps up to t in collision (ST-P3/VAD take ``obj_coll[:t].mean()``).
- **UniAD**: the value *at* step ``t`` only.
- **any** (collision only): 1 if the ego collides at any step up to ``t``: the "ever collided by t"
  reading, which VAD's code mentions as the more reasonable alternative; reported beside the two.

"avg" is the mean over the horizons (1, 2, 3 s) of the per-horizon values.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

HORIZONS_S = (1.0, 2.0, 3.0)


def horizon_indices(horizons_s: Sequence[float], step_s: float, num_steps: int) -> list[int]:
    """Pose indices of the horizons: ``round(t / step_s) - 1``; each must exist."""
    indices = []
    for horizon in horizons_s:
        index = round(horizon / step_s) - 1
        if index < 0 or index >= num_steps or abs((index + 1) * step_s - horizon) > 1e-6:
            raise ValueError(
                f"horizon {horizon} s is not a pose time of {num_steps} poses every {step_s} s "
                f"({step_s:g}..{num_steps * step_s:g} s)"
            )
        indices.append(index)
    return indices


def stp3_reduce(per_step: Tensor, indices: Sequence[int]) -> Tensor:
    """``(B, F)`` -> ``(B, H)``: mean of steps ``0..index`` for each horizon."""
    running_mean = per_step.cumsum(dim=1) / torch.arange(1, per_step.shape[1] + 1, device=per_step.device)
    return running_mean[:, list(indices)]


def uniad_reduce(per_step: Tensor, indices: Sequence[int]) -> Tensor:
    """``(B, F)`` -> ``(B, H)``: the value at each horizon's step."""
    return per_step[:, list(indices)]


def any_reduce(per_step: Tensor, indices: Sequence[int]) -> Tensor:
    """``(B, F)`` bool/0-1 -> ``(B, H)`` float: 1 if any step ``0..index`` is set."""
    return per_step.float().cummax(dim=1).values[:, list(indices)]


def horizon_name(horizon_s: float) -> str:
    return f"{horizon_s:g}s"
