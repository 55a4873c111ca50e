"""Road network and traffic of the synthetic driving world (pure numpy).

The world is one *route*: a road reference line (the middle of a two-lane road, right-hand
traffic) built from a random sequence of pieces (:data:`PIECES`), sampled every
``WorldParams.sample_spacing_m``. The ego lane is the right lane of the route, the oncoming lane
the left lane driven backwards. Junction pieces also lay out the crossing road's other arms as
drivable area. At most one traffic light with a stop line guards the ego lane.
:func:`build_world` lays out the route, the light and the traffic;
:func:`drivelaw.data.synth.dynamics.simulate` moves it.

Units: metres, seconds, radians; world yaw counter-clockwise from +x. Everything random is drawn
from the ``np.random.Generator`` handed in; nothing here touches global random state.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

PIECES = (
    "straight",
    "curve_left",
    "curve_right",
    "sharp_left",
    "sharp_right",
    "junction_left",
    "junction_straight",
    "junction_right",
)
"""Route piece kinds. ``curve_*`` are gentle arcs, ``sharp_*`` tight ones, ``junction_*`` a
four-way crossing where the route turns 90 degrees or goes straight through."""

LIGHT_RED, LIGHT_YELLOW, LIGHT_GREEN = 0, 1, 2
LIGHT_MODES = ("cycle", "red", "green", "red_then_green")
"""``cycle``: green/yellow/red from a random phase; ``red``: red for the whole clip;
``green``: green for the whole clip; ``red_then_green``: red for ``red_s`` seconds, then green."""

_FOREVER_S = 1.0e9
_MIN_CURVATURE = 1.0e-4  # 1/m; below this a lane counts as straight for the speed bound


# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WorldParams:
    """Tunables of road layout, traffic and driving rules. Ranges are ``(low, high)`` drawn uniformly."""

    lane_width_m: float = 3.5
    """Width of one lane; the road has two, so it is twice as wide."""
    sample_spacing_m: float = 0.5
    """Spacing of the reference line and lane centerline samples."""
    origin_range_m: float = 300.0
    """The route starts at a random point within this of the world origin, in a random direction."""
    lead_in_m: float = 40.0
    """Straight road behind the ego's start (oncoming traffic leaves the world through it)."""
    first_piece_m: tuple[float, float] = (10.0, 45.0)
    """Straight road between the ego's start and the first route piece."""
    reach_margin_m: float = 260.0
    """Road laid out beyond the farthest point the ego could reach in the clip."""
    min_road_ahead_m: float = 400.0
    """Road laid out ahead of the ego's start at least (room for all oncoming traffic)."""
    max_heading_change_rad: float = math.pi / 2
    """Random routes keep their heading within this of the start heading (no self-crossing)."""
    piece_weights: tuple[float, ...] = (0.22, 0.12, 0.12, 0.07, 0.07, 0.14, 0.12, 0.14)
    """Probabilities of the kinds in :data:`PIECES` for random routes."""
    straight_length_m: tuple[float, float] = (30.0, 80.0)
    gentle_radius_m: tuple[float, float] = (45.0, 120.0)
    """Reference-line radius of ``curve_*`` pieces."""
    sharp_radius_m: tuple[float, float] = (14.0, 24.0)
    """Reference-line radius of ``sharp_*`` pieces."""
    curve_angle_rad: tuple[float, float] = (0.5, 1.4)
    """Total heading change of a curve piece."""
    junction_radius_m: float = 7.5
    """Reference-line turn radius inside a junction; also the half-size of the junction core."""
    junction_approach_m: tuple[float, float] = (25.0, 45.0)
    """Straight road before a junction core."""
    junction_exit_m: tuple[float, float] = (40.0, 60.0)
    """Straight road after a junction core."""
    junction_arm_m: float = 40.0
    """Length of each crossing-road arm that the route does not take."""

    max_substep_s: float = 0.05
    """Largest integration step; the actual step divides the frame period evenly."""
    lateral_accel_max: float = 2.5
    """Speed bound on curves: v^2 * |curvature| <= this (m/s^2)."""
    curve_lookahead_m: float = 50.0
    """How far ahead the curvature bound looks."""
    comfort_decel: float = 2.0
    """Deceleration folded into the look-ahead bound and the IDM braking term (m/s^2)."""
    max_accel: float = 1.5
    """Largest acceleration (m/s^2); also IDM's ``a``."""
    max_decel: float = 7.0
    """Largest braking (m/s^2)."""
    speed_gain_per_s: float = 2.0
    """Free-road speed tracking gain: a = gain * (target - v), clipped."""
    time_gap_s: float = 1.5
    """IDM desired time gap to the vehicle ahead."""
    min_gap_m: float = 2.0
    """IDM standstill bumper-to-bumper gap."""
    stop_gap_m: float = 1.0
    """Standstill gap between front bumper and stop line."""
    stop_onset_decel: float = 1.5
    """A vehicle starts braking for a red light once a constant deceleration this large is needed."""
    stop_hold_m: float = 0.3
    """Within this of its standstill point a vehicle holds still instead of creeping."""
    yellow_decel: float = 3.5
    """At yellow, a vehicle stops if it can with at most this deceleration, else it goes on."""

    ego_cruise_mps: tuple[float, float] = (5.0, 15.0)
    ego_from_rest_prob: float = 0.2
    ego_start_fraction: tuple[float, float] = (0.8, 1.0)
    """Start speed as a fraction of the cruise speed, unless starting from rest."""
    ego_length_m: float = 4.6
    ego_width_m: float = 1.9
    lead_prob: float = 0.45
    lead_gap_m: tuple[float, float] = (15.0, 45.0)
    """Bumper-to-bumper gap from the ego to a slow lead at the start."""
    lead_speed_fraction: tuple[float, float] = (0.3, 0.7)
    """Lead cruise speed as a fraction of the ego's."""
    oncoming_count: tuple[int, int] = (0, 4)
    """Number of oncoming vehicles, inclusive range."""
    oncoming_range_m: tuple[float, float] = (20.0, 250.0)
    """Where oncoming vehicles start, ahead of the ego along the route."""
    oncoming_spacing_m: float = 15.0
    oncoming_speed_mps: tuple[float, float] = (6.0, 14.0)
    vehicle_length_m: tuple[float, float] = (4.0, 5.2)
    vehicle_width_m: tuple[float, float] = (1.75, 2.0)
    paint_count: int = 8
    """Number of body colours the renderer knows; vehicles draw one index."""

    light_prob: float = 0.4
    light_search_m: tuple[float, float] = (35.0, 140.0)
    """A random light guards the first junction whose core starts this far ahead of the ego,
    else a straight stretch (mid-block signal) at ``light_distance_m``."""
    light_distance_m: tuple[float, float] = (35.0, 75.0)
    light_straight_m: float = 20.0
    """A mid-block light needs this much straight road after its stop line."""
    light_setback_m: float = 12.0
    """The pole stands this far beyond the stop line (far-side signal, visible when stopped)."""
    light_side_m: float = 1.0
    """The pole stands this far outside the right road edge."""
    green_s: tuple[float, float] = (5.0, 10.0)
    yellow_s: float = 2.0
    red_s: tuple[float, float] = (4.0, 9.0)

    lead_brake_decel: float = 3.5
    """Deceleration of a lead that brakes to a stop (``lead_stop_at_s``), m/s^2."""
    cross_speed_mps: tuple[float, float] = (7.0, 11.0)
    """Speed of crossing traffic (it has priority and keeps it)."""
    yield_gap_s: float = 3.0
    """The ego waits at a junction entry while a crossing vehicle is less than this from the
    conflict point (or on it); it accepts a larger gap."""
    yield_clear_m: float = 4.0
    """A crossing vehicle this far past the conflict point no longer blocks it."""


