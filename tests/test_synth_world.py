"""Tests of the synthetic driving world: contract, determinism, kinematics and causality."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from drivelaw.data.schema import AGENT, EGO, validate_arrays, validate_map
from drivelaw.data.synth import SyntheticScene, make_scene
from drivelaw.data.synth.render import Camera, Renderer, RenderParams, make_look
from drivelaw.data.synth.scene import MAP_TOLERANCE_M, _map_dict
from drivelaw.data.synth.world import PIECES, WorldParams, build_world

PARAMS = WorldParams()
FREE_ROAD = {"lead_vehicle": False, "traffic_light": False, "oncoming": 0}


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _scene(seed: int = 0, num_frames: int = 25, fps: float = 2.0, size=(64, 32), **scenario) -> SyntheticScene:
    return make_scene(seed, num_frames, fps, size[0], size[1], scenario=scenario or None)


# ---------------------------------------------------------------------------------------------
# Contract and determinism
# ---------------------------------------------------------------------------------------------


def test_same_seed_same_scene_and_different_seeds_differ():
    first, second = _scene(5, 12, 4.0), _scene(5, 12, 4.0)
    assert np.array_equal(first.frames, second.frames)
    assert np.array_equal(first.ego, second.ego)
    assert np.array_equal(first.agents, second.agents)
    assert first.map == second.map and first.info == second.info and first.camera == second.camera
    other = _scene(6, 12, 4.0)
    assert not np.array_equal(first.ego, other.ego)
    assert not np.array_equal(first.frames, other.frames)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shapes_dtypes_and_json(seed):
    scene = _scene(seed, 9, 4.0, size=(65, 33))
    assert scene.frames.dtype == np.uint8 and scene.frames.shape == (9, 33, 65, 3)
    assert scene.ego.dtype == np.float32 and scene.ego.shape == (9, len(EGO))
    assert scene.agents.dtype == np.float32 and scene.agents.ndim == 3
    assert scene.agents.shape[0] == 9 and scene.agents.shape[1] >= 1 and scene.agents.shape[2] == len(AGENT)
    assert np.isfinite(scene.ego).all() and np.isfinite(scene.agents).all()
    assert set(np.unique(scene.agents[..., AGENT["valid"]])) <= {0.0, 1.0}
    json.dumps(scene.map), json.dumps(scene.info), json.dumps(scene.camera)
    validate_arrays({"num_frames": 9}, scene.ego, scene.agents)
    validate_map(scene.map)
    assert set(scene.map) == {"drivable_area", "lane_centerlines", "stop_lines", "traffic_lights"}
    for light in scene.map["traffic_lights"]:
        assert len(light["states"]) == 9 and set(light["states"]) <= {0, 1, 2}
    intrinsics = np.array(scene.camera["intrinsics"])
    assert scene.camera["name"] == "CAM_FRONT" and intrinsics.shape == (3, 3)
    assert intrinsics[0, 2] == pytest.approx(65 / 2) and intrinsics[1, 2] == pytest.approx(33 / 2)
    assert np.abs(scene.ego[:, :2]).max() < 10_000


@pytest.mark.parametrize("route", [["straight", "sharp_left", "curve_right"], ["straight", "junction_left"]])
def test_the_exported_map_is_the_worlds_to_a_centimetre_in_far_fewer_points(route):
    world = build_world(np.random.default_rng(3), 6.0, {"route": route}, PARAMS)
    exported = _map_dict(world, np.zeros(12, dtype=int))
    dense_lanes = [lane.points for lane in world.lanes] + list(world.arm_lanes)
    dense_edges = np.concatenate([edge for road in world.roads for edge in road.edges()])
    tolerance = MAP_TOLERANCE_M + 1e-3  # and the millimetre rounding
    for line, dense in zip(exported["lane_centerlines"], dense_lanes, strict=True):
        assert shapely.hausdorff_distance(shapely.LineString(line), shapely.LineString(dense)) <= tolerance
    boundaries = shapely.MultiLineString([shapely.LinearRing(polygon) for polygon in exported["drivable_area"]])
    assert shapely.distance(boundaries, shapely.points(dense_edges)).max() <= tolerance
    points = sum(len(item) for name in ("drivable_area", "lane_centerlines") for item in exported[name])
    assert points < 0.25 * (len(dense_edges) + sum(len(lane) for lane in dense_lanes))


def test_picture_and_size_do_not_change_dynamics():
    base = _scene(11, 10, 4.0, variant="day", weather="clear")
    for other in (_scene(11, 10, 4.0, variant="night", weather="fog"), _scene(11, 10, 4.0, size=(128, 64))):
        assert np.array_equal(base.ego, other.ego) and np.array_equal(base.agents, other.agents)
        assert base.map == other.map


def test_shorter_clip_is_a_prefix_of_a_longer_one():
    short, long = _scene(4, 8, 4.0), _scene(4, 16, 4.0)
    assert np.array_equal(short.ego, long.ego[:8])
    assert np.array_equal(short.agents, long.agents[:8])


def test_scenario_keys_are_checked():
    with pytest.raises(ValueError, match="unknown scenario keys"):
        _scene(0, 2, 2.0, flying_cars=True)
    with pytest.raises(ValueError, match="unknown route piece"):
        _scene(0, 2, 2.0, route=["loop"])


def test_random_worlds_vary():
    worlds = [build_world(np.random.default_rng(seed), 10.0) for seed in range(60)]
    kinds = {kind for world in worlds for kind in world.info["route"][:3]}
    assert kinds == set(PIECES)
    assert {w.info["lead_vehicle"] for w in worlds} == {True, False}
    assert {w.info["traffic_light"] for w in worlds} == {True, False}
    cruise = [w.info["ego_cruise_mps"] for w in worlds]
    assert min(cruise) < 7 and max(cruise) > 13
    assert any(w.info["ego_start_speed_mps"] == 0.0 for w in worlds)


# ---------------------------------------------------------------------------------------------
# Ego kinematics and map consistency
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 7])
def test_ego_columns_are_consistent(seed):
    fps = 5.0
    ego = _scene(seed, 25, fps, route=["junction_right", "sharp_left"]).ego.astype(np.float64)
    dt = 1.0 / fps
    speed, yaw_rate = ego[:, EGO["vx"]], ego[:, EGO["yaw_rate"]]
    moved = np.linalg.norm(np.diff(ego[:, :2], axis=0), axis=1) / dt
    low, high = np.minimum(speed[:-1], speed[1:]), np.maximum(speed[:-1], speed[1:])
    assert (moved > low * 0.97 - 0.1).all() and (moved < high + 0.1).all()
    turned = _wrap(np.diff(ego[:, EGO["yaw"]])) / dt
    low, high = np.minimum(yaw_rate[:-1], yaw_rate[1:]), np.maximum(yaw_rate[:-1], yaw_rate[1:])
    assert (turned > low - 0.03).all() and (turned < high + 0.03).all()
    assert np.abs(ego[:, EGO["vy"]]).max() == 0.0
    assert np.allclose(ego[:, EGO["ay"]], speed * yaw_rate, atol=1e-4)
    accelerated = np.diff(speed) / dt
    trapezoid = 0.5 * (ego[:-1, EGO["ax"]] + ego[1:, EGO["ax"]])
    assert np.abs(accelerated - trapezoid).mean() < 0.3


@pytest.mark.parametrize("seed", [0, 1, 5])
def test_vehicles_stay_on_lanes_and_road(seed):
    scene = _scene(seed, 25, 2.0)
    centerlines = shapely.MultiLineString(scene.map["lane_centerlines"])
    road = shapely.union_all([Polygon(polygon) for polygon in scene.map["drivable_area"]])
    ego_xy = scene.ego[:, :2].astype(np.float64)
    assert shapely.distance(centerlines, shapely.points(ego_xy)).max() < 0.5
    assert shapely.contains_xy(road, ego_xy[:, 0], ego_xy[:, 1]).all()
    valid = scene.agents[..., AGENT["valid"]] > 0
    agent_xy = scene.agents[..., [AGENT["x"], AGENT["y"]]][valid].astype(np.float64)
    assert shapely.contains_xy(road.buffer(0.05), agent_xy[:, 0], agent_xy[:, 1]).all()


# ---------------------------------------------------------------------------------------------
# Causality: what is drawn ahead decides what the ego does
# ---------------------------------------------------------------------------------------------

STRAIGHT_AHEAD = {**FREE_ROAD, "route": ["straight"], "first_piece_m": 200.0, "ego_speed": 12.0, "ego_cruise": 12.0}


def test_red_light_stops_the_ego_before_the_line_and_green_lets_it_pass():
    red = _scene(3, 25, 2.0, **{**STRAIGHT_AHEAD, "traffic_light": "red", "light_distance_m": 45.0})
    (stop_a, stop_b), = red.map["stop_lines"]
    middle = (np.asarray(stop_a) + np.asarray(stop_b)) / 2
    forward = np.array([math.cos(red.ego[0, EGO["yaw"]]), math.sin(red.ego[0, EGO["yaw"]])])
    ahead = (middle - red.ego[:, :2]) @ forward  # ego centre to stop line
    assert red.map["traffic_lights"][0]["states"] == [0] * 25
    assert (ahead > PARAMS.ego_length_m / 2).all()
    assert red.ego[-1, EGO["vx"]] < 0.2
    assert red.ego[:, EGO["ax"]].min() < -1.0

    green = _scene(3, 25, 2.0, **{**STRAIGHT_AHEAD, "traffic_light": "green", "light_distance_m": 45.0})
    assert ((middle - green.ego[:, :2]) @ forward).min() < -20.0
    assert green.ego[:, EGO["vx"]].min() > 11.0


def test_red_then_green_stops_then_goes():
    scene = _scene(3, 25, 2.0, **{**STRAIGHT_AHEAD, "traffic_light": "red_then_green", "red_s": 8.0,
                                  "light_distance_m": 30.0})
    states = np.array(scene.map["traffic_lights"][0]["states"])
    speed = scene.ego[:, EGO["vx"]]
    assert states[0] == 0 and states[-1] == 2
    assert speed[states == 0].min() < 0.5
    assert speed[-1] > speed[states == 0].min() + 2.0


def test_slow_lead_is_followed_at_a_safe_gap():
    scene = _scene(2, 25, 2.0, **{**STRAIGHT_AHEAD, "lead_vehicle": True, "lead_speed": 4.0, "lead_gap_m": 25.0})
    lead = scene.agents[:, 0]
    assert (lead[:, AGENT["valid"]] == 1).all()
    centre_distance = np.linalg.norm(lead[:, [AGENT["x"], AGENT["y"]]] - scene.ego[:, :2], axis=1)
    bumper_gap = centre_distance - (lead[:, AGENT["length"]] + PARAMS.ego_length_m) / 2
    lead_speed = np.linalg.norm(lead[:, [AGENT["vx"], AGENT["vy"]]], axis=1)
    assert bumper_gap.min() > PARAMS.min_gap_m * 0.75
    assert abs(scene.ego[-1, EGO["vx"]] - lead_speed[-1]) < 1.0
    free = _scene(2, 25, 2.0, **STRAIGHT_AHEAD)
    assert free.ego[:, EGO["vx"]].min() > 11.0


def test_sharp_curve_slows_the_ego_before_it():
    scene = _scene(1, 25, 4.0, **{**FREE_ROAD, "route": ["sharp_left"], "first_piece_m": 40.0,
                                  "ego_speed": 14.0, "ego_cruise": 14.0})
    ego = scene.ego
    in_curve = np.nonzero(np.abs(ego[:, EGO["yaw_rate"]]) > 0.05)[0]
    assert len(in_curve) > 0
    entry = in_curve[0]
    fastest_in_curve = math.sqrt(PARAMS.lateral_accel_max * (PARAMS.sharp_radius_m[1] + PARAMS.lane_width_m / 2))
    assert ego[entry, EGO["vx"]] < fastest_in_curve * 1.15
    assert ego[:entry, EGO["ax"]].min() < -1.0  # braking started on the straight
    assert ego[entry - 1, EGO["vx"]] < 14.0 - 3.0
    assert np.abs(ego[:, EGO["ay"]]).max() < PARAMS.lateral_accel_max * 1.3


@pytest.mark.parametrize("kind, turn", [("junction_left", math.pi / 2), ("junction_right", -math.pi / 2),
                                        ("junction_straight", 0.0)])
def test_junction_turns_as_the_route_says(kind, turn):
    scene = _scene(0, 25, 2.0, **{**FREE_ROAD, "route": [kind, "straight"], "first_piece_m": 5.0, "ego_speed": 10.0,
                                  "ego_cruise": 10.0})
    assert scene.info["route"][0] == kind
    change = _wrap(scene.ego[-1, EGO["yaw"]] - scene.ego[0, EGO["yaw"]])
    assert abs(change - turn) < 0.05
    if turn:
        assert scene.ego[:, EGO["vx"]].min() < 6.0  # slows for the turn


# ---------------------------------------------------------------------------------------------
# Pictures
# ---------------------------------------------------------------------------------------------


def test_frames_show_sky_above_grey_road():
    scene = _scene(0, 3, 2.0, size=(128, 64), **{**STRAIGHT_AHEAD, "variant": "day", "weather": "clear"})
    frame = scene.frames[0].astype(np.float64)
    sky, bottom = frame[:8].mean(axis=(0, 1)), frame[-8:, 48:80].mean(axis=(0, 1))
    assert sky[2] > sky[0] + 30  # blue sky
    assert np.abs(sky - bottom).sum() > 100
    assert bottom.max() - bottom.min() < 15 and 60 < bottom.mean() < 160  # grey asphalt
    assert frame.std(axis=(0, 1)).mean() > 10  # not a flat image


def test_night_is_darker_than_day_and_weather_changes_the_picture():
    looks = {
        (variant, weather): _scene(8, 3, 2.0, size=(64, 32), variant=variant, weather=weather).frames
        for variant, weather in (("day", "clear"), ("night", "clear"), ("day", "fog"), ("day", "rain"))
    }
    day = looks["day", "clear"].mean()
    assert looks["night", "clear"].mean() < 0.5 * day
    for key in (("day", "fog"), ("day", "rain")):
        assert np.abs(looks[key].astype(np.float64) - looks["day", "clear"]).mean() > 3.0


@pytest.mark.parametrize("size", [(3, 2), (97, 45), (256, 128)])
def test_renders_any_size(size):
    scene = _scene(9, 2, 2.0, size=size, lead_vehicle=True, traffic_light="cycle")
    assert scene.frames.shape == (2, size[1], size[0], 3)


def test_renderer_survives_objects_around_the_camera():
    world = build_world(np.random.default_rng(0), 5.0, {"traffic_light": "red", "light_distance_m": 3.0})
    ego = np.zeros(8, dtype=np.float32)
    ego[:3] = [*world.lanes[0].points[80], world.lanes[0].heading[80]]
    offsets = [(0.0, 0.0), (1.0, 0.5), (-3.0, 0.0), (0.5, 2.5), (0.2, -1.0), (2.0, 0.0)]
    agents = np.array([[1, ego[0] + dx, ego[1] + dy, 0.3, 4.5, 1.9, 0, 0] for dx, dy in offsets], np.float32)
    for variant, weather in (("day", "clear"), ("night", "rain")):
        renderer = Renderer(world.roads, world.light, Camera.create(64, 32, RenderParams()), make_look(variant, weather))
        frame = renderer.render(ego, agents, list(range(len(offsets))), np.full(len(offsets), -3.0), 0, 0)
        assert frame.shape == (32, 64, 3) and frame.dtype == np.uint8


def test_cycling_lights_show_every_state():
    worlds = [build_world(np.random.default_rng(seed), 5.0, {"traffic_light": "cycle"}) for seed in range(3)]
    for world in worlds:
        assert {world.light.state(t) for t in np.arange(0.0, 30.0, 0.25)} == {0, 1, 2}
