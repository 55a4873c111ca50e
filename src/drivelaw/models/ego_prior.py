"""A plan from ego status alone, for the Action DiT to refine with what the scene shows.

On the synthetic world the Action DiT, fed raw ego status beside the scene features, plans worse
from ego status than NAVSIM's Ego Status MLP with standardized inputs and a kinematic plan to
correct (docs/tiny_chain.md, section 2: 1.38 m against 1.20 m at 3 s). :class:`EgoPrior` is
that ego pathway as a module: the kinematic plan (present velocity, a present braking kept until
standstill) plus an :class:`~drivelaw.models.baselines.EgoStatusMLP` correction read from
standardized velocity and acceleration. ``ChainedPlanner(ego_prior=True)`` trains it with its own
L1 loss beside the flow, and the flow learns only what is left, ``trajectory - prior`` (the prior
detached), so whatever the flow adds comes from the features or from ego status beyond the MLP.

Trajectories are ``(B, H, 3)``: x, y (m), heading (rad) at ``dt`` second steps in the anchor ego
frame (x forward, y left). Ego status is ``(B, 8)``: velocity (2, m/s), acceleration (2, m/s^2),
command one-hot (4).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from drivelaw.models.baselines import EgoStatusMLP

KINEMATIC = 4
"""Leading ego-status entries that are standardized: velocity (2) and acceleration (2); the command one-hot is kept."""
POSE_STEP_S = 0.5
"""Seconds between planned poses (the 2 Hz planning view), the priors' default ``dt``."""
MIN_STD = 1e-3
"""Floor on each ego-status std (m/s, m/s^2): a dataset that never turns would otherwise divide by 0."""


def kinematic_plan(ego_status: Tensor, horizon: int, dt: float) -> Tensor:
    """Poses ``(B, H, 3)`` at the present velocity, heading 0, with a negative acceleration along it
    (braking) kept until the ego stands; a positive one is ignored (cruise speeds cap it)."""
    times = dt * torch.arange(1, horizon + 1, device=ego_status.device, dtype=ego_status.dtype)[None]  # (1, H)
    velocity, accel = ego_status[:, :2], ego_status[:, 2:4]
    speed = velocity.norm(dim=-1, keepdim=True)  # (B, 1)
    direction = velocity / speed.clamp_min(1e-3)  # (B, 2)
    brake = (accel * direction).sum(-1, keepdim=True).clamp(max=0.0)  # (B, 1), <= 0
    stop_s = torch.where(brake < 0, speed / (-brake).clamp_min(1e-3), torch.full_like(speed, float("inf")))
    until = torch.minimum(times, stop_s)  # (B, H)
    distance = speed * until + 0.5 * brake * until**2
    xy = direction[:, None, :] * distance[..., None]  # (B, H, 2)
    return torch.cat([xy, torch.zeros_like(xy[..., :1])], dim=-1)


class KinematicPrior(nn.Module):
    """``forward(ego_status (B, 8)) -> (B, H, 3)``: :func:`kinematic_plan` alone, with nothing learned.

    ``ChainedPlanner(kinematic_residual=True)`` plans ``trajectory - kinematic_plan``: the flow
    learns everything beyond the present velocity and braking, from the features and ego status as
    before, and the near poses, which the kinematic plan nearly fixes, are standardized by the
    residual's small spread, so an error of the flow moves them little (the first pose's error is
    what broke the comfort bound on the synthetic world: docs/tiny_chain.md, section 0).
    """

    def __init__(self, horizon: int = 8, dt: float = POSE_STEP_S):
        super().__init__()
        self.horizon, self.dt = horizon, dt

    def kinematic(self, ego_status: Tensor) -> Tensor:
        """:func:`kinematic_plan` ``(B, H, 3)`` at this prior's horizon and ``dt``."""
        return kinematic_plan(ego_status, self.horizon, self.dt)

    def forward(self, ego_status: Tensor) -> Tensor:
        return self.kinematic(ego_status)

    def extra_repr(self) -> str:
        return f"horizon={self.horizon}, dt={self.dt}"


class EgoPrior(nn.Module):
    """``forward(ego_status (B, 8)) -> (B, H, 3)``: :func:`kinematic_plan` plus an Ego Status MLP's
    correction from standardized velocity and acceleration.

    The standardization's moments are buffers fitted from training ego status (:meth:`fit`), so they
    travel in checkpoints. Args as :class:`~drivelaw.models.baselines.EgoStatusMLP`; ``dt`` is the
    time between poses (s).
    """

    def __init__(self, horizon: int = 8, pose_dim: int = 3, dt: float = POSE_STEP_S, hidden_dim: int = 512, layers: int = 3):
        super().__init__()
        self.horizon, self.pose_dim, self.dt = horizon, pose_dim, dt
        self.mlp = EgoStatusMLP(hidden_dim=hidden_dim, layers=layers, horizon=horizon, pose_dim=pose_dim)
        self.register_buffer("ego_mean", torch.zeros(KINEMATIC))
        self.register_buffer("ego_std", torch.ones(KINEMATIC))
        self.register_buffer("fitted", torch.tensor(False))

    @torch.no_grad()
    def fit(self, ego_status: Tensor) -> EgoPrior:
        """Fit the moments of velocity and acceleration from training ego status ``(N, 8)``."""
        values = torch.as_tensor(ego_status).detach().to("cpu", torch.float64)[:, :KINEMATIC]
        if values.ndim != 2 or len(values) == 0:
            raise ValueError(f"EgoPrior.fit needs ego status (N >= 1, 8); got shape {tuple(ego_status.shape)}")
        self.ego_mean.copy_(values.mean(0).to(self.ego_mean))
        self.ego_std.copy_(values.std(0, correction=0).clamp_min(MIN_STD).to(self.ego_std))
        self.fitted.fill_(True)
        return self

    def standardize(self, ego_status: Tensor) -> Tensor:
        """``(B, 8)`` with velocity and acceleration standardized by the fitted moments."""
        if not bool(self.fitted):
            raise RuntimeError("EgoPrior is not fitted: call fit(training_ego_status) first, or load a state_dict with its moments")
        kinematic = (ego_status[:, :KINEMATIC] - self.ego_mean.to(ego_status)) / self.ego_std.to(ego_status)
        return torch.cat([kinematic, ego_status[:, KINEMATIC:]], dim=-1)

    def kinematic(self, ego_status: Tensor) -> Tensor:
        """The prior's fixed part ``(B, H, 3)``: :func:`kinematic_plan` at this prior's horizon and ``dt``."""
        return kinematic_plan(ego_status, self.horizon, self.dt)

    def forward(self, ego_status: Tensor) -> Tensor:
        """The prior's plan ``(B, H, 3)`` (m, rad)."""
        return self.kinematic(ego_status) + self.mlp(self.standardize(ego_status))

    def plan(self, batch: Mapping) -> Tensor:
        """The baselines' call convention: the plan ``(B, H, 3)`` of a planning batch's ``ego_status``."""
        return self(batch["ego_status"].float())

    def loss(self, batch: Mapping) -> Tensor:
        """L1 between the prior's plan and the batch's ``trajectory`` (NAVSIM's Ego Status MLP loss)."""
        plan = self.plan(batch)
        return F.l1_loss(plan, batch["trajectory"].to(plan.dtype))

    def extra_repr(self) -> str:
        return f"horizon={self.horizon}, dt={self.dt}, fitted={bool(self.fitted)}"