# ---------------------------------------------------------------------------------------------
# Geometry containers
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Road:
    """A road surface around a reference polyline.

    ``center`` (N, 2) m and ``heading`` (N,) rad sample the middle of the road; ``width`` is the
    full width (both lanes); ``markings`` (N,) bool says where lane markings are painted
    (not inside junctions).
    """

    center: np.ndarray
    heading: np.ndarray
    width: float
    markings: np.ndarray

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right road edges, each (N, 2)."""
        return offset_polyline(self.center, self.heading, self.width / 2), offset_polyline(
            self.center, self.heading, -self.width / 2
        )


@dataclass(frozen=True)
class Lane:
    """A lane centerline with arc length: ``points`` (N, 2) m, ``s`` (N,) m increasing,
    ``heading`` (N,) rad unwrapped, ``curvature`` (N,) 1/m (positive turns left)."""

    points: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """x, y, heading (unwrapped), curvature at arc length(s) ``s``, linearly interpolated."""
        return (
            np.interp(s, self.s, self.points[:, 0]),
            np.interp(s, self.s, self.points[:, 1]),
            np.interp(s, self.s, self.heading),
            np.interp(s, self.s, self.curvature),
        )

    def reversed(self) -> Lane:
        return Lane(
            points=self.points[::-1].copy(),
            s=self.length - self.s[::-1],
            heading=self.heading[::-1] + math.pi,
            curvature=-self.curvature[::-1],
        )


@dataclass(frozen=True)
class Piece:
    """One route piece on the reference line: ``[s_start, s_end]``; junctions also carry their
    core ``[core_start, core_end]``, centre (2,) and entry heading."""

    kind: str
    s_start: float
    s_end: float
    core_start: float | None = None
    core_end: float | None = None
    center: tuple[float, float] | None = None
    entry_heading: float | None = None


@dataclass(frozen=True)
class TrafficLight:
    """A signal on the ego lane. ``stop_s`` is the stop line's arc length on the ego lane;
    ``stop_line`` (2, 2) its ends; ``position`` (2,) the pole; ``facing`` the heading of the
    traffic it controls (the lamps face the other way). ``phases`` is a cycle of
    ``(state, duration_s)`` started ``offset_s`` seconds before t=0."""

    stop_s: float
    stop_line: np.ndarray
    position: np.ndarray
    facing: float
    phases: tuple[tuple[int, float], ...]
    offset_s: float
    mode: str

    def state(self, t: float) -> int:
        cycle = sum(duration for _, duration in self.phases)
        phase_time = (t + self.offset_s) % cycle
        for state, duration in self.phases:
            if phase_time < duration:
                return state
            phase_time -= duration
        return self.phases[-1][0]


@dataclass(frozen=True)
class Vehicle:
    """Initial state and character of one vehicle on ``lane`` (0 ego lane, 1 oncoming lane,
    2.. crossing lanes through junctions)."""

    lane: int
    s: float
    speed: float
    cruise: float
    length: float
    width: float
    paint: int
    obeys_light: bool
    stop_at_s: float | None = None
    """Time (s) at which this vehicle brakes to a stop at ``lead_brake_decel`` (a lead that stops)."""
    stop_hold_s: float = 0.0
    """How long it stays stopped before it pulls away again."""


@dataclass(frozen=True)
class Crossing:
    """A crossing lane ``lane`` meets the ego lane: ``ego_s`` is the ego-lane arc length of the
    junction entry (where a yielding vehicle waits), ``conflict_ego_s`` / ``conflict_s`` the arc
    lengths of the conflict point on the ego lane and on the crossing lane."""

    lane: int
    ego_s: float
    conflict_ego_s: float
    conflict_s: float


@dataclass(frozen=True)
class World:
    """Everything that drives the clip: road surfaces, lanes, pieces, vehicles (index 0 is the
    ego), the optional traffic light and JSON-ready descriptors in ``info``."""

    roads: list[Road]
    lanes: list[Lane]
    arm_lanes: list[np.ndarray]
    pieces: list[Piece]
    vehicles: list[Vehicle]
    light: TrafficLight | None
    reference_s: np.ndarray
    info: dict = field(default_factory=dict)
    crossings: list[Crossing] = field(default_factory=list)
    """Where a crossing lane (``lanes[2:]``) cuts the ego lane: the ego yields there."""

    def pieces_reached(self, ego_xy: np.ndarray, lookahead_m: float) -> list[Piece]:
        """Route pieces that start before the ego position ``ego_xy`` (2,) plus ``lookahead_m``."""
        ego_lane = self.lanes[0]
        index = int(np.argmin(np.linalg.norm(ego_lane.points - ego_xy, axis=1)))
        reach = float(self.reference_s[index]) + lookahead_m  # the ego lane shares the reference samples
        return [piece for piece in self.pieces[1:] if piece.s_start <= reach]


def offset_polyline(points: np.ndarray, heading: np.ndarray, left: float) -> np.ndarray:
    """Shift (N, 2) points by ``left`` metres along the left normal of ``heading`` (N,)."""
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    return points + left * normal


# ---------------------------------------------------------------------------------------------
# Route construction
# ---------------------------------------------------------------------------------------------


class _RouteBuilder:
    """Appends straight and arc segments to a reference line, sampled exactly on the arcs."""

    def __init__(self, origin: tuple[float, float], heading: float, spacing: float) -> None:
        self.spacing = spacing
        self.xy = [np.array([origin], dtype=np.float64)]
        self.heading = [np.array([heading])]
        self.curvature = [np.zeros(1)]
        self.s = [np.zeros(1)]

    @property
    def end_s(self) -> float:
        return float(self.s[-1][-1])

    @property
    def end_heading(self) -> float:
        return float(self.heading[-1][-1])

    @property
    def end_xy(self) -> np.ndarray:
        return self.xy[-1][-1]

    def extend(self, length: float, curvature: float) -> None:
        count = max(1, math.ceil(length / self.spacing))
        local_s = np.arange(1, count + 1) * (length / count)
        x0, y0 = self.end_xy
        heading0 = self.end_heading
        if curvature == 0.0:
            x = x0 + local_s * math.cos(heading0)
            y = y0 + local_s * math.sin(heading0)
            heading = np.full(count, heading0)
        else:
            heading = heading0 + curvature * local_s
            x = x0 + (np.sin(heading) - math.sin(heading0)) / curvature
            y = y0 - (np.cos(heading) - math.cos(heading0)) / curvature
        self.xy.append(np.stack([x, y], axis=1))
        self.heading.append(heading)
        self.curvature.append(np.full(count, curvature))
        self.s.append(self.end_s + local_s)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.concatenate(self.xy),
            np.concatenate(self.heading),
            np.concatenate(self.curvature),
            np.concatenate(self.s),
        )


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def _piece_heading_change(kind: str, params: WorldParams, rng: np.random.Generator) -> tuple[float, dict]:
    """Draw a piece's shape; return its heading change and the drawn numbers."""
    if kind == "straight":
        return 0.0, {"length": _uniform(rng, params.straight_length_m)}
    if kind.startswith(("curve_", "sharp_")):
        radius_range = params.gentle_radius_m if kind.startswith("curve_") else params.sharp_radius_m
        sign = 1.0 if kind.endswith("left") else -1.0
        angle = _uniform(rng, params.curve_angle_rad)
        return sign * angle, {"radius": _uniform(rng, radius_range), "angle": angle, "sign": sign}
    turn = {"junction_left": 1.0, "junction_straight": 0.0, "junction_right": -1.0}[kind]
    shape = {
        "approach": _uniform(rng, params.junction_approach_m),
        "exit": _uniform(rng, params.junction_exit_m),
        "turn": turn,
    }
    return turn * math.pi / 2, shape


