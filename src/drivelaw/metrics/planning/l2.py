"""L2 displacement error of planned ego positions at 1/2/3 s, ST-P3 and UniAD protocols.

Per step: the Euclidean distance (metres) between planned and GT x, y (anchor ego frame); heading is
not used. ``l2_stp3_{t}`` averages it over the steps up to t; ``l2_uniad_{t}`` takes it at t (see
:mod:`~drivelaw.metrics.planning.protocols`); ``*_avg`` is the mean over the horizons. All outputs
are means over scenes, in metres (NaN before any scene).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torchmetrics import Metric

from drivelaw.metrics.planning.geometry import check_finite_poses
from drivelaw.metrics.planning.protocols import (
    HORIZONS_S,
    horizon_indices,
    horizon_name,
    stp3_reduce,
    uniad_reduce,
)


def l2_per_step(trajectory: Tensor, target: Tensor) -> Tensor:
    """``(B, F)`` metres between planned and GT positions of poses ``(B, F, 3)``."""
    if trajectory.shape != target.shape or trajectory.ndim != 3 or trajectory.shape[-1] < 2:
        raise ValueError(f"trajectory {tuple(trajectory.shape)} and target {tuple(target.shape)} must both be (B, F, 3)")
    check_finite_poses(trajectory)
    check_finite_poses(target, "target")
    return torch.linalg.vector_norm(trajectory[..., :2].double() - target[..., :2].double(), dim=-1)


class PlanningL2(Metric):
    """Mean L2 error at the horizons under both protocols; ``compute()`` -> ``{name: scalar tensor}``.

    Args:
        horizons_s: horizons in seconds (1, 2, 3).
        step_s: time between poses, seconds (0.5 for 2 Hz).

    ``update(trajectory (B, F, 3), target (B, F, 3))``. States: per-horizon sums and a scene count.
    """

    higher_is_better = False
    is_differentiable = False
    full_state_update = False

    def __init__(self, horizons_s: Sequence[float] = HORIZONS_S, step_s: float = 0.5, **kwargs) -> None:
        super().__init__(**kwargs)
        self.horizons_s, self.step_s = tuple(horizons_s), step_s
        self.add_state("stp3_sum", torch.zeros(len(self.horizons_s), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("uniad_sum", torch.zeros(len(self.horizons_s), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, trajectory: Tensor, target: Tensor) -> None:
        per_step = l2_per_step(trajectory, target)  # (B, F)
        indices = horizon_indices(self.horizons_s, self.step_s, per_step.shape[1])
        self.stp3_sum += stp3_reduce(per_step, indices).sum(dim=0)
        self.uniad_sum += uniad_reduce(per_step, indices).sum(dim=0)
        self.count += per_step.shape[0]

    def compute(self) -> dict[str, Tensor]:
        out = {}
        for protocol, total in (("stp3", self.stp3_sum), ("uniad", self.uniad_sum)):
            means = total / torch.where(self.count > 0, self.count, torch.nan)  # no scenes: NaN, not 0 m
            for horizon, value in zip(self.horizons_s, means):
                out[f"l2_{protocol}_{horizon_name(horizon)}"] = value
            out[f"l2_{protocol}_avg"] = means.mean()
        return out
