"""Perspective renderer of the synthetic world: a pinhole front camera over flat ground (OpenCV).

Drawing order, far to near by construction: sky and grass (precomputed per camera), road
shoulders, road surfaces, lane markings, stop lines, then distance haze and night headlight
light on the ground, then 3D objects (vehicles, the traffic light) sorted far to near, then lamp
glow and rain. Every polygon is clipped in camera space against the near plane and a widened
view frustum before projection, so geometry behind or beside the camera never explodes.

Camera frame: OpenCV convention (x right, y down, z forward), pitched down by ``pitch_rad``.
Frames are RGB uint8 ``(H, W, 3)``. Variants (day / dusk / night) and weather (clear / fog /
rain) change only colours and effects, never geometry.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from drivelaw.data.synth.world import LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW, Road, TrafficLight

VARIANTS = ("day", "dusk", "night")
WEATHERS = ("clear", "fog", "rain")
OBJECT_CLASSES = ("vehicle", "signal", "stop_line")
"""What :meth:`Renderer.render_with_labels` labels: what a planner must see and an empty road lacks."""
LAMP_FOG_REACH = 4.0
"""A lit lamp's fog distance as a multiple of the haze distance (see ``Renderer._lamp_fog``)."""

_SHIFT = 3  # sub-pixel bits for cv2 polygon drawing
_SCALE = float(1 << _SHIFT)
_LABEL_MIN_CHANGE = 12
"""An object changes a pixel it covers by more than this (RGB levels summed; anti-aliased edges
less)."""
_FADE_LEVELS = (1.0, 0.6, 0.3)  # colour weights of faded polygons; below the last: not drawn


# ---------------------------------------------------------------------------------------------
# Parameters and looks
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RenderParams:
    """Camera and drawing tunables (metres, radians unless named otherwise)."""

    hfov_deg: float = 40.0
    """Horizontal field of view; fx = fy = (width / 2) / tan(hfov / 2). Narrower than a real front
    camera's 70 degrees because the world is seen at 128 x 64 pixels (the tiny overlay): at 70
    degrees a red lamp at braking distance (about 30 m) was under one pixel wide and a lead car a
    third of a VAE latent cell, and the tiny chain's planner could not read them; 40 degrees draws
    every object 1.9x as large (docs/tiny_chain.md, section 0)."""
    camera_height_m: float = 1.5
    camera_forward_m: float = 1.0
    """Camera position ahead of the ego reference point (the vehicle centre)."""
    pitch_rad: float = 0.05
    """Downward pitch of the optical axis."""
    near_m: float = 0.3
    far_m: float = 220.0
    """Ground polygons and objects beyond this distance are not drawn (the haze hides them)."""
    frustum_margin: float = 1.5
    """Side clip planes sit at this multiple of the image half-extent."""
    ground_step_m: float = 1.0
    """Spacing of road samples used for drawing (the world samples more finely)."""
    chunk_m: float = 8.0
    """Road strips are drawn as polygons of about this length (culled one by one)."""
    shoulder_m: float = 0.7
    """Concrete shoulder on each side of a road."""
    edge_line_inset_m: float = 0.2
    """Gap between the road edge and the solid edge line."""
    line_width_m: float = 0.15
    dash_m: float = 3.0
    dash_gap_m: float = 6.0
    stop_line_depth_m: float = 0.45
    wheel_height_m: float = 0.25
    """Vehicles are drawn as a dark wheel box, a body box above it and a glass cabin on top."""
    wheel_box_fraction: tuple[float, float] = (0.9, 0.96)
    """Wheel box length and width as fractions of the vehicle's."""
    body_height_m: float = 0.8
    roof_height_m: float = 1.45
    cabin_length_fraction: float = 0.55
    cabin_width_fraction: float = 0.86
    cabin_rear_shift_fraction: float = 0.08
    """The cabin sits this fraction of the length behind the body centre."""
    lamp_height_m: float = 0.6
    lamp_radius_m: float = 0.13
    lamp_inset_m: float = 0.3
    brake_decel: float = 1.0
    """Brake lights glow when a vehicle decelerates harder than this (m/s^2)."""
    pole_height_m: float = 3.0
    pole_width_m: float = 0.15
    housing_size_m: tuple[float, float, float] = (0.3, 0.45, 1.1)
    """Signal housing depth, width, height."""
    signal_lamp_radius_m: float = 0.14
    sky_gamma: float = 0.7
    """Shape of the sky gradient from the horizon (0) to the top row (1): weight = height^gamma."""
    grass_fade_m: float = 60.0
    """Grass turns from its near to its far colour over about this distance."""
    glow_sigma_fraction: float = 0.006
    """Glow blur sigma as a fraction of the image width."""
    glow_scale: float = 2.2
    """Glow disc radius as a multiple of the lamp radius."""
    headlight_range_m: float = 22.0
    headlight_spread_m: float = 4.0
    """Night: lateral width of the ego's headlight beam on the ground."""
    rain_streak_density: float = 0.0016
    """Rain streaks per pixel."""
    rain_alpha: float = 0.35
    rain_streak_length: tuple[float, float] = (0.04, 0.1)
    """Streak length range as a fraction of the image height."""
    rain_slant: tuple[float, float] = (0.15, 0.3)
    """Horizontal over vertical extent of the streaks (one value per frame)."""


