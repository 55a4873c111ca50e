"""Feature reliance: how much a planner's numbers change when what it sees is taken away.

For every test sample the planner plans four times from the same action noise: as it is, with
another sample's scene features (a fixed derangement), with the features zeroed, and with the ego
status zeroed. :func:`per_sample_values` scores each plan per sample (L2 at 1/2/3 s in both
protocols, collision at any step up to 3 s, and the local PDMS-style score where map and agents
exist), and :class:`PairedDifference` accumulates the per-sample differences ``variant - plan``,
so the report gives each effect as a mean with its standard error (``std / sqrt(n)``, the paired
test's): a planner that uses its features gets a positive, several-SE derangement penalty on L2.

The derangement is within the test batch: sample ``i`` takes the features of sample ``i + 1``
(cyclically), which needs batches of at least 2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor
from torchmetrics import Metric

from drivelaw.metrics.planning.collision import counted_collisions
from drivelaw.metrics.planning.geometry import EgoShape
from drivelaw.metrics.planning.l2 import l2_per_step
from drivelaw.metrics.planning.protocols import (
    HORIZONS_S,
    any_reduce,
    horizon_indices,
    horizon_name,
    stp3_reduce,
    uniad_reduce,
)

VARIANTS = {
    "deranged_features": "features of another sample (derangement)",
    "zero_features": "features zeroed",
    "zero_ego_status": "ego status zeroed",
}
"""Variant name -> what it changes, as the report prints it."""


def derangement(batch_size: int, device: torch.device | str | None = None) -> Tensor:
    """Indices ``(B,)`` with no fixed point: ``i -> (i + 1) mod B``."""
    if batch_size < 2:
        raise ValueError("a feature derangement needs test batches of at least 2 samples; raise data.init_args.batch_size")
    return (torch.arange(batch_size, device=device) + 1) % batch_size


def per_sample_values(
    plan: Tensor,
    batch: dict,
    step_s: float = 0.5,
    ego: EgoShape | None = None,
    pdms=None,
    ego_heading: str = "anchor",
    exclude_gt_collisions: bool = True,
) -> dict[str, Tensor]:
    """``{name: (B,)}`` float64 scores of ``plan`` ``(B, F, 3)`` against the batch's ground truth.

    L2 (m) per protocol and horizon, ``collision_any_3s`` (0/1) when the batch has agents, and
    ``pdms_local`` (NaN for scenes it cannot score) when ``pdms`` (a ``PDMSLocal``) is given and the
    batch has map, agents and velocity. The ego box is the batch's per-sample ``ego_shape`` ``(B, 3)``
    when it has one, else ``ego`` (default :class:`EgoShape`: the ST-P3 size, centred); collisions
    count as the report's :class:`~drivelaw.metrics.planning.collision.CollisionRate` counts them
    (``ego_heading``, ``exclude_gt_collisions``).
    """
    target = batch["trajectory"].float()
    plan = plan.float()
    indices = horizon_indices(HORIZONS_S, step_s, plan.shape[1])
    per_step = l2_per_step(plan, target)  # (B, F)
    out: dict[str, Tensor] = {}
    for protocol, reduce in (("uniad", uniad_reduce), ("stp3", stp3_reduce)):
        values = reduce(per_step, indices)  # (B, H)
        for column, horizon in enumerate(HORIZONS_S):
            out[f"l2_{protocol}_{horizon_name(horizon)}"] = values[:, column]
    if "agents" in batch:
        ego_shape = batch.get("ego_shape", ego or EgoShape())  # (B, 3) per-sample boxes, else one box
        agents = batch["agents"].to(plan.device)
        hits = counted_collisions(plan, agents, ego_shape, target, ego_heading, exclude_gt_collisions)  # (B, F)
        out["collision_any_3s"] = any_reduce(hits, indices)[:, -1]
    if pdms is not None and all(name in batch for name in ("agents", "map", "velocity")):
        scores = pdms.per_scene(plan, target, batch["agents"], batch["map"], batch["velocity"], batch.get("ego_shape"))
        out["pdms_local"] = scores["score"].to(plan.device)
    return {name: value.double() for name, value in out.items()}


class PairedDifference(Metric):
    """Mean and standard error of per-sample differences, per named quantity (NaNs skipped).

    ``update({name: (B,) differences})``; ``compute()`` -> ``{name: {"mean", "se", "n"}}``. The
    states are sums (of d, d^2 and counts), so the result is that of all ranks' samples.
    """

    is_differentiable = False
    full_state_update = False

    def __init__(self, names: Sequence[str], **kwargs) -> None:
        super().__init__(**kwargs)
        self.names = list(names)
        for name in self.names:
            for stat in ("sum", "squares", "count"):
                self.add_state(f"{name}__{stat}", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, differences: dict[str, Tensor]) -> None:
        for name, values in differences.items():
            if name not in self.names:
                continue
            values = values.double()
            values = values[~torch.isnan(values)]
            getattr(self, f"{name}__sum").add_(values.sum())
            getattr(self, f"{name}__squares").add_(values.pow(2).sum())
            getattr(self, f"{name}__count").add_(float(values.numel()))

    def compute(self) -> dict[str, dict[str, float]]:
        out = {}
        for name in self.names:
            n = float(getattr(self, f"{name}__count"))
            if n == 0:
                continue
            mean = float(getattr(self, f"{name}__sum")) / n
            variance = max(0.0, float(getattr(self, f"{name}__squares")) / n - mean * mean) * n / max(n - 1.0, 1.0)
            out[name] = {"mean": mean, "se": math.sqrt(variance / n), "n": int(n)}
        return out
