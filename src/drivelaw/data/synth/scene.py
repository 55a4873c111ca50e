"""Entry point of the synthetic world: :func:`make_scene` turns a seed into one camera clip.

The clip's frames show exactly the road, traffic light and vehicles that drove the ego, and
``ego`` / ``agents`` / ``map`` are those same objects, so a model can only predict the ego's
future from what the camera sees (curves, slow leads, red lights, junction turns).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from drivelaw.data.schema import SYNTHETIC_EGO, EgoShape
from drivelaw.data.synth.dynamics import simulate
from drivelaw.data.synth.events import EventMix, detect_events, event_scenario
from drivelaw.data.synth.render import VARIANTS, WEATHERS, Camera, Renderer, RenderParams, make_look
from drivelaw.data.synth.world import SCENARIO_KEYS, World, WorldParams, build_world

LOOK_KEYS = ("variant", "weather")
"""Scenario keys that choose the picture only; see :func:`make_scene`."""
MAP_TOLERANCE_M = 0.01
"""The exported map's polylines keep the world's points to within this (Douglas-Peucker,
``shapely.simplify``): straight stretches keep their ends only, so a map holds about a tenth of
the world's 0.5 m samples, and its JSON, its checks and the metrics' geometry cost that much less."""


@dataclass(frozen=True)
class SyntheticScene:
    """One synthetic clip of ``T`` frames.

    ``frames`` uint8 [T, H, W, 3] RGB; ``ego`` float32 [T, 8]: x, y, yaw (world; m, rad), vx, vy,
    ax, ay (ego frame; m/s, m/s^2), yaw_rate (rad/s); ``agents`` float32 [T, A, 8]: valid, x, y,
    yaw, length, width, vx, vy (world), A >= 1; ``map``: JSON-ready drivable-area polygons, lane
    centerlines, stop lines and traffic lights with per-frame states (0 red, 1 yellow, 2 green);
    ``camera``: name, intrinsics (pixels), height_m, pitch_rad, forward_m (ahead of the ego
    reference point); ``info``: JSON-ready scene descriptors; ``ego_shape``: the ego car's box
    (the world places it by its centre, so the pose is the box centre).
    """

    frames: np.ndarray
    ego: np.ndarray
    agents: np.ndarray
    map: dict
    camera: dict
    info: dict
    events: list = None  # type: ignore[assignment]
    """``[{"kind", "t0"}]``: when the ego's motion changed and why (:mod:`drivelaw.data.synth.events`)."""
    ego_shape: EgoShape = SYNTHETIC_EGO
    object_labels: np.ndarray | None = None
    """uint8 [T, H, W] when asked for (``make_scene(object_labels=True)``): per pixel, the index + 1
    in :data:`~drivelaw.data.synth.render.OBJECT_CLASSES` of the vehicle, signal or stop line it
    shows, else 0 (``Renderer.render_with_labels``)."""


@dataclass(frozen=True)
class LookParams:
    """How often each picture variant is drawn for random scenes."""

    variant_weights: tuple[float, ...] = (0.55, 0.2, 0.25)
    """Probabilities of ``day``, ``dusk``, ``night``."""
    weather_weights: tuple[float, ...] = (0.6, 0.2, 0.2)
    """Probabilities of ``clear``, ``fog``, ``rain``."""