def _append_piece(builder: _RouteBuilder, kind: str, shape: dict, params: WorldParams) -> Piece:
    s_start = builder.end_s
    if kind == "straight":
        builder.extend(shape["length"], 0.0)
        return Piece(kind, s_start, builder.end_s)
    if "radius" in shape:
        builder.extend(shape["radius"] * shape["angle"], shape["sign"] / shape["radius"])
        return Piece(kind, s_start, builder.end_s)
    radius = params.junction_radius_m
    builder.extend(shape["approach"], 0.0)
    core_start, entry_heading = builder.end_s, builder.end_heading
    center = builder.end_xy + radius * np.array([math.cos(entry_heading), math.sin(entry_heading)])
    if shape["turn"] == 0.0:
        builder.extend(2 * radius, 0.0)
    else:
        builder.extend(radius * math.pi / 2, shape["turn"] / radius)
    core_end = builder.end_s
    builder.extend(shape["exit"], 0.0)
    return Piece(
        kind,
        s_start,
        builder.end_s,
        core_start=core_start,
        core_end=core_end,
        center=(float(center[0]), float(center[1])),
        entry_heading=entry_heading,
    )


def _build_route(
    rng: np.random.Generator, forced: list[str] | None, length_needed: float, first_piece_m: float,
    params: WorldParams,
) -> tuple[_RouteBuilder, list[Piece]]:
    """Lay out lead-in, first straight, then pieces (forced ones first) until ``length_needed``."""
    origin = tuple(float(v) for v in rng.uniform(-params.origin_range_m, params.origin_range_m, size=2))
    start_heading = float(rng.uniform(-math.pi, math.pi))
    builder = _RouteBuilder(origin, start_heading, params.sample_spacing_m)
    builder.extend(params.lead_in_m + first_piece_m, 0.0)
    pieces = [Piece("lead_in", 0.0, builder.end_s)]
    queue = list(forced or [])
    weights = np.asarray(params.piece_weights) / np.sum(params.piece_weights)
    while builder.end_s < length_needed:
        if queue:
            kind = queue.pop(0)
            _, shape = _piece_heading_change(kind, params, rng)
        else:
            # Random routes keep near the start heading so they never cross themselves.
            for _ in range(20):
                kind = str(rng.choice(PIECES, p=weights))
                change, shape = _piece_heading_change(kind, params, rng)
                deviation = builder.end_heading + change - start_heading
                if abs(deviation) <= params.max_heading_change_rad + 1e-6:
                    break
            else:
                kind, shape = "straight", {"length": _uniform(rng, params.straight_length_m)}
        pieces.append(_append_piece(builder, kind, shape, params))
    return builder, pieces


