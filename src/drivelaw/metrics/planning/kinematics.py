"""Ego kinematics of a planned trajectory by finite differences of its poses.

The series starts at the anchor: pose (0, 0, 0) at t = 0 (the anchor ego frame) with the measured
current velocity, followed by the ``F`` planned poses every ``step_s`` seconds. Derivatives are
``numpy.gradient``-style: central differences inside, one-sided at both ends; the velocity at
t = 0 is the measured one rather than a difference. Headings are unwrapped first. Everything is in
the anchor ego frame; longitudinal/lateral components use the heading at each time.

With 2 Hz poses these are coarse estimates (NAVSIM differentiates a 10 Hz simulated rollout with a
Savitzky-Golay filter): a constant-velocity or constant-acceleration plan is differentiated
exactly inside the series, jerk is the least reliable quantity.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def gradient(series: Tensor, step_s: float) -> Tensor:
    """Time derivative along dim 1 of ``(B, N, ...)``, ``N >= 2``: central inside, one-sided at the ends."""
    out = torch.empty_like(series)
    out[:, 1:-1] = (series[:, 2:] - series[:, :-2]) / (2 * step_s)
    out[:, 0] = (series[:, 1] - series[:, 0]) / step_s
    out[:, -1] = (series[:, -1] - series[:, -2]) / step_s
    return out


def wrap_angle(angle: Tensor) -> Tensor:
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def kinematics(trajectory: Tensor, velocity: Tensor, step_s: float) -> dict[str, Tensor]:
    """Kinematic series at t = 0, step_s, ..., F * step_s (``F + 1`` values per scene).

    Args:
        trajectory: planned poses ``(B, F, 3)`` x, y (m), heading (rad), anchor ego frame.
        velocity: measured ego velocity at the anchor ``(B, 2)`` vx, vy (m/s, ego frame).

    Returns:
        ``position (B, F+1, 2)`` m, ``heading (B, F+1)`` rad (unwrapped), ``velocity (B, F+1, 2)`` m/s,
        ``acceleration (B, F+1, 2)`` m/s^2, ``lon_acceleration``, ``lat_acceleration`` ``(B, F+1)``
        m/s^2, ``yaw_rate`` rad/s, ``yaw_acceleration`` rad/s^2, ``lon_jerk`` m/s^3 and
        ``jerk`` (magnitude of the jerk vector) m/s^3.
    """
    trajectory, velocity = trajectory.double(), velocity.double()
    batch = trajectory.shape[0]
    origin = trajectory.new_zeros(batch, 1, 3)
    poses = torch.cat([origin, trajectory], dim=1)  # (B, F+1, 3)
    heading_steps = wrap_angle(poses[:, 1:, 2] - poses[:, :-1, 2])
    heading = torch.cat([poses[:, :1, 2], poses[:, :1, 2] + heading_steps.cumsum(dim=1)], dim=1)  # (B, F+1)
    position = poses[..., :2]
    speed = gradient(position, step_s)
    speed[:, 0] = velocity
    acceleration = gradient(speed, step_s)  # (B, F+1, 2)
    along = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)
    across = torch.stack([-torch.sin(heading), torch.cos(heading)], dim=-1)
    lon_acceleration = (acceleration * along).sum(-1)
    yaw_rate = gradient(heading, step_s)
    return {
        "position": position,
        "heading": heading,
        "velocity": speed,
        "acceleration": acceleration,
        "lon_acceleration": lon_acceleration,
        "lat_acceleration": (acceleration * across).sum(-1),
        "yaw_rate": yaw_rate,
        "yaw_acceleration": gradient(yaw_rate, step_s),
        "lon_jerk": gradient(lon_acceleration, step_s),
        "jerk": torch.linalg.vector_norm(gradient(acceleration, step_s), dim=-1),
    }