@dataclass(frozen=True)
class Look:
    """Colours (RGB 0..255) and effects of one variant x weather."""

    variant: str
    weather: str
    sky_zenith: tuple[int, int, int]
    sky_horizon: tuple[int, int, int]
    grass_near: tuple[int, int, int]
    grass_far: tuple[int, int, int]
    road: tuple[int, int, int]
    shoulder: tuple[int, int, int]
    marking: tuple[int, int, int]
    haze: tuple[int, int, int]
    haze_distance_m: float
    object_gain: float
    """Brightness of vehicle bodies and poles."""
    glow: float
    """Strength of lamp glow (0 = no glow)."""
    headlights: float
    """Ground and object brightness gain of the ego's headlights right in front of it (0 = off)."""
    rain: bool


_BASE_LOOKS = {
    "day": dict(
        sky_zenith=(70, 125, 205), sky_horizon=(180, 205, 232), grass_near=(72, 118, 58),
        grass_far=(105, 140, 90), road=(104, 104, 108), shoulder=(138, 136, 128),
        marking=(235, 235, 230), haze=(180, 205, 232), haze_distance_m=700.0, object_gain=1.0,
        glow=0.35, headlights=0.0,
    ),
    "dusk": dict(
        sky_zenith=(52, 50, 105), sky_horizon=(238, 150, 92), grass_near=(50, 66, 40),
        grass_far=(92, 82, 66), road=(82, 78, 82), shoulder=(118, 108, 100),
        marking=(205, 195, 180), haze=(205, 140, 105), haze_distance_m=450.0, object_gain=0.72,
        glow=0.8, headlights=0.5,
    ),
    "night": dict(
        sky_zenith=(4, 6, 16), sky_horizon=(20, 24, 42), grass_near=(12, 17, 11),
        grass_far=(14, 17, 22), road=(28, 28, 32), shoulder=(38, 38, 40),
        marking=(80, 80, 78), haze=(18, 21, 34), haze_distance_m=300.0, object_gain=0.3,
        glow=1.0, headlights=2.0,
    ),
}

_FOG_COLORS = {"day": (182, 184, 188), "dusk": (160, 130, 118), "night": (30, 32, 38)}

PAINTS = (
    (200, 30, 30), (30, 70, 170), (230, 230, 225), (30, 30, 34),
    (160, 162, 168), (225, 185, 40), (40, 120, 70), (120, 60, 140),
)
"""Vehicle body colours, indexed by :attr:`drivelaw.data.synth.world.Vehicle.paint`."""

_GLASS = (45, 55, 68)
_TYRES = (20, 20, 20)
_RAIN = (205, 208, 215)
_SURFACE_EPS_M = 0.02  # lamps sit this far in front of their face so they are never hidden by it
_POLE = (70, 72, 76)
_HOUSING = (25, 25, 25)
_LAMP_OFF = (45, 45, 45)
_SIGNAL_COLORS = {LIGHT_RED: (255, 40, 30), LIGHT_YELLOW: (255, 190, 30), LIGHT_GREEN: (40, 230, 90)}
_TAIL_LIGHT, _BRAKE_LIGHT, _HEAD_LIGHT = (150, 20, 20), (255, 40, 30), (255, 248, 220)


def make_look(variant: str, weather: str) -> Look:
    if variant not in VARIANTS or weather not in WEATHERS:
        raise ValueError(f"variant must be in {VARIANTS} and weather in {WEATHERS}, got {variant!r}, {weather!r}")
    look = dict(_BASE_LOOKS[variant])
    if weather == "fog":
        fog = _FOG_COLORS[variant]
        look.update(haze=fog, haze_distance_m=35.0, sky_zenith=_mix(look["sky_zenith"], fog, 0.85),
                    sky_horizon=fog, glow=look["glow"] + 0.2)
    elif weather == "rain":
        look.update(
            sky_zenith=_mix(look["sky_zenith"], (90, 92, 98), 0.7),
            sky_horizon=_mix(look["sky_horizon"], (120, 122, 128), 0.6),
            road=_mix(look["road"], (0, 0, 0), 0.25), haze=_mix(look["haze"], (120, 122, 128), 0.6),
            haze_distance_m=min(look["haze_distance_m"], 160.0), object_gain=look["object_gain"] * 0.85,
            glow=look["glow"] + 0.2,
        )
    return Look(variant=variant, weather=weather, rain=weather == "rain", **look)


def _mix(a, b, weight: float) -> tuple[int, int, int]:
    return tuple(int(round((1 - weight) * x + weight * y)) for x, y in zip(a, b))