def make_scene(
    seed: int,
    num_frames: int,
    fps: float,
    width: int,
    height: int,
    *,
    scenario: dict | None = None,
    world_params: WorldParams | None = None,
    render_params: RenderParams | None = None,
    look_params: LookParams | None = None,
    events: EventMix | None = None,
    object_labels: bool = False,
    drawn_frames: int | None = None,
) -> SyntheticScene:
    """Build, drive and render one clip, deterministically from ``seed``.

    ``scenario`` (optional) forces features instead of drawing them; every key is optional:
    ``route`` (list of piece kinds from :data:`drivelaw.data.synth.world.PIECES`, e.g.
    ``["straight", "sharp_left", "junction_right"]``), ``first_piece_m``, ``ego_speed``,
    ``ego_cruise``, ``lead_vehicle``, ``lead_speed``, ``lead_gap_m``, ``oncoming``,
    ``traffic_light`` (False, True, ``"cycle"``, ``"red"``, ``"green"``, ``"red_then_green"``),
    ``light_distance_m``, ``red_s`` (see :func:`~drivelaw.data.synth.world.build_world`), and
    ``variant`` (``day``/``dusk``/``night``) and ``weather`` (``clear``/``fog``/``rain``), which
    change the picture only. The dynamics do not depend on ``width``/``height``.

    ``events`` (default :class:`~drivelaw.data.synth.events.EventMix`) builds a share of the
    scenes around one event whose effect only the camera shows (its scenario keys come first,
    ``scenario`` overrides them); every scene reports the events that happened in it.
    ``object_labels`` also returns which object each pixel of each frame shows.
    ``drawn_frames`` (default: all) draws only the first frames; the others stay black (label 0).
    The drawn frames, the dynamics and everything else are the same as when all are drawn.
    """
    if num_frames < 1 or fps <= 0 or width < 1 or height < 1:
        raise ValueError(f"need num_frames, fps, width, height > 0; got {num_frames}, {fps}, {width}, {height}")
    drawn_frames = num_frames if drawn_frames is None else drawn_frames
    if not 1 <= drawn_frames <= num_frames:
        raise ValueError(f"drawn_frames={drawn_frames} must be between 1 and num_frames={num_frames}")
    scenario = dict(scenario or {})
    unknown = sorted(set(scenario) - set(SCENARIO_KEYS) - set(LOOK_KEYS))
    if unknown:
        raise ValueError(f"unknown scenario keys {unknown}; known: {list(SCENARIO_KEYS + LOOK_KEYS)}")
    world_params = world_params or WorldParams()
    render_params = render_params or RenderParams()
    look_params = look_params or LookParams()

    rng = np.random.default_rng(seed)
    world_seed, look_seed, render_seed = (int(s) for s in rng.integers(0, 2**62, size=3))
    events = EventMix() if events is None else events
    event_rng = np.random.default_rng([seed, 1])  # its own stream: the other draws stay as they were
    staged = events.draw(event_rng)
    if staged is not None:
        scenario = {**event_scenario(staged, event_rng, events), **scenario}
    world_scenario = {key: value for key, value in scenario.items() if key in SCENARIO_KEYS}
    world = build_world(np.random.default_rng(world_seed), num_frames / fps, world_scenario, world_params)
    trajectory = simulate(world, num_frames, fps, world_params)

    look_rng = np.random.default_rng(look_seed)
    variant = str(look_rng.choice(VARIANTS, p=_normalized(look_params.variant_weights)))
    weather = str(look_rng.choice(WEATHERS, p=_normalized(look_params.weather_weights)))
    look = make_look(scenario.get("variant", variant), scenario.get("weather", weather))

    camera = Camera.create(width, height, render_params)
    renderer = Renderer(world.roads, world.light, camera, look, render_params, seed=render_seed)
    paints = [vehicle.paint for vehicle in world.vehicles[1:]] or [0]
    frames = np.zeros((num_frames, height, width, 3), dtype=np.uint8)
    labels = np.zeros((num_frames, height, width), dtype=np.uint8) if object_labels else None
    for frame in range(drawn_frames):
        args = (trajectory.ego[frame], trajectory.agents[frame], paints, trajectory.agent_accel[frame],
                int(trajectory.light_states[frame]), frame)
        if object_labels:
            frames[frame], labels[frame] = renderer.render_with_labels(*args)
        else:
            frames[frame] = renderer.render(*args)

    reached = world.pieces_reached(trajectory.ego[-1, :2].astype(np.float64), world_params.curve_lookahead_m)
    info = {
        **world.info,
        "route": [piece.kind for piece in reached],
        "variant": look.variant,
        "weather": look.weather,
        "event_scenario": staged,
    }
    camera_dict = {
        "name": "CAM_FRONT",
        "intrinsics": [[round(v, 6) for v in row] for row in camera.intrinsics()],
        "height_m": camera.height_m,
        "pitch_rad": camera.pitch_rad,
        "forward_m": camera.forward_m,
    }
    return SyntheticScene(
        frames=frames,
        ego=trajectory.ego,
        agents=trajectory.agents,
        map=_map_dict(world, trajectory.light_states),
        camera=camera_dict,
        info=info,
        events=detect_events(trajectory, fps),
        ego_shape=EgoShape(world_params.ego_length_m, world_params.ego_width_m, 0.0),
        object_labels=labels,
    )


# ---------------------------------------------------------------------------------------------
# Map export
# ---------------------------------------------------------------------------------------------


def _normalized(weights: tuple[float, ...]) -> np.ndarray:
    weights = np.asarray(weights, dtype=np.float64)
    return weights / weights.sum()


def _rounded(points: np.ndarray) -> list:
    return np.round(np.asarray(points, dtype=np.float64), 3).tolist()


def _simplified(points: np.ndarray) -> np.ndarray:
    """``[N, 2]`` polyline points within :data:`MAP_TOLERANCE_M` of the polyline, its ends kept."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 3:
        return points
    # Douglas-Peucker itself: the topology-preserving variant is 15x slower, and one polyline has no
    # other to cross.
    return shapely.get_coordinates(shapely.simplify(shapely.LineString(points), MAP_TOLERANCE_M, preserve_topology=False))


def _map_dict(world: World, light_states: np.ndarray) -> dict:
    """The map that drove the clip, world metres rounded to millimetres, its polylines simplified
    (:data:`MAP_TOLERANCE_M`; a polygon's two edges each on its own, so its corners stay)."""
    route, *arms = world.roads
    left_edge, right_edge = route.edges()
    drivable = []
    for piece in world.pieces:
        index = np.nonzero((world.reference_s >= piece.s_start) & (world.reference_s <= piece.s_end))[0]
        drivable.append(_rounded(np.concatenate([_simplified(left_edge[index]), _simplified(right_edge[index][::-1])])))
    for arm in arms:
        arm_left, arm_right = arm.edges()
        drivable.append(_rounded(np.concatenate([_simplified(arm_left), _simplified(arm_right[::-1])])))
    lanes = [lane.points for lane in world.lanes] + list(world.arm_lanes)
    lights, stop_lines = [], []
    if world.light is not None:
        stop_lines.append(_rounded(world.light.stop_line))
        lights.append({"position": _rounded(world.light.position), "states": [int(s) for s in light_states]})
    return {
        "drivable_area": drivable,
        "lane_centerlines": [_rounded(_simplified(points)) for points in lanes],
        "stop_lines": stop_lines,
        "traffic_lights": lights,
    }