def _make_lane(center: np.ndarray, heading: np.ndarray, curvature: np.ndarray, ref_s: np.ndarray,
               left: float) -> Lane:
    """The lane ``left`` metres left of a reference line (negative: right), same direction."""
    stretch = 1.0 - left * curvature  # d s_lane / d s_ref on an arc
    ds = np.diff(ref_s) * 0.5 * (stretch[1:] + stretch[:-1])
    return Lane(
        points=offset_polyline(center, heading, left),
        s=np.concatenate([[0.0], np.cumsum(ds)]),
        heading=heading.copy(),
        curvature=curvature / stretch,
    )


def _junction_arms(piece: Piece, params: WorldParams) -> list[Road]:
    """Straight crossing-road arms from a junction centre that the route does not drive on."""
    road_width = 2 * params.lane_width_m
    forward = piece.entry_heading
    directions = {
        "junction_straight": (forward + math.pi / 2, forward - math.pi / 2),
        "junction_left": (forward - math.pi / 2, forward),
        "junction_right": (forward + math.pi / 2, forward),
    }[piece.kind]
    count = math.ceil(params.junction_arm_m / params.sample_spacing_m) + 1
    along = np.linspace(0.0, params.junction_arm_m, count)
    arms = []
    for direction in directions:
        unit = np.array([math.cos(direction), math.sin(direction)])
        center = np.asarray(piece.center) + along[:, None] * unit
        markings = along > road_width / 2 + params.lane_width_m / 2  # no paint inside the crossing
        arms.append(Road(center, np.full(count, direction), road_width, markings))
    return arms