# ---------------------------------------------------------------------------------------------
# Camera
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Camera:
    """Pinhole front camera fixed to the ego; pixel units for intrinsics."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    height_m: float
    forward_m: float
    pitch_rad: float
    near_m: float

    @classmethod
    def create(cls, width: int, height: int, params: RenderParams) -> Camera:
        focal = (width / 2) / math.tan(math.radians(params.hfov_deg) / 2)
        return cls(width, height, focal, focal, width / 2, height / 2, params.camera_height_m,
                   params.camera_forward_m, params.pitch_rad, params.near_m)

    def intrinsics(self) -> list[list[float]]:
        return [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]

    def position(self, ego_pose: np.ndarray) -> np.ndarray:
        """World position (3,) of the camera for an ego pose (x, y, yaw)."""
        x, y, yaw = (float(v) for v in ego_pose[:3])
        return np.array([x + self.forward_m * math.cos(yaw), y + self.forward_m * math.sin(yaw), self.height_m])

    def world_to_camera(self, points: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
        """World points (N, 3) to camera coordinates (N, 3)."""
        origin = self.position(ego_pose)
        yaw = float(ego_pose[2])
        delta = points - origin
        forward = delta[:, 0] * math.cos(yaw) + delta[:, 1] * math.sin(yaw)
        left = -delta[:, 0] * math.sin(yaw) + delta[:, 1] * math.cos(yaw)
        up = delta[:, 2]
        cos_p, sin_p = math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        camera = np.empty_like(delta)
        camera[:, 0] = -left
        camera[:, 1] = -(forward * sin_p + up * cos_p)
        camera[:, 2] = forward * cos_p - up * sin_p
        return camera

    def project(self, camera_points: np.ndarray) -> np.ndarray:
        """Camera points (N, 3) with z > 0 to pixel coordinates (N, 2)."""
        z = camera_points[:, 2]
        pixels = np.empty((len(camera_points), 2))
        pixels[:, 0] = self.fx * camera_points[:, 0] / z + self.cx
        pixels[:, 1] = self.fy * camera_points[:, 1] / z + self.cy
        return pixels

    def clip_planes(self, margin: float) -> np.ndarray:
        """Half-spaces (5, 4) ``a.p + b >= 0``: near plane and a widened frustum."""
        kx = margin * max(self.cx, self.width - self.cx) / self.fx
        ky = margin * max(self.cy, self.height - self.cy) / self.fy
        return np.array([[0, 0, 1, -self.near_m], [-1, 0, kx, 0], [1, 0, kx, 0], [0, -1, ky, 0], [0, 1, ky, 0]])

    def ground_distance_per_row(self) -> np.ndarray:
        """Forward distance (H,) to the flat ground seen by each pixel row (inf above the horizon)."""
        slope = (np.arange(self.height) + 0.5 - self.cy) / self.fy  # y/z of the ray
        cos_p, sin_p = math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        down = sin_p + slope * cos_p  # downward component per unit z
        forward = cos_p - slope * sin_p
        with np.errstate(divide="ignore"):
            distance = np.where(down > 1e-6, self.height_m * forward / np.maximum(down, 1e-6), np.inf)
        return distance

    def horizon_row(self) -> float:
        return self.cy - self.fy * math.tan(self.pitch_rad)


# ---------------------------------------------------------------------------------------------
# Polygon clipping and drawing
# ---------------------------------------------------------------------------------------------


def clip_polygon(points: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: clip a polygon (n, 3) against half-spaces (K, 4); returns (m, 3)."""
    for plane in planes:
        if len(points) < 3:
            return points[:0]
        distance = points @ plane[:3] + plane[3]
        inside = distance >= 0
        if inside.all():
            continue
        if not inside.any():
            return points[:0]
        successor = _successors(len(points))
        following, distance_next = points[successor], distance[successor]
        crosses = inside != inside[successor]
        denominator = np.where(crosses, distance - distance_next, 1.0)
        both = np.empty((len(points), 2, 3))  # each vertex, then where its edge crosses the plane
        both[:, 0] = points
        both[:, 1] = points + (distance / denominator)[:, None] * (following - points)
        keep = np.empty((len(points), 2), dtype=bool)
        keep[:, 0], keep[:, 1] = inside, crosses
        points = both.reshape(-1, 3)[keep.reshape(-1)]
    return points


@functools.cache
def _successors(count: int) -> np.ndarray:
    """Index of each polygon vertex's successor: 1, 2, ..., count - 1, 0."""
    return np.r_[1:count, 0]


def _to_cv(pixels: np.ndarray) -> np.ndarray:
    return np.round(pixels * _SCALE).astype(np.int32)


