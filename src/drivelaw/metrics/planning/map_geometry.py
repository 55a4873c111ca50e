"""Map-based sub-scores with shapely: drivable-area compliance and ego progress along the route.

Maps are the planning view's dict: ``drivable_area`` and ``lane_centerlines``, lists of ``[N, 2]``
point arrays (x, y metres, anchor ego frame), or that dict as :class:`MapGeometry`, built once
for every plan scored on the scene (a test batch's plan and its feature-reliance variants).

- **DAC**: 1 if all four corners of the ego box lie inside (or on) the union of the drivable-area
  polygons at every planned pose, else 0.
- **EP**: progress of the plan along the route over the expert's (GT) progress, clipped to [0, 1].
  The route is the lane centerline closest to the expert path (mean distance of the anchor and GT
  positions), or, without centerlines, the expert path itself (a polyline from the anchor through
  the GT positions). Progress is the arc length between the projections of the anchor (0, 0) and
  of the final pose; negative progress counts as 0. When the expert progresses less than
  ``min_progress_m`` (5 m, NAVSIM's threshold), EP is 1. A single centerline is used, so a lane
  that ends before the 4 s horizon caps both progresses at its end.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
import torch
from shapely.geometry.base import BaseGeometry

from drivelaw.metrics.planning.geometry import EgoLike, box_corners, ego_boxes


def _points(item) -> np.ndarray:
    array = np.asarray(item, dtype=np.float64)
    if array.ndim != 2 or array.shape[-1] != 2:
        raise ValueError(f"map items must be [N, 2] point arrays, got shape {array.shape}")
    return array


def drivable_union(polygons: Sequence) -> BaseGeometry | None:
    """Union of the drivable-area polygons (invalid rings repaired), or ``None`` when there are none."""
    shapes = [shapely.make_valid(shapely.Polygon(points)) for points in map(_points, polygons) if len(points) >= 3]
    if not shapes:
        return None
    union = shapely.union_all(shapes)
    shapely.prepare(union)
    return union


@dataclass(frozen=True)
class MapGeometry:
    """One scene's map as shapely geometry: the prepared drivable union (``None`` without a
    drivable area) and the lane centerlines as polylines."""

    drivable: BaseGeometry | None
    centerlines: tuple[shapely.LineString, ...]

    @classmethod
    def of(cls, map_data: dict | MapGeometry) -> MapGeometry:
        """The geometry of a planning-view map dict (a :class:`MapGeometry` is returned as it is)."""
        if isinstance(map_data, MapGeometry):
            return map_data
        return cls(drivable_union(map_data.get("drivable_area", [])), _lines(map_data.get("lane_centerlines", [])))


def drivable_area_compliance(trajectory: np.ndarray, drivable: BaseGeometry, ego: EgoLike) -> float:
    """1.0 if every ego-box corner at every pose ``(F, 3)`` is in ``drivable``, else 0.0; ``ego`` is an
    :class:`~drivelaw.data.schema.EgoShape` or this scene's ``(3,)`` length, width, pose_to_center (m)."""
    corners = box_corners(ego_boxes(torch.as_tensor(trajectory, dtype=torch.float64), ego)).numpy()  # (F, 4, 2)
    inside = shapely.intersects_xy(drivable, corners[..., 0].ravel(), corners[..., 1].ravel())
    return float(np.all(inside))


def _polyline(points: np.ndarray) -> shapely.LineString:
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9
    points = points[keep]
    if len(points) == 1:
        points = np.vstack([points, points])
    return shapely.LineString(points)


def _lines(centerlines: Sequence) -> tuple[shapely.LineString, ...]:
    """Centerlines (``[N, 2]`` point arrays or polylines already) as polylines; those of one point dropped."""
    if all(isinstance(item, shapely.LineString) for item in centerlines):
        return tuple(centerlines)
    return tuple(_polyline(points) for points in map(_points, centerlines) if len(points) >= 2)


def route_line(centerlines: Sequence, expert_positions: np.ndarray) -> tuple[shapely.LineString, str]:
    """The route polyline and its kind (``"centerline"`` or ``"expert path"``); ``centerlines`` are
    ``[N, 2]`` point arrays or :attr:`MapGeometry.centerlines`."""
    lines = _lines(centerlines)
    if not lines:
        return _polyline(expert_positions), "expert path"
    points = shapely.points(expert_positions)
    distances = shapely.distance(np.asarray(lines, dtype=object)[:, None], points[None, :]).mean(axis=1)
    return lines[int(np.argmin(distances))], "centerline"


def progress(line: shapely.LineString, final_position: np.ndarray) -> float:
    """Arc length (m) from the projection of the anchor (0, 0) to that of ``final_position``; >= 0."""
    start, end = shapely.line_locate_point(line, shapely.points([[0.0, 0.0], final_position]))
    return max(0.0, float(end - start))


def ego_progress(
    trajectory: np.ndarray, target: np.ndarray, centerlines: Sequence, min_progress_m: float = 5.0
) -> float:
    """EP in [0, 1] of planned poses ``(F, 3)`` against GT poses ``(F, 3)`` along ``centerlines``
    (as :func:`route_line` takes them); see the module docstring."""
    expert_positions = np.vstack([np.zeros((1, 2)), np.asarray(target, np.float64)[:, :2]])
    line, _ = route_line(centerlines, expert_positions)
    expert = progress(line, expert_positions[-1])
    if expert < min_progress_m:
        return 1.0
    return float(np.clip(progress(line, np.asarray(trajectory, np.float64)[-1, :2]) / expert, 0.0, 1.0))
