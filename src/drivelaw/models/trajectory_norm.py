"""Per-pose, per-dimension standardization of planning trajectories.

The planner denoises trajectories in a normalized space: ``(trajectory - mean) / std`` with one
mean and std per (pose index, dimension), fitted on training trajectories ``(N, H, 3)`` (x, y in
metres, heading in radians, anchor ego frame). Far poses spread over tens of metres while the first
pose moves a few metres, so a per-index scale keeps every token near unit variance, which matches
the unit-variance noise of flow matching.

The statistics are registered buffers, so they travel in checkpoints with the model that uses them.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch
from torch import Tensor, nn

# Default std floor: 1 mm / 1 mrad. A dimension that barely varies in the training data (heading on
# a dataset of straight drives, y of the first pose) would otherwise blow noise up by 1/std.
MIN_STD = 1e-3


class TrajectoryNormalizer(nn.Module):
    """``normalize(traj) = (traj - mean) / std`` with ``mean``, ``std`` of shape ``(horizon, pose_dim)``.

    Args:
        horizon: poses per trajectory (8 at 0.5 s for NAVSIM).
        pose_dim: numbers per pose (x, y, heading).
        min_std: floor on each fitted std (default :data:`MIN_STD` = 1e-3, i.e. 1 mm / 1 mrad),
            so near-constant dimensions do not make ``normalize`` explode.
    """

    def __init__(self, horizon: int = 8, pose_dim: int = 3, min_std: float = MIN_STD):
        super().__init__()
        self.horizon = horizon
        self.pose_dim = pose_dim
        self.min_std = min_std
        self.register_buffer("mean", torch.zeros(horizon, pose_dim))
        self.register_buffer("std", torch.ones(horizon, pose_dim))
        self.register_buffer("fitted", torch.tensor(False))

    def _as_trajectories(self, batch: Tensor | Mapping) -> Tensor:
        trajectories = batch["trajectory"] if isinstance(batch, Mapping) else batch
        trajectories = torch.as_tensor(trajectories)
        if trajectories.shape[-2:] != (self.horizon, self.pose_dim):
            raise ValueError(
                f"trajectories of shape {tuple(trajectories.shape)}; expected (N, {self.horizon}, {self.pose_dim})"
            )
        return trajectories.reshape(-1, self.horizon, self.pose_dim)

    @torch.no_grad()
    def fit(self, trajectories: Tensor | Iterable[Tensor | Mapping]) -> TrajectoryNormalizer:
        """Fit mean and (population) std from ``(N, H, 3)`` trajectories or an iterable of batches.

        Batches may be tensors ``(B, H, 3)`` or dicts with a ``"trajectory"`` entry (planning
        batches). Sums are accumulated in float64 so that streaming many batches stays exact.
        """
        batches = [trajectories] if isinstance(trajectories, Tensor) else trajectories
        count = 0
        total = torch.zeros(self.horizon, self.pose_dim, dtype=torch.float64)
        total_sq = torch.zeros_like(total)
        for batch in batches:
            values = self._as_trajectories(batch).detach().to("cpu", torch.float64)  # (B, H, 3)
            count += values.shape[0]
            total += values.sum(0)
            total_sq += values.pow(2).sum(0)
        if count == 0:
            raise ValueError("TrajectoryNormalizer.fit got no trajectories")
        mean = total / count  # (H, 3)
        std = (total_sq / count - mean.pow(2)).clamp_min(0).sqrt().clamp_min(self.min_std)  # (H, 3)
        self.mean.copy_(mean.to(self.mean.dtype))
        self.std.copy_(std.to(self.std.dtype))
        self.fitted.fill_(True)
        return self

    def _check_fitted(self) -> None:
        if not bool(self.fitted):
            raise RuntimeError(
                "TrajectoryNormalizer is not fitted: call fit(training_trajectories) first, "
                "or load a state_dict that holds its mean/std/fitted buffers"
            )

    def normalize(self, trajectory: Tensor) -> Tensor:
        """``(..., H, 3)`` metres/radians -> normalized."""
        self._check_fitted()
        return (trajectory - self.mean.to(trajectory.dtype)) / self.std.to(trajectory.dtype)

    def denormalize(self, normalized: Tensor) -> Tensor:
        """``(..., H, 3)`` normalized -> metres/radians."""
        self._check_fitted()
        return normalized * self.std.to(normalized.dtype) + self.mean.to(normalized.dtype)

    def extra_repr(self) -> str:
        return f"horizon={self.horizon}, pose_dim={self.pose_dim}, min_std={self.min_std}, fitted={bool(self.fitted)}"