class _PolygonSet:
    """Static world polygons on the ground, drawn in one colour with one ``cv2.fillPoly`` call.

    The polygons of one set must not overlap (OpenCV fills a call even-odd).
    """

    def __init__(self, polygons: list[np.ndarray]) -> None:
        polygons = [p for p in polygons if len(p) >= 3]
        self.count = len(polygons)
        if not polygons:
            return
        ground = np.concatenate(polygons)  # (M, 2)
        sizes = np.array([len(p) for p in polygons])
        self.starts = np.concatenate([[0], np.cumsum(sizes)])
        self.vertices = np.zeros((len(ground), 3))
        self.vertices[:, :2] = ground
        middles = np.stack([p.mean(axis=0) for p in polygons])  # (reduceat would sum in another order)
        self.centers = np.zeros((self.count, 3))
        self.centers[:, :2] = middles
        spread = np.linalg.norm(ground - np.repeat(middles, sizes, axis=0), axis=1)
        self.radii = np.maximum.reduceat(spread, self.starts[:-1])
        self._vertices_then_centers = np.concatenate([self.vertices, self.centers])  # one transform a frame

    def draw(self, image: np.ndarray, color, camera: Camera, ego_pose: np.ndarray, planes: np.ndarray,
             far_m: float, fade: tuple | None = None) -> None:
        """Fill the polygons in view. ``fade = (background colour, feature width m)`` blends
        polygons whose width projects to under a pixel into the background instead of letting
        anti-aliasing paint them a full pixel wide (far lane markings)."""
        if self.count == 0:
            return
        transformed = camera.world_to_camera(self._vertices_then_centers, ego_pose)
        points, centers = transformed[: len(self.vertices)], transformed[len(self.vertices) :]
        near_enough = (centers[:, 2] + self.radii > camera.near_m) & (
            np.linalg.norm(centers, axis=1) < far_m + self.radii
        )
        if not near_enough.any():
            return
        inside = points @ planes[:, :3].T + planes[:, 3] >= 0  # (M, K)
        heads = self.starts[:-1]
        all_inside = np.logical_and.reduceat(inside.all(axis=1), heads)
        some_inside = np.logical_or.reduceat(inside, heads, axis=0).all(axis=1)
        coverage = np.ones(self.count)
        if fade is not None:
            coverage = fade[1] * camera.fx / np.maximum(centers[:, 2], camera.near_m)
        # Index of the first fade level each polygon's coverage reaches (len: not drawn).
        level_index = (coverage[:, None] < np.array(_FADE_LEVELS)).sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):  # vertices behind the camera: clipped below
            vertex_pixels = _to_cv(camera.project(points))
        buckets: dict[float, list] = {}
        starts = self.starts.tolist()
        for index in np.nonzero(near_enough & some_inside & (level_index < len(_FADE_LEVELS)))[0].tolist():
            a, b = starts[index], starts[index + 1]
            if all_inside[index]:
                outline = vertex_pixels[a:b]
            else:
                clipped = clip_polygon(points[a:b], planes)
                if len(clipped) < 3:
                    continue
                outline = _to_cv(camera.project(clipped))
            buckets.setdefault(_FADE_LEVELS[level_index[index]], []).append(outline)
        for level, outlines in buckets.items():
            shade = color if level >= 1.0 else _mix(fade[0], color, level)
            cv2.fillPoly(image, outlines, shade, lineType=cv2.LINE_AA, shift=_SHIFT)


# ---------------------------------------------------------------------------------------------
# Ground geometry from roads
# ---------------------------------------------------------------------------------------------