# ---------------------------------------------------------------------------------------------
# Traffic and the light
# ---------------------------------------------------------------------------------------------


def _light_phases(mode: str, rng: np.random.Generator, params: WorldParams, red_s: float | None):
    if mode == "red":
        return ((LIGHT_RED, _FOREVER_S),), 0.0
    if mode == "green":
        return ((LIGHT_GREEN, _FOREVER_S),), 0.0
    if mode == "red_then_green":
        red = red_s if red_s is not None else _uniform(rng, params.red_s)
        return ((LIGHT_RED, red), (LIGHT_GREEN, _FOREVER_S)), 0.0
    phases = (
        (LIGHT_GREEN, _uniform(rng, params.green_s)),
        (LIGHT_YELLOW, params.yellow_s),
        (LIGHT_RED, _uniform(rng, params.red_s)),
    )
    return phases, float(rng.uniform(0.0, sum(d for _, d in phases)))


def _place_light(
    rng: np.random.Generator, mode: str, distance: float | None, red_s: float | None,
    ego_ref_s: float, ref: tuple, pieces: list[Piece], lane: Lane, params: WorldParams,
) -> TrafficLight:
    """Put a stop line + far-side pole on the ego lane: at a junction entry or mid-block."""
    center, heading, curvature, ref_s = ref
    stop_ref_s = None
    if distance is None:
        for piece in pieces:
            if piece.core_start is not None:
                ahead = piece.core_start - ego_ref_s
                if params.light_search_m[0] <= ahead <= params.light_search_m[1]:
                    stop_ref_s = piece.core_start
                    break
    if stop_ref_s is None:
        want = ego_ref_s + (distance if distance is not None else _uniform(rng, params.light_distance_m))
        stop_ref_s = want
        if distance is None:
            # Mid-block signals stand on straight road so the far-side pole stays off the road.
            bent = np.concatenate([[0], np.cumsum(np.abs(curvature) >= _MIN_CURVATURE)])
            window = int(params.light_straight_m / params.sample_spacing_m)
            ends = np.minimum(np.arange(len(ref_s)) + window, len(ref_s))
            straight_after = bent[ends] == bent[: len(ref_s)]
            candidates = np.nonzero(straight_after & (ref_s >= want))[0]
            if len(candidates):
                stop_ref_s = float(ref_s[candidates[0]])
    index = int(np.clip(np.searchsorted(ref_s, stop_ref_s), 0, len(ref_s) - 1))
    point, facing = center[index], float(heading[index])
    forward = np.array([math.cos(facing), math.sin(facing)])
    right = np.array([math.sin(facing), -math.cos(facing)])
    road_half = params.lane_width_m
    stop_line = np.stack([point, point + road_half * right])
    position = point + params.light_setback_m * forward + (road_half + params.light_side_m) * right
    phases, offset = _light_phases(mode, rng, params, red_s)
    stop_s = float(lane.s[index])  # the ego lane is sampled at the reference samples
    return TrafficLight(stop_s, stop_line, position, facing, phases, offset, mode)


