"""Collision rate of the planned ego box against GT agent boxes at 1/2/3 s.

At each future pose time the ego box (each sample's ``ego_shape`` when the batch has one, else the
metric's: default 4.084 m x 1.85 m centred at the planned pose, for batches without shapes) is tested against every valid GT
agent box at that time (exact oriented-rectangle overlap,
:func:`~drivelaw.metrics.planning.geometry.boxes_overlap`). Two choices follow the reference code
of ST-P3 / UniAD / VAD (``PlanningMetric.evaluate_coll`` / ``evaluate_single_coll``) by default:

- ``ego_heading="anchor"``: the ego footprint keeps the anchor's heading and is only translated to
  each planned (x, y), as their code does (``"plan"`` turns it with the planned heading, the
  physically right footprint; numbers then differ from the published ones, most on curves);
- ``exclude_gt_collisions=True``: a step at which the *ground-truth* ego box already overlaps an
  agent (annotation noise, the agent's box reaching into the ego's) does not count, whatever the
  plan does (their ``m2 = ~gt_box_coll`` mask); the rate still divides by all scenes.

The per-step 0/1 series is reduced per protocol (:mod:`~drivelaw.metrics.planning.protocols`):

- ``collision_stp3_{t}``: fraction of steps up to t in collision (ST-P3/VAD),
- ``collision_uniad_{t}``: collision at step t (UniAD),
- ``collision_any_{t}``: collision at any step up to t.

Outputs are fractions of scenes in [0, 1] (the paper's tables print percent: multiply by 100). Boxes
replace the BEV occupancy grids (0.5 m cells) of ST-P3's code, so values differ slightly from it;
their footprint's 0.5 m shift ahead of the LiDAR is in the nuScenes clips' ``ego_shape``
(:func:`~drivelaw.data.schema.nuscenes_ego`).
Without scenes, ``compute()`` gives NaN rates, not 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torchmetrics import Metric

from drivelaw.metrics.planning.geometry import EGO_HEADINGS, EgoLike, EgoShape, collisions_per_step
from drivelaw.metrics.planning.protocols import (
    HORIZONS_S,
    any_reduce,
    horizon_indices,
    horizon_name,
    stp3_reduce,
    uniad_reduce,
)

PROTOCOLS = {"stp3": stp3_reduce, "uniad": uniad_reduce, "any": any_reduce}


def counted_collisions(
    trajectory: Tensor,
    agents: Tensor,
    ego: EgoLike,
    target: Tensor | None,
    ego_heading: str = "anchor",
    exclude_gt_collisions: bool = True,
) -> Tensor:
    """The collisions ``(B, F)`` bool that count: the plan's ego box (``trajectory (B, F, 3)``) overlaps
    an agent, at a step where the GT ego box (``target (B, F, 3)``) does not when ``exclude_gt_collisions``."""
    per_step = collisions_per_step(trajectory.double(), agents, ego, ego_heading)  # (B, F)
    if exclude_gt_collisions:
        if target is None or target.shape != trajectory.shape:
            raise ValueError(
                f"CollisionRate(exclude_gt_collisions=True) needs the GT poses as target {tuple(trajectory.shape)}, "
                f"got {None if target is None else tuple(target.shape)}: call update(plan, agents, ego_shape, "
                "target) or set exclude_gt_collisions=False"
            )
        per_step &= ~collisions_per_step(target.double(), agents, ego, ego_heading)
    return per_step


class CollisionRate(Metric):
    """Collision rates at the horizons; ``compute()`` -> ``{name: scalar tensor}``.

    Args:
        horizons_s: horizons in seconds (1, 2, 3).
        step_s: time between poses, seconds (0.5).
        ego_length, ego_width: ego box, metres, for updates without per-sample shapes.
        ego_pose_to_center: pose to box centre along the heading, metres (0: centred).
        ego_heading: ``"anchor"`` (the reference code's fixed footprint) or ``"plan"`` (turned by
            the planned heading); see the module docstring.
        exclude_gt_collisions: do not count the steps at which the GT ego box collides.

    ``update(trajectory (B, F, 3), agents (B, 1 + F, A, 8), ego_shape (B, 3) | None, target (B, F, 3))``
    with agents and ego shapes as in the planning view (``ego_shape=None``: the box of the arguments
    above) and ``target`` the GT poses, needed when ``exclude_gt_collisions``.
    """

    higher_is_better = False
    is_differentiable = False
    full_state_update = False

    def __init__(
        self,
        horizons_s: Sequence[float] = HORIZONS_S,
        step_s: float = 0.5,
        ego_length: float = 4.084,
        ego_width: float = 1.85,
        ego_pose_to_center: float = 0.0,
        ego_heading: str = "anchor",
        exclude_gt_collisions: bool = True,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        if ego_heading not in EGO_HEADINGS:
            raise ValueError(f"CollisionRate ego_heading must be one of {EGO_HEADINGS}, got {ego_heading!r}")
        self.horizons_s, self.step_s = tuple(horizons_s), step_s
        self.ego = EgoShape(ego_length, ego_width, ego_pose_to_center)
        self.ego_heading, self.exclude_gt_collisions = ego_heading, exclude_gt_collisions
        for protocol in PROTOCOLS:
            self.add_state(f"{protocol}_sum", torch.zeros(len(self.horizons_s), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(
        self, trajectory: Tensor, agents: Tensor, ego_shape: Tensor | None = None, target: Tensor | None = None
    ) -> None:
        ego = self.ego if ego_shape is None else ego_shape
        per_step = counted_collisions(trajectory, agents, ego, target, self.ego_heading, self.exclude_gt_collisions).double()
        indices = horizon_indices(self.horizons_s, self.step_s, per_step.shape[1])
        for protocol, reduce in PROTOCOLS.items():
            total = getattr(self, f"{protocol}_sum")
            total += reduce(per_step, indices).sum(dim=0)
        self.count += per_step.shape[0]

    def compute(self) -> dict[str, Tensor]:
        out = {}
        count = torch.where(self.count > 0, self.count, torch.nan)  # no scenes: NaN, not a rate of 0
        for protocol in PROTOCOLS:
            rates = getattr(self, f"{protocol}_sum") / count
            for horizon, value in zip(self.horizons_s, rates):
                out[f"collision_{protocol}_{horizon_name(horizon)}"] = value
            out[f"collision_{protocol}_avg"] = rates.mean()
        return out