def _thin(road: Road, step_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Road samples about ``step_m`` apart (the last one kept): center (N, 2), heading, markings."""
    spacing = float(np.median(np.linalg.norm(np.diff(road.center, axis=0), axis=1)))
    stride = max(1, int(round(step_m / max(spacing, 1e-6))))
    index = np.arange(0, len(road.center), stride)
    if index[-1] != len(road.center) - 1:
        index = np.append(index, len(road.center) - 1)
    return road.center[index], road.heading[index], road.markings[index]


def _offset(center: np.ndarray, heading: np.ndarray, left: float) -> np.ndarray:
    return center + left * np.stack([-np.sin(heading), np.cos(heading)], axis=1)


def _strip_chunks(center, heading, mask, left_a: float, left_b: float, samples_per_chunk: int) -> list:
    """Polygons of the strip between lateral offsets ``left_a`` and ``left_b`` where ``mask``."""
    side_a, side_b = _offset(center, heading, left_a), _offset(center, heading, left_b)
    polygons = []
    flags = np.concatenate([[False], mask, [False]])
    run_starts = np.nonzero(~flags[:-1] & flags[1:])[0]
    run_ends = np.nonzero(flags[:-1] & ~flags[1:])[0]  # exclusive
    for start, end in zip(run_starts, run_ends):
        for a in range(start, end - 1, samples_per_chunk):
            b = min(a + samples_per_chunk, end - 1)
            polygons.append(np.concatenate([side_a[a : b + 1], side_b[a : b + 1][::-1]]))
    return polygons


def _dashes(center, heading, mask, params: RenderParams) -> list:
    """Centre-line dash quads (4, 2) along the road where ``mask``."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(center, axis=0), axis=1))])
    period = params.dash_m + params.dash_gap_m
    starts = np.arange(0.0, s[-1] - params.dash_m, period)
    ends = starts + params.dash_m
    inside = np.interp(starts, s, mask.astype(float)) > 0.999
    inside &= np.interp(ends, s, mask.astype(float)) > 0.999
    starts, ends = starts[inside], ends[inside]
    if len(starts) == 0:
        return []
    half = params.line_width_m / 2

    def at(distance):
        points = np.stack([np.interp(distance, s, center[:, 0]), np.interp(distance, s, center[:, 1])], 1)
        return points, np.interp(distance, s, np.unwrap(heading))

    p0, h0 = at(starts)
    p1, h1 = at(ends)
    quads = np.stack([_offset(p0, h0, half), _offset(p1, h1, half), _offset(p1, h1, -half), _offset(p0, h0, -half)], 1)
    return list(quads)


@dataclass
class _GroundLayers:
    shoulders: list[_PolygonSet]
    surfaces: list[_PolygonSet]
    markings: _PolygonSet
    stop_lines: _PolygonSet


def _ground_layers(roads: list[Road], stop_lines: list[np.ndarray], params: RenderParams) -> _GroundLayers:
    shoulders, surfaces, markings = [], [], []
    samples_per_chunk = max(2, int(round(params.chunk_m / params.ground_step_m)))
    for road in roads:
        center, heading, mask = _thin(road, params.ground_step_m)
        everywhere = np.ones(len(center), dtype=bool)
        half = road.width / 2
        shoulders.append(_PolygonSet(_strip_chunks(center, heading, everywhere, half + params.shoulder_m,
                                                   -half - params.shoulder_m, samples_per_chunk)))
        surfaces.append(_PolygonSet(_strip_chunks(center, heading, everywhere, half, -half, samples_per_chunk)))
        outer, inner = half - params.edge_line_inset_m, half - params.edge_line_inset_m - params.line_width_m
        markings += _strip_chunks(center, heading, mask, outer, inner, samples_per_chunk)
        markings += _strip_chunks(center, heading, mask, -inner, -outer, samples_per_chunk)
        markings += _dashes(center, heading, mask, params)
    bars = []
    for line in stop_lines:
        across = line[1] - line[0]
        forward = np.array([-across[1], across[0]]) / max(np.linalg.norm(across), 1e-6)  # line runs left to right
        back = -forward * params.stop_line_depth_m
        bars.append(np.stack([line[0], line[1], line[1] + back, line[0] + back]))
    return _GroundLayers(shoulders, surfaces, _PolygonSet(markings), _PolygonSet(bars))


# ---------------------------------------------------------------------------------------------
# 3D objects: boxes, vehicles, the traffic light
# ---------------------------------------------------------------------------------------------

_BOX_CORNERS = np.array(
    [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=float
)
# Faces of a box, in this order: back, front, left, right, top (no bottom: never seen).
_FACE_CORNERS = np.array([[0, 3, 7, 4], [1, 5, 6, 2], [3, 2, 6, 7], [0, 4, 5, 1], [4, 5, 6, 7]])
_FACE_NORMALS = np.array([[-1.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0]])  # box frame
_FACE_BRIGHTNESS = (0.9, 0.9, 0.72, 0.72, 1.12)
_TOP = 4


def _faces(color, top=None) -> list:
    """Per-face colours (5,) of a box in one colour, optionally with another one on top."""
    colors = [color] * len(_FACE_CORNERS)
    if top is not None:
        colors[_TOP] = top
    return colors


@dataclass
class _Drawable:
    """A depth-sortable object: boxes ((corners (8, 3), rotation (3, 3)), colour per face) and lamps."""

    distance: float
    boxes: list
    lamps: list  # (world point (3,), radius m, colour, glows, face normal (3,))
    kind: str  # one of OBJECT_CLASSES


def _box(center_xy, yaw: float, length: float, width: float, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """World corners (8, 3) and the rotation (3, 3) of a yawed box."""
    cos_y, sin_y = math.cos(yaw), math.sin(yaw)
    rotation = np.array([[cos_y, -sin_y, 0.0], [sin_y, cos_y, 0.0], [0.0, 0.0, 1.0]])
    local = _BOX_CORNERS * np.array([length / 2, width / 2, 1.0])
    local[:, 2] = np.where(_BOX_CORNERS[:, 2] > 0, z1, z0)
    return local @ rotation.T + np.array([center_xy[0], center_xy[1], 0.0]), rotation


def _shade(color, gain: float, haze, fog: float) -> tuple[float, float, float]:
    """A colour lit by ``gain`` and hazed by the fog fraction ``fog`` (0..1)."""
    return tuple(min(255.0, max(0.0, (1 - fog) * c * gain + fog * h)) for c, h in zip(color, haze))


class Renderer:
    """Draws frames of one world for one camera and look; static geometry is prepared once."""

    def __init__(self, roads: list[Road], light: TrafficLight | None, camera: Camera, look: Look,
                 params: RenderParams | None = None, seed: int = 0) -> None:
        self.params = params or RenderParams()
        self.camera, self.look, self.light, self.seed = camera, look, light, seed
        stop_lines = [light.stop_line] if light is not None else []
        self.layers = _ground_layers(roads, stop_lines, self.params)
        self.planes = camera.clip_planes(self.params.frustum_margin)
        self._prepare_background()

    # -- per-camera precomputation ------------------------------------------------------------

    def _prepare_background(self) -> None:
        camera, look, params = self.camera, self.look, self.params
        height, width = camera.height, camera.width
        distance = camera.ground_distance_per_row()
        self.ground_rows = np.isfinite(distance)
        self.first_ground_row = int(np.argmax(self.ground_rows)) if self.ground_rows.any() else height

        rows = np.arange(height) + 0.5
        elevation = np.clip((camera.horizon_row() - rows) / max(camera.horizon_row(), 1.0), 0.0, 1.0)
        sky = np.array(look.sky_horizon, float) + elevation[:, None] ** params.sky_gamma * (
            np.array(look.sky_zenith, float) - np.array(look.sky_horizon, float)
        )
        far_weight = np.clip(1.0 - np.exp(-np.nan_to_num(distance, posinf=1e6) / params.grass_fade_m), 0, 1)[:, None]
        grass = np.array(look.grass_near, float) * (1 - far_weight) + np.array(look.grass_far, float) * far_weight
        column = np.where(self.ground_rows[:, None], grass, sky)
        self.background = np.ascontiguousarray(
            np.broadcast_to(column[:, None, :], (height, width, 3)).round().astype(np.uint8)
        )

        # Ground post-processing: out = in * gain + haze_term (rows below the horizon only).
        rows_d = np.nan_to_num(distance[self.ground_rows], posinf=1e6)
        fog = 1.0 - np.exp(-rows_d / look.haze_distance_m)
        gain = np.ones((len(rows_d), width), dtype=np.float32)
        if look.headlights:
            columns = (np.arange(width) + 0.5 - camera.cx) / camera.fx  # x/z of the ray
            lateral = np.abs(columns[None, :] * rows_d[:, None])  # metres from the axis on the ground
            beam = np.exp(-rows_d[:, None] / params.headlight_range_m - (lateral / params.headlight_spread_m) ** 2)
            gain += look.headlights * beam.astype(np.float32)
        self.ground_gain = (gain * (1 - fog)[:, None]).astype(np.float32)[..., None]
        self.ground_haze = (fog[:, None] * np.array(look.haze, float)).astype(np.float32)[:, None, :]

    # -- per-frame drawing ----------------------------------------------------------------------

    def render(self, ego: np.ndarray, agents: np.ndarray, paints: list[int], agent_accel: np.ndarray,
               light_state: int, frame_index: int) -> np.ndarray:
        """One RGB frame (H, W, 3) uint8.

        ``ego`` (8,) ego row (x, y, yaw used); ``agents`` (A, 8) world agent rows; ``paints`` (A,)
        body colour indices; ``agent_accel`` (A,) m/s^2 for brake lights; ``light_state`` 0/1/2
        (ignored without a light); ``frame_index`` seeds the rain streaks.
        """
        return self._render(ego, agents, paints, agent_accel, light_state, frame_index, with_labels=False)[0]

    def render_with_labels(self, ego: np.ndarray, agents: np.ndarray, paints: list[int], agent_accel: np.ndarray,
                           light_state: int, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`render`'s frame and its object labels ``(H, W)`` uint8: which of
        :data:`OBJECT_CLASSES` each pixel shows (its index + 1; 0: road, ground or sky). A pixel is
        labelled by the nearest object drawn over it, where that object changed it by more than
        ``_LABEL_MIN_CHANGE``; stop lines wherever they are drawn, fog or not; lamp glow halos and
        rain streaks are not labelled."""
        return self._render(ego, agents, paints, agent_accel, light_state, frame_index, with_labels=True)

    def _render(self, ego: np.ndarray, agents: np.ndarray, paints: list[int], agent_accel: np.ndarray, light_state: int,
                frame_index: int, with_labels: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """The frame, and its labels when ``with_labels`` (else None: shards never pay for them)."""
        camera, look, params = self.camera, self.look, self.params
        image = self.background.copy()
        pose = ego[:3].astype(np.float64)
        far = params.far_m
        for shoulder in self.layers.shoulders:
            shoulder.draw(image, look.shoulder, camera, pose, self.planes, far)
        for surface in self.layers.surfaces:
            surface.draw(image, look.road, camera, pose, self.planes, far)
        fade = (look.road, params.line_width_m)
        self.layers.markings.draw(image, look.marking, camera, pose, self.planes, far, fade)
        self.layers.stop_lines.draw(image, look.marking, camera, pose, self.planes, far)
        labels = None
        if with_labels:
            labels = np.zeros(image.shape[:2], dtype=np.uint8)
            self.layers.stop_lines.draw(labels, 255, camera, pose, self.planes, far)
            labels = np.where(labels > 127, np.uint8(OBJECT_CLASSES.index("stop_line") + 1), np.uint8(0))

        ground = image[self.first_ground_row :].astype(np.float32)
        image[self.first_ground_row :] = np.clip(ground * self.ground_gain + self.ground_haze, 0, 255).astype(np.uint8)

        drawables = self._vehicles(pose, agents, paints, agent_accel)
        if self.light is not None:
            drawables.append(self._signal(pose, light_state))
        glows = []
        for drawable in sorted(drawables, key=lambda d: -d.distance):
            before = image.copy() if with_labels else None
            glows += self._draw_object(image, pose, drawable)
            if with_labels:
                changed = np.abs(image.astype(np.int16) - before).sum(axis=2) > _LABEL_MIN_CHANGE
                labels[changed] = OBJECT_CLASSES.index(drawable.kind) + 1
        if glows and look.glow > 0:
            self._add_glow(image, glows)
        if look.rain:
            self._add_rain(image, frame_index)
        return image, labels

    def _fog(self, distance: float) -> float:
        return 1.0 - math.exp(-distance / self.look.haze_distance_m)

    def _lamp_fog(self, distance: float) -> float:
        """Fog on a lit lamp: a light source carries through haze much farther than a surface (its
        own glow), so it keeps its colour where the car or pole around it fades: a red signal stays
        red at its braking distance in fog instead of turning haze-pink."""
        return 1.0 - math.exp(-distance / (LAMP_FOG_REACH * self.look.haze_distance_m))

    def _vehicles(self, pose, agents, paints, agent_accel) -> list[_Drawable]:
        params, look = self.params, self.look
        camera_xy = self.camera.position(pose)[:2]
        drawables = []
        for row, paint, accel in zip(agents, paints, agent_accel):
            valid, x, y, yaw, length, width = (float(v) for v in row[:6])
            distance = math.hypot(x - camera_xy[0], y - camera_xy[1])
            if valid < 0.5 or distance > params.far_m:
                continue
            fog = self._fog(distance)
            gain = look.object_gain
            if look.headlights:
                gain *= 1.0 + look.headlights * math.exp(-distance / params.headlight_range_m)
            body_color = _shade(PAINTS[paint % len(PAINTS)], gain, look.haze, fog)
            glass_color = _shade(_GLASS, gain, look.haze, fog)
            body = _box((x, y), yaw, length, width, params.wheel_height_m, params.body_height_m)
            shift = params.cabin_rear_shift_fraction * length
            cabin_xy = (x - shift * math.cos(yaw), y - shift * math.sin(yaw))
            cabin = _box(cabin_xy, yaw, params.cabin_length_fraction * length,
                         params.cabin_width_fraction * width, params.body_height_m, params.roof_height_m)
            wheels = _box((x, y), yaw, length * params.wheel_box_fraction[0], width * params.wheel_box_fraction[1],
                          0.0, params.wheel_height_m)
            boxes = [
                (wheels, _faces(_shade(_TYRES, gain, look.haze, fog))),
                (body, _faces(body_color)),
                (cabin, _faces(glass_color, top=body_color)),
            ]
            lamps = []
            braking = accel < -params.brake_decel
            lamps_on = look.headlights > 0
            for side in (-1.0, 1.0):
                lateral = side * (width / 2 - params.lamp_inset_m)
                for end, color, glows in (
                    (-1.0, _BRAKE_LIGHT if braking else _TAIL_LIGHT, braking or lamps_on),
                    (1.0, _HEAD_LIGHT, lamps_on),
                ):
                    local = np.array([end * (length / 2 + _SURFACE_EPS_M), lateral, params.lamp_height_m])
                    world = body[1] @ local + np.array([x, y, 0.0])
                    normal = body[1] @ np.array([end, 0.0, 0.0])
                    lamp_color = _shade(color, 1.0 if glows else gain, look.haze, self._lamp_fog(distance) if glows else fog)
                    lamps.append((world, params.lamp_radius_m, lamp_color, glows, normal))
            drawables.append(_Drawable(distance, boxes, lamps, "vehicle"))
        return drawables

    def _signal(self, pose, state: int) -> _Drawable:
        params, look, light = self.params, self.look, self.light
        x, y = (float(v) for v in light.position)
        distance = math.hypot(*(self.camera.position(pose)[:2] - light.position))
        fog = self._fog(distance)
        pole = _box((x, y), light.facing, params.pole_width_m, params.pole_width_m, 0.0, params.pole_height_m)
        depth, width, tall = params.housing_size_m
        housing = _box((x, y), light.facing, depth, width, params.pole_height_m, params.pole_height_m + tall)
        boxes = [
            (pole, _faces(_shade(_POLE, look.object_gain, look.haze, fog))),
            (housing, _faces(_shade(_HOUSING, 1.0, look.haze, fog))),
        ]
        normal = housing[1] @ np.array([-1.0, 0.0, 0.0])  # lamps face the approaching traffic
        lamps = []
        for slot, lamp_state in enumerate((LIGHT_RED, LIGHT_YELLOW, LIGHT_GREEN)):
            z = params.pole_height_m + tall * (0.8 - 0.3 * slot)
            world = housing[1] @ np.array([-depth / 2 - _SURFACE_EPS_M, 0.0, z]) + np.array([x, y, 0.0])
            lit = lamp_state == state
            lamp_fog = self._lamp_fog(distance) if lit else fog
            color = _shade(_SIGNAL_COLORS[lamp_state] if lit else _LAMP_OFF, 1.0, look.haze, lamp_fog)
            lamps.append((world, params.signal_lamp_radius_m, color, lit, normal))
        return _Drawable(distance, boxes, lamps, "signal")

    def _draw_object(self, image: np.ndarray, pose: np.ndarray, drawable: _Drawable) -> list:
        camera, planes = self.camera, self.planes
        camera_world = camera.position(pose)
        for (corners, rotation), colors in drawable.boxes:
            corners_camera = camera.world_to_camera(corners, pose)
            in_view = bool((corners_camera @ planes[:, :3].T + planes[:, 3] >= 0).all())
            face_centers = corners[_FACE_CORNERS].mean(axis=1)  # (5, 3)
            facing = np.einsum("fk,fk->f", _FACE_NORMALS @ rotation.T, camera_world - face_centers) > 0
            pixels = _to_cv(camera.project(corners_camera)) if in_view else None
            for face in np.nonzero(facing)[0]:  # visible faces of a convex box never overlap
                index = _FACE_CORNERS[face]
                if in_view:
                    outline = pixels[index]
                else:
                    clipped = clip_polygon(corners_camera[index], planes)
                    if len(clipped) < 3:
                        continue
                    outline = _to_cv(camera.project(clipped))
                color = tuple(min(255.0, c * _FACE_BRIGHTNESS[face]) for c in colors[face])
                cv2.fillPoly(image, [outline], color, lineType=cv2.LINE_AA, shift=_SHIFT)
        glows = []
        for world, radius, color, glows_now, normal in drawable.lamps:
            if np.dot(normal, camera_world - world) <= 0:
                continue
            point = camera.world_to_camera(world[None], pose)
            if (point @ planes[:, :3].T + planes[:, 3] < 0).any():
                continue  # outside the (widened) view
            pixel = camera.project(point)[0]
            pixel_radius = radius * camera.fx / point[0, 2]
            center = tuple(int(v) for v in np.round(pixel * _SCALE))
            cv2.circle(image, center, max(1, int(round(pixel_radius * _SCALE))), color, -1, cv2.LINE_AA, _SHIFT)
            if glows_now:
                glows.append((pixel, max(pixel_radius, 0.6), color))
        return glows

    def _add_glow(self, image: np.ndarray, glows: list) -> None:
        params = self.params
        glow = np.zeros(image.shape, dtype=np.float32)
        for pixel, radius, color in glows:
            center = tuple(int(v) for v in np.round(pixel * _SCALE))
            cv2.circle(glow, center, max(1, int(round(radius * params.glow_scale * _SCALE))), color, -1,
                       cv2.LINE_AA, _SHIFT)
        sigma = max(1.0, params.glow_sigma_fraction * self.camera.width)
        glow = cv2.GaussianBlur(glow, (0, 0), sigma)
        np.clip(image + self.look.glow * glow, 0, 255, out=glow)
        image[:] = glow.astype(np.uint8)

    def _add_rain(self, image: np.ndarray, frame_index: int) -> None:
        params, camera = self.params, self.camera
        rng = np.random.default_rng((self.seed, frame_index))
        count = int(params.rain_streak_density * camera.width * camera.height) + 1
        start = rng.uniform([0, 0], [camera.width, camera.height], size=(count, 2))
        length = rng.uniform(*params.rain_streak_length, size=count) * camera.height
        slant = rng.uniform(*params.rain_slant)
        end = start + np.stack([slant * length, length], axis=1)
        overlay = image.copy()
        thickness = max(1, camera.width // 400)
        for a, b in zip(_to_cv(start), _to_cv(end)):
            cv2.line(overlay, tuple(int(v) for v in a), tuple(int(v) for v in b), _RAIN, thickness,
                     cv2.LINE_AA, _SHIFT)
        cv2.addWeighted(overlay, params.rain_alpha, image, 1 - params.rain_alpha, 0.0, dst=image)
