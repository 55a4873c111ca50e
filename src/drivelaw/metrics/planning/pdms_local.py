"""PDMS-style planning score computed locally ("PDMS-style, local"): NOT the official NAVSIM PDMS.

Per scene, from the planned and GT poses, the GT agents and the map of the planning view::

    pdms_local = NC * DAC * (5 * TTC + 5 * EP + 2 * C) / 12          (NAVSIM v1 weights)

- **NC** (no collision): 0 if the ego box overlaps a valid GT agent box at any planned pose time,
  else 1. Simplified from NAVSIM: every collision counts as at-fault (no exemption when ego is
  stopped or hit from behind) and there is no 0.5 class for static objects.
- **DAC** (drivable-area compliance): 1 if all ego-box corners are inside the drivable-area union at
  every planned pose, else 0 (:mod:`~drivelaw.metrics.planning.map_geometry`).
- **TTC** (time to collision): at each planned pose time the ego box (moving at the plan's
  finite-difference velocity, heading fixed) and the agents (their GT velocity, yaw fixed) are
  projected ``ttc_horizon_s`` (1 s) ahead at ``ttc_step_s`` (0.1 s) steps; 0 if any projection
  overlaps, else 1. Times where the ego is stopped (< ``stopped_speed`` m/s) are skipped, as in NAVSIM.
  NAVSIM v1 (``PDMScorer._calculate_ttc``) instead moves the ego along its heading at its speed by
  0, 0.3, 0.6, 0.9 s on the 10 Hz rollout, takes the agents' own (interpolated GT) boxes at those
  times, and counts only at-fault cases (agent ahead, or ego in an intersection / several lanes and
  the agent not behind) of tracks not already collided with; at 2 Hz the agents' boxes between pose
  times are not known, hence the constant-velocity projection here.
- **C** (comfort): NAVSIM v1 bounds on finite-difference kinematics (:mod:`.comfort`).
- **EP** (ego progress): progress along the route relative to the expert's, in [0, 1]
  (:mod:`~drivelaw.metrics.planning.map_geometry`).

The ego box is each scene's own (the planning batch's ``ego_shape``: NAVSIM's Pacifica at its
rear-axle pose for NAVSIM / nuPlan clips, the ST-P3 / UniAD box ahead of the LiDAR for nuScenes) when given, else
the metric's ``ego_length`` / ``ego_width`` / ``ego_pose_to_center``.

Differences from NAVSIM: the plan's own 2 Hz poses are scored (no LQR tracking, no 10 Hz
simulation), the expert replaces the PDM-Closed proposals as EP reference, and NC / DAC / TTC use
the GT agents at the 2 Hz pose times only (NAVSIM scores against the same logged GT future,
interpolated to 10 Hz, ``MetricCacheProcessor._interpolate_gt_observation``). Official PDMS goes
through ``integrations/navsim.py``. Scenes whose map has no drivable area are skipped (and counted).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torchmetrics import Metric

from drivelaw.data.schema import AGENT
from drivelaw.metrics.planning.comfort import ComfortBounds, comfort_score
from drivelaw.metrics.planning.geometry import (
    EgoLike,
    EgoShape,
    agent_boxes,
    boxes_overlap,
    check_agents,
    collisions_per_step,
    ego_boxes,
)
from drivelaw.metrics.planning.kinematics import kinematics
from drivelaw.metrics.planning.map_geometry import MapGeometry, drivable_area_compliance, ego_progress

PREFIX = "pdms_local"
SUBSCORES = ("nc", "dac", "ttc", "comfort", "ep", "score")


def time_to_collision_score(
    trajectory: Tensor,
    agents: Tensor,
    ego_velocity: Tensor,
    ego: EgoLike,
    horizon_s: float = 1.0,
    step_s: float = 0.1,
    stopped_speed: float = 5e-3,
) -> Tensor:
    """``(B,)`` float: 0 if a constant-velocity projection of ego and agents collides, else 1.

    Args:
        trajectory: planned poses ``(B, F, 3)``; agents ``(B, 1 + F, A, 8)``.
        ego_velocity: ego velocity at each planned pose ``(B, F, 2)``, m/s, anchor frame.
        ego: one :class:`EgoShape` or per-scene ``(B, 3)`` boxes (length, width, pose_to_center; m).
    """
    offsets = torch.arange(1, round(horizon_s / step_s) + 1, dtype=trajectory.dtype, device=trajectory.device) * step_s
    ego_now = ego_boxes(trajectory, ego)  # (B, F, 5)
    ego_future = ego_now[:, :, None].repeat(1, 1, len(offsets), 1)  # (B, F, S, 5)
    ego_future[..., :2] += ego_velocity[:, :, None] * offsets[:, None]
    boxes, valid = agent_boxes(agents[:, 1:].to(trajectory.dtype))  # (B, F, A, 5), (B, F, A)
    agent_velocity = agents[:, 1:, :, [AGENT["vx"], AGENT["vy"]]].to(trajectory.dtype)  # (B, F, A, 2)
    agent_future = boxes[:, :, None].repeat(1, 1, len(offsets), 1, 1)  # (B, F, S, A, 5)
    agent_future[..., :2] += agent_velocity[:, :, None] * offsets[:, None, None]
    overlap = boxes_overlap(ego_future[:, :, :, None], agent_future) & valid[:, :, None]  # (B, F, S, A)
    moving = torch.linalg.vector_norm(ego_velocity, dim=-1) >= stopped_speed  # (B, F)
    collides = overlap.any(dim=(2, 3)) & moving
    return (~collides.any(dim=1)).double()


def pdms_local_per_scene(
    trajectory: Tensor,
    target: Tensor,
    agents: Tensor,
    maps: Sequence[dict | MapGeometry],
    velocity: Tensor,
    step_s: float = 0.5,
    ego: EgoLike | None = None,
    comfort_bounds: ComfortBounds | None = None,
    ttc_horizon_s: float = 1.0,
    ttc_step_s: float = 0.1,
    min_progress_m: float = 5.0,
) -> dict[str, Tensor]:
    """Sub-scores and score per scene: ``{"nc", "dac", "ttc", "comfort", "ep", "score": (B,), "scored": (B,) bool}``.

    Args:
        trajectory: planned poses ``(B, F, 3)``; target: GT poses ``(B, F, 3)`` (anchor ego frame).
        agents: ``(B, 1 + F, A, 8)`` GT agents at the anchor and each future pose time.
        maps: ``B`` planning-view map dicts, or their :class:`MapGeometry` (built once for several
            plans of the same scenes). velocity: ego velocity at the anchor ``(B, 2)``, m/s.

    ``ego`` (one :class:`EgoShape` or per-scene ``(B, 3)`` boxes) defaults to :class:`EgoShape`
    (4.084 x 1.85 m, centred) and ``comfort_bounds`` to NAVSIM v1's.
    Scenes without a drivable area have ``scored = False`` and NaN scores.
    """
    ego = EgoShape() if ego is None else ego
    comfort_bounds = ComfortBounds() if comfort_bounds is None else comfort_bounds
    check_agents(trajectory, agents)
    if len(maps) != trajectory.shape[0] or velocity.shape != (trajectory.shape[0], 2):
        raise ValueError(
            f"need one map and a (B, 2) velocity per scene: B={trajectory.shape[0]}, "
            f"{len(maps)} maps, velocity {tuple(velocity.shape)}"
        )
    trajectory, target = trajectory.detach().double().cpu(), target.detach().double().cpu()
    agents, velocity = agents.detach().double().cpu(), velocity.detach().double().cpu()
    if isinstance(ego, Tensor):
        ego = ego.detach().double().cpu()
    motion = kinematics(trajectory, velocity, step_s)
    nc = (~collisions_per_step(trajectory, agents, ego).any(dim=1)).double()
    ttc = time_to_collision_score(trajectory, agents, motion["velocity"][:, 1:], ego, ttc_horizon_s, ttc_step_s)
    comfort = comfort_score(motion, comfort_bounds)
    dac = torch.full_like(nc, float("nan"))
    ep = torch.full_like(nc, float("nan"))
    for scene, map_data in enumerate(maps):
        geometry = MapGeometry.of(map_data)
        if geometry.drivable is None:
            continue
        scene_ego = ego if isinstance(ego, EgoShape) else ego[scene]  # (3,)
        dac[scene] = drivable_area_compliance(trajectory[scene].numpy(), geometry.drivable, scene_ego)
        ep[scene] = ego_progress(trajectory[scene].numpy(), target[scene].numpy(), geometry.centerlines, min_progress_m)
    score = nc * dac * (5 * ttc + 5 * ep + 2 * comfort) / 12
    scored = ~torch.isnan(score)
    out = {"nc": nc, "dac": dac, "ttc": ttc, "comfort": comfort, "ep": ep, "score": score}
    return {name: torch.where(scored, value, torch.nan) for name, value in out.items()} | {"scored": scored}


class PDMSLocal(Metric):
    """Mean "PDMS-style, local" sub-scores and score; ``compute()`` -> ``{"pdms_local/<name>": scalar}``.

    Not the official NAVSIM PDMS (see the module docstring). ``update(trajectory (B, F, 3),
    target (B, F, 3), agents (B, 1 + F, A, 8), maps: B map dicts or MapGeometry, velocity (B, 2),
    ego_shape (B, 3) | None)``; with a planning-view batch: ``update(pred, batch["trajectory"],
    batch["agents"], batch["map"], batch["velocity"], batch["ego_shape"])``. States: sums per
    sub-score and scene counts (scored, skipped).

    Args:
        step_s: time between poses, seconds (0.5).
        ego_length, ego_width, ego_pose_to_center: ego box, metres, for updates without per-scene
            ``ego_shape`` (centred 4.084 x 1.85 by default; NAVSIM's Pacifica is 5.176 x 2.297 with
            its rear-axle pose 1.461 m behind the centre).
        ttc_horizon_s, ttc_step_s: constant-velocity projection horizon and step, seconds.
        min_progress_m: expert progress below which EP is 1, metres.
    """

    higher_is_better = True
    is_differentiable = False
    full_state_update = False

    def __init__(
        self,
        step_s: float = 0.5,
        ego_length: float = 4.084,
        ego_width: float = 1.85,
        ego_pose_to_center: float = 0.0,
        ttc_horizon_s: float = 1.0,
        ttc_step_s: float = 0.1,
        min_progress_m: float = 5.0,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.step_s, self.ttc_horizon_s, self.ttc_step_s = step_s, ttc_horizon_s, ttc_step_s
        self.min_progress_m = min_progress_m
        self.ego = EgoShape(ego_length, ego_width, ego_pose_to_center)
        self.comfort_bounds = ComfortBounds()
        for name in SUBSCORES:
            self.add_state(f"{name}_sum", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("scored", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("skipped", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def per_scene(
        self, trajectory: Tensor, target: Tensor, agents: Tensor, maps: Sequence[dict | MapGeometry], velocity: Tensor,
        ego_shape: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """The per-scene dict of :func:`pdms_local_per_scene` with this metric's settings; ``ego_shape``
        ``(B, 3)`` gives each scene its own box (``None``: the metric's)."""
        return pdms_local_per_scene(
            trajectory, target, agents, maps, velocity, self.step_s, self.ego if ego_shape is None else ego_shape,
            self.comfort_bounds, self.ttc_horizon_s, self.ttc_step_s, self.min_progress_m,
        )

    def update(
        self, trajectory: Tensor, target: Tensor, agents: Tensor, maps: Sequence[dict | MapGeometry], velocity: Tensor,
        ego_shape: Tensor | None = None,
    ) -> None:
        scores = self.per_scene(trajectory, target, agents, maps, velocity, ego_shape)
        scored = scores["scored"]
        for name in SUBSCORES:
            total = getattr(self, f"{name}_sum")
            total += scores[name][scored].sum().to(total.device)
        self.scored += int(scored.sum())
        self.skipped += int((~scored).sum())

    def compute(self) -> dict[str, Tensor]:
        count = torch.where(self.scored > 0, self.scored, torch.nan)  # no scored scene: NaN, not a score of 0
        out = {f"{PREFIX}/{name}": getattr(self, f"{name}_sum") / count for name in SUBSCORES}
        out[f"{PREFIX}/scenes"] = self.scored.clone()
        out[f"{PREFIX}/skipped_scenes"] = self.skipped.clone()
        return out