def _random_vehicle_body(rng: np.random.Generator, params: WorldParams) -> tuple[float, float, int]:
    return (
        _uniform(rng, params.vehicle_length_m),
        _uniform(rng, params.vehicle_width_m),
        int(rng.integers(params.paint_count)),
    )


def curve_speeds(lane: Lane, params: WorldParams) -> np.ndarray:
    """Per-sample speed (N,) at which the lane's curvature gives ``lateral_accel_max``."""
    return np.sqrt(params.lateral_accel_max / np.maximum(np.abs(lane.curvature), _MIN_CURVATURE))


def curve_limits(lane: Lane, curve_speed: np.ndarray, s: float, speed: float,
                 params: WorldParams) -> tuple[float, float]:
    """Speed bound and braking need from the curves in the look-ahead.

    Returns ``(bound, braking)``: ``bound`` is the highest speed from which every curve ahead can
    be reached at its lateral-acceleration speed with ``comfort_decel``; ``braking`` is the
    constant deceleration (<= 0, m/s^2) that reaches the most demanding one exactly at its start.
    """
    first = min(int(np.searchsorted(lane.s, s)), len(lane.s) - 1)
    last = int(np.searchsorted(lane.s, s + params.curve_lookahead_m))
    ahead = slice(max(first - 1, 0), last + 1)
    distance = np.maximum(lane.s[ahead] - s, 0.0)
    limit = curve_speed[ahead]
    bound = float(np.sqrt(limit**2 + 2 * params.comfort_decel * distance).min())
    braking = float(((limit**2 - speed**2) / (2 * np.maximum(distance, params.sample_spacing_m))).min())
    return bound, min(braking, 0.0)


def _feasible_start(vehicle: Vehicle, lane: Lane, params: WorldParams) -> Vehicle:
    """Lower a start speed that could not make the curves ahead at ``comfort_decel``."""
    bound, _ = curve_limits(lane, curve_speeds(lane, params), vehicle.s, vehicle.speed, params)
    if vehicle.speed <= bound:
        return vehicle
    return dataclasses.replace(vehicle, speed=bound)


# ---------------------------------------------------------------------------------------------
# Building a world
# ---------------------------------------------------------------------------------------------

SCENARIO_KEYS = (
    "route",
    "first_piece_m",
    "ego_speed",
    "ego_cruise",
    "lead_vehicle",
    "lead_speed",
    "lead_gap_m",
    "oncoming",
    "traffic_light",
    "light_distance_m",
    "red_s",
    "lead_stop_at_s",
    "lead_stop_hold_s",
    "cross_traffic",
    "cross_arrival_s",
)
"""Keys of the ``scenario`` dict that :func:`build_world` understands (see its docstring)."""


