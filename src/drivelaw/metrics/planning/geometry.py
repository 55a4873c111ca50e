"""Oriented boxes in the plane and their overlap test (separating axis theorem), in torch.

A box is ``(..., 5)``: x, y (centre, m), heading (rad), length (along the heading, m), width (m).
All functions broadcast over the leading dimensions, so every ego box of a batch of trajectories is
tested against every agent box of its scene in one call.

The ego footprint is an :class:`~drivelaw.data.schema.EgoShape` (one box for the whole batch) or a
per-sample ``(B, 3)`` tensor of length, width, pose to centre (m): the planning batch's
``ego_shape``, each clip's own (:data:`EgoLike`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from drivelaw.data.schema import AGENT, EgoShape

EgoLike = EgoShape | Tensor
"""One :class:`EgoShape` for every sample, or a ``(B, 3)`` tensor (length, width, pose_to_center; m)."""


def box_corners(boxes: Tensor) -> Tensor:
    """Corners ``(..., 4, 2)`` of boxes ``(..., 5)``, counter-clockwise from front-left."""
    x, y, heading, length, width = boxes.unbind(-1)
    cos, sin = torch.cos(heading), torch.sin(heading)
    signs = boxes.new_tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (4, 2) along, across
    along = signs[:, 0] * (length / 2)[..., None]  # (..., 4)
    across = signs[:, 1] * (width / 2)[..., None]
    corner_x = x[..., None] + along * cos[..., None] - across * sin[..., None]
    corner_y = y[..., None] + along * sin[..., None] + across * cos[..., None]
    return torch.stack([corner_x, corner_y], dim=-1)


def boxes_overlap(first: Tensor, second: Tensor) -> Tensor:
    """Whether boxes ``(..., 5)`` overlap with positive area (broadcast); touching is not overlap.

    Separating axis theorem for rectangles: they are disjoint iff, on one of the four edge normals,
    the distance of the centres exceeds the sum of the half-extents.
    """
    first, second = torch.broadcast_tensors(first, second)
    delta = second[..., :2] - first[..., :2]  # (..., 2)

    def frame(boxes: Tensor) -> tuple[Tensor, Tensor]:
        heading = boxes[..., 2]
        along = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)
        across = torch.stack([-torch.sin(heading), torch.cos(heading)], dim=-1)
        return along, across

    first_axes, second_axes = frame(first), frame(second)
    separated = torch.zeros(delta.shape[:-1], dtype=torch.bool, device=delta.device)
    for axis in (*first_axes, *second_axes):
        reach = torch.zeros_like(separated, dtype=delta.dtype)
        for boxes, (along, across) in ((first, first_axes), (second, second_axes)):
            reach = reach + boxes[..., 3] / 2 * (along * axis).sum(-1).abs() + boxes[..., 4] / 2 * (across * axis).sum(-1).abs()
        separated |= (delta * axis).sum(-1).abs() >= reach - 1e-9
    return ~separated


def ego_shape_rows(ego: EgoLike, poses: Tensor) -> Tensor:
    """``ego`` as a tensor that broadcasts against poses ``(B, ..., 3)``: ``(3,)`` for an
    :class:`EgoShape`, ``(B, 1, ..., 1, 3)`` for a per-sample ``(B, 3)`` tensor (row ``b`` is sample ``b``'s box)."""
    if isinstance(ego, EgoShape):
        return poses.new_tensor([ego.length, ego.width, ego.pose_to_center])
    shape = ego.to(device=poses.device, dtype=poses.dtype)
    if shape.ndim == 1 and shape.shape[0] == 3:
        return shape
    if shape.ndim != 2 or shape.shape[1] != 3 or poses.ndim < 2 or shape.shape[0] != poses.shape[0]:
        raise ValueError(
            f"ego shapes must be one (3,) box or (B, 3) = ({poses.shape[0]}, 3) per-sample boxes (length, width, "
            f"pose_to_center) for poses {tuple(poses.shape)}; got {tuple(shape.shape)}"
        )
    return shape.view(shape.shape[0], *[1] * (poses.ndim - 2), 3)


def ego_boxes(poses: Tensor, ego: EgoLike) -> Tensor:
    """Ego boxes ``(..., 5)`` at poses ``(..., 3)`` (x, y, heading); ``ego`` as in :func:`ego_shape_rows`."""
    x, y, heading = poses.unbind(-1)
    length, width, pose_to_center = ego_shape_rows(ego, poses).unbind(-1)
    x = x + pose_to_center * torch.cos(heading)
    y = y + pose_to_center * torch.sin(heading)
    return torch.stack([x, y, heading, length.expand_as(x), width.expand_as(x)], dim=-1)


def agent_boxes(agents: Tensor) -> tuple[Tensor, Tensor]:
    """Boxes ``(..., A, 5)`` and validity ``(..., A)`` of agent rows ``(..., A, 8)`` (schema ``AGENT`` layout)."""
    columns = [AGENT["x"], AGENT["y"], AGENT["yaw"], AGENT["length"], AGENT["width"]]
    return agents[..., columns], agents[..., AGENT["valid"]] > 0.5


EGO_HEADINGS = ("plan", "anchor")
"""How the ego box is oriented at each planned pose: ``"plan"``, by the planned heading; ``"anchor"``,
kept at the anchor's heading (0 in the anchor frame): ST-P3 / UniAD / VAD's ``evaluate_single_coll``
only translates one fixed footprint to each planned (x, y)."""


def collisions_per_step(trajectory: Tensor, agents: Tensor, ego: EgoLike, ego_heading: str = "plan") -> Tensor:
    """Whether the ego box at each planned pose overlaps a valid GT agent box at that time.

    Args:
        trajectory: planned poses ``(B, F, 3)``, anchor ego frame, at the future pose times.
        agents: ``(B, 1 + F, A, 8)``: agents at the anchor and at each future pose time.
        ego: one :class:`EgoShape` or per-sample ``(B, 3)`` boxes (:func:`ego_shape_rows`).
        ego_heading: one of :data:`EGO_HEADINGS`.

    Returns:
        ``(B, F)`` bool.
    """
    check_agents(trajectory, agents)
    if ego_heading not in EGO_HEADINGS:
        raise ValueError(f"ego_heading must be one of {EGO_HEADINGS}, got {ego_heading!r}")
    if ego_heading == "anchor":
        trajectory = torch.cat([trajectory[..., :2], torch.zeros_like(trajectory[..., 2:])], dim=-1)
    boxes, valid = agent_boxes(agents[:, 1:].to(trajectory.dtype))  # (B, F, A, 5), (B, F, A)
    overlap = boxes_overlap(ego_boxes(trajectory, ego)[:, :, None], boxes)  # (B, F, A)
    return (overlap & valid).any(dim=-1)


def check_finite_poses(poses: Tensor, name: str = "trajectory") -> None:
    """Refuse NaN / inf poses ``(B, F, 3)``: a NaN box "overlaps" everything and a NaN L2 spoils the mean."""
    bad = ~torch.isfinite(poses).flatten(1).all(dim=1)  # (B,)
    if bool(bad.any()):
        raise ValueError(
            f"{name}: {int(bad.sum())} of {poses.shape[0]} trajectories hold NaN or inf (first: sample "
            f"{int(bad.nonzero()[0])}); the planner diverged or its output was not decoded: fix the plans before scoring"
        )


def check_agents(trajectory: Tensor, agents: Tensor) -> None:
    if trajectory.ndim != 3 or trajectory.shape[-1] != 3:
        raise ValueError(f"trajectory must be (B, F, 3) x, y, heading; got {tuple(trajectory.shape)}")
    check_finite_poses(trajectory)
    batch, steps = trajectory.shape[:2]
    if agents.ndim != 4 or agents.shape[0] != batch or agents.shape[1] != steps + 1 or agents.shape[3] != 8:
        raise ValueError(
            f"agents must be (B, 1 + F, A, 8) = ({batch}, {steps + 1}, A, 8) for a ({batch}, {steps}, 3) "
            f"trajectory; got {tuple(agents.shape)}"
        )
