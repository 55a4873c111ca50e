"""The comfort sub-score: 1 if every kinematic quantity of the plan stays within NAVSIM v1's bounds.

Bounds (NAVSIM v1 / nuPlan ``ego_is_comfortable``): longitudinal acceleration in [-4.05, 2.40]
m/s^2, |lateral acceleration| <= 4.89 m/s^2, |yaw rate| <= 0.95 rad/s, |yaw acceleration| <= 1.93
rad/s^2, |longitudinal jerk| <= 4.13 m/s^3, |jerk vector| <= 8.37 m/s^3. They are checked at every
time of the series of :func:`~drivelaw.metrics.planning.kinematics.kinematics` (anchor plus the
planned poses, finite differences of 2 Hz poses), not on NAVSIM's filtered 10 Hz rollout.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class ComfortBounds:
    """Comfort limits; defaults are NAVSIM v1's."""

    min_lon_acceleration: float = -4.05
    """m/s^2 (braking)."""
    max_lon_acceleration: float = 2.40
    """m/s^2."""
    max_abs_lat_acceleration: float = 4.89
    """m/s^2."""
    max_abs_yaw_rate: float = 0.95
    """rad/s."""
    max_abs_yaw_acceleration: float = 1.93
    """rad/s^2."""
    max_abs_lon_jerk: float = 4.13
    """m/s^3."""
    max_abs_jerk: float = 8.37
    """m/s^3 (magnitude of the jerk vector)."""


def comfort_checks(kinematics: dict[str, Tensor], bounds: ComfortBounds) -> dict[str, Tensor]:
    """Per quantity, whether it stays within bounds over the whole series: ``{name: (B,) bool}``."""
    lon = kinematics["lon_acceleration"]
    checks = {
        "lon_acceleration": (lon >= bounds.min_lon_acceleration) & (lon <= bounds.max_lon_acceleration),
        "lat_acceleration": kinematics["lat_acceleration"].abs() <= bounds.max_abs_lat_acceleration,
        "yaw_rate": kinematics["yaw_rate"].abs() <= bounds.max_abs_yaw_rate,
        "yaw_acceleration": kinematics["yaw_acceleration"].abs() <= bounds.max_abs_yaw_acceleration,
        "lon_jerk": kinematics["lon_jerk"].abs() <= bounds.max_abs_lon_jerk,
        "jerk": kinematics["jerk"] <= bounds.max_abs_jerk,
    }
    return {name: ok.all(dim=1) for name, ok in checks.items()}


def comfort_score(kinematics: dict[str, Tensor], bounds: ComfortBounds) -> Tensor:
    """``(B,)`` float: 1 if all quantities are within bounds, else 0."""
    checks = torch.stack(list(comfort_checks(kinematics, bounds).values()), dim=0)
    return checks.all(dim=0).double()