def build_world(rng: np.random.Generator, duration_s: float, scenario: dict | None = None,
                params: WorldParams | None = None) -> World:
    """Draw a world from ``rng``; ``scenario`` forces features (all keys optional):

    * ``route``: list of :data:`PIECES` kinds laid out first (random pieces follow);
    * ``first_piece_m``: straight road between the ego and the first piece (m);
    * ``ego_speed`` / ``ego_cruise``: initial and desired ego speed (m/s);
    * ``lead_vehicle``: bool, a slower car ahead in the ego lane; ``lead_speed`` (m/s) and
      ``lead_gap_m`` (bumper to bumper) set it;
    * ``oncoming``: number of oncoming vehicles;
    * ``traffic_light``: False / True (= ``"cycle"``) / one of :data:`LIGHT_MODES`;
      ``light_distance_m`` puts its stop line that far ahead of the ego (else at the first
      junction in reach, else mid-block); ``red_s`` is the red time of ``red_then_green``;
    * ``lead_stop_at_s`` / ``lead_stop_hold_s``: the lead brakes to a stop at that time and
      stays stopped that long before it pulls away;
    * ``cross_traffic``: a vehicle on the crossing road of the first straight-through junction,
      timed to reach the conflict point ``cross_arrival_s`` seconds after the ego would reach the
      junction entry at its start speed (default 0.5: just after it, so the ego must wait); the
      ego yields to it.

    ``duration_s`` only sets how much road is laid out; the road that the ego can reach is the
    same for every duration.
    """
    params = params or WorldParams()
    scenario = dict(scenario or {})
    unknown = sorted(set(scenario) - set(SCENARIO_KEYS))
    if unknown:
        raise ValueError(f"unknown scenario keys {unknown}; known keys: {list(SCENARIO_KEYS)}")
    for kind in scenario.get("route", []):
        if kind not in PIECES:
            raise ValueError(f"unknown route piece {kind!r}; pieces are {list(PIECES)}")
    # Independent streams, so that e.g. laying out more road never changes the traffic.
    route_rng, ego_rng, traffic_rng, light_rng = (
        np.random.default_rng(int(s)) for s in rng.integers(0, 2**62, size=4)
    )

    ego_cruise = float(scenario.get("ego_cruise", _uniform(ego_rng, params.ego_cruise_mps)))
    from_rest = ego_rng.random() < params.ego_from_rest_prob
    ego_speed = float(scenario.get("ego_speed", 0.0 if from_rest else ego_cruise * _uniform(ego_rng, params.ego_start_fraction)))
    first_piece_m = float(scenario.get("first_piece_m", _uniform(route_rng, params.first_piece_m)))
    max_speed = max(ego_cruise, ego_speed, params.ego_cruise_mps[1])
    length_needed = params.lead_in_m + max(max_speed * duration_s + params.reach_margin_m, params.min_road_ahead_m)
    builder, pieces = _build_route(route_rng, scenario.get("route"), length_needed, first_piece_m, params)
    center, heading, curvature, ref_s = builder.arrays()
    half_lane = params.lane_width_m / 2
    ego_lane = _make_lane(center, heading, curvature, ref_s, -half_lane)
    oncoming_lane = _make_lane(center, heading, curvature, ref_s, half_lane).reversed()
    oncoming_forward_s = oncoming_lane.length - oncoming_lane.s[::-1]  # oncoming s at ref samples, forward

    # Road surfaces: the route (no markings inside junction cores) and the junction arms.
    markings = np.ones(len(ref_s), dtype=bool)
    arms: list[Road] = []
    for piece in pieces:
        if piece.core_start is not None:
            markings &= ~((ref_s >= piece.core_start) & (ref_s <= piece.core_end))
            arms.extend(_junction_arms(piece, params))
    roads = [Road(center, heading, 2 * params.lane_width_m, markings), *arms]
    arm_lanes = []
    for arm in arms:
        arm_lanes.append(offset_polyline(arm.center, arm.heading, -half_lane))
        arm_lanes.append(offset_polyline(arm.center, arm.heading, half_lane)[::-1])

    # Vehicles: the ego first, then a slow lead, then oncoming traffic.
    ego_ref_s = params.lead_in_m
    ego_s = float(np.interp(ego_ref_s, ref_s, ego_lane.s))
    vehicles = [Vehicle(0, ego_s, ego_speed, ego_cruise, params.ego_length_m, params.ego_width_m, 0, True)]
    lead = bool(scenario.get("lead_vehicle", traffic_rng.random() < params.lead_prob))
    lead_length, lead_width, lead_paint = _random_vehicle_body(traffic_rng, params)
    lead_speed = float(scenario.get("lead_speed", ego_cruise * _uniform(traffic_rng, params.lead_speed_fraction)))
    lead_gap = float(scenario.get("lead_gap_m", _uniform(traffic_rng, params.lead_gap_m)))
    if lead:
        lead_s = ego_s + lead_gap + (params.ego_length_m + lead_length) / 2
        stop_at = scenario.get("lead_stop_at_s")
        vehicles.append(Vehicle(0, lead_s, lead_speed, lead_speed, lead_length, lead_width, lead_paint, True,
                                None if stop_at is None else float(stop_at), float(scenario.get("lead_stop_hold_s", 0.0))))
    low, high = params.oncoming_count
    count = int(scenario.get("oncoming", traffic_rng.integers(low, high + 1)))
    starts = np.sort(traffic_rng.uniform(*params.oncoming_range_m, size=count))
    starts = starts + params.oncoming_spacing_m * np.arange(count)  # keep them apart
    for start in starts:
        length, width, paint = _random_vehicle_body(traffic_rng, params)
        cruise = _uniform(traffic_rng, params.oncoming_speed_mps)
        forward_s = float(np.interp(ego_ref_s + start, ref_s, oncoming_forward_s))
        vehicles.append(Vehicle(1, oncoming_lane.length - forward_s, cruise, cruise, length, width, paint, False))

    lanes = [ego_lane, oncoming_lane]
    crossings: list[Crossing] = []
    if scenario.get("cross_traffic"):
        crossing = _crossing_traffic(traffic_rng, pieces, ego_lane, ego_s, vehicles[0].speed,
                                     float(scenario.get("cross_arrival_s", 0.5)), (center, heading, curvature, ref_s), params)  # fmt: skip
        if crossing is not None:
            lane, conflict, vehicle = crossing
            lanes.append(lane)
            crossings.append(dataclasses.replace(conflict, lane=len(lanes) - 1))
            vehicles.append(dataclasses.replace(vehicle, lane=len(lanes) - 1))
    vehicles = [_feasible_start(vehicle, lanes[vehicle.lane], params) for vehicle in vehicles]

    light_choice = scenario.get("traffic_light", light_rng.random() < params.light_prob)
    light_mode = "cycle" if light_choice is True else (light_choice or None)
    if light_mode is not None and light_mode not in LIGHT_MODES:
        raise ValueError(f"traffic_light must be a bool or one of {LIGHT_MODES}, got {light_choice!r}")
    light = None
    if light_mode is not None:
        light = _place_light(
            light_rng, light_mode, scenario.get("light_distance_m"), scenario.get("red_s"), ego_ref_s,
            (center, heading, curvature, ref_s), pieces, ego_lane, params,
        )

    info = {
        "route": [piece.kind for piece in pieces[1:]],
        "lead_vehicle": lead,
        "traffic_light": light is not None,
        "traffic_light_mode": light.mode if light is not None else None,
        "ego_cruise_mps": round(ego_cruise, 3),
        "ego_start_speed_mps": round(vehicles[0].speed, 3),
        "lead_speed_mps": round(lead_speed, 3) if lead else None,
        "oncoming": count,
        "cross_traffic": bool(crossings),
        "lead_stop_at_s": vehicles[1].stop_at_s if lead else None,
    }
    return World(roads, lanes, arm_lanes, pieces, vehicles, light, ref_s, info, crossings)


def _crossing_traffic(
    rng: np.random.Generator, pieces: list[Piece], ego_lane: Lane, ego_s: float, ego_speed: float, delay_s: float,
    ref: tuple, params: WorldParams,
) -> tuple[Lane, Crossing, Vehicle] | None:
    """A vehicle crossing the first straight-through junction ahead, from the ego's right or left,
    reaching the conflict point ``delay_s`` after the ego would reach the junction entry at
    ``ego_speed``; None without such a junction."""
    center, heading, curvature, ref_s = ref
    junction = next((p for p in pieces if p.kind == "junction_straight" and p.core_start > float(ref_s[0])), None)
    if junction is None:
        return None
    forward = junction.entry_heading
    from_right = bool(rng.random() < 0.5)
    direction = forward + (math.pi / 2 if from_right else -math.pi / 2)  # the crossing vehicle's heading
    unit = np.array([math.cos(direction), math.sin(direction)])
    span = params.junction_arm_m
    along = np.arange(-span, span + 1e-9, params.sample_spacing_m)
    points = offset_polyline(np.asarray(junction.center) + along[:, None] * unit, np.full(len(along), direction),
                             -params.lane_width_m / 2)  # fmt: skip
    lane = Lane(points, along + span, np.full(len(along), direction), np.zeros(len(along)))
    # The conflict point: where the crossing lane passes the ego lane's centerline.
    ego_index = int(np.argmin(np.linalg.norm(ego_lane.points[:, None] - points[None], axis=2).min(axis=1)))
    cross_index = int(np.argmin(np.linalg.norm(points - ego_lane.points[ego_index], axis=1)))
    entry_index = int(np.clip(np.searchsorted(ref_s, junction.core_start), 0, len(ref_s) - 1))
    conflict = Crossing(-1, float(ego_lane.s[entry_index]), float(ego_lane.s[ego_index]), float(lane.s[cross_index]))
    speed = _uniform(rng, params.cross_speed_mps)
    arrival_s = max(0.5, (conflict.ego_s - ego_s) / max(ego_speed, 2.0) + delay_s)
    start = max(0.0, conflict.conflict_s - speed * arrival_s)
    length, width, paint = _random_vehicle_body(rng, params)
    return lane, conflict, Vehicle(-1, start, speed, speed, length, width, paint, False)
