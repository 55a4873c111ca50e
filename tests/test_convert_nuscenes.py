"""nuScenes converter on a tiny dataset written in the real on-disk layout (JSON tables in shuffled
row order, CAM_FRONT keyframes and sweeps, a v1.3 map expansion)."""

from __future__ import annotations

import importlib.util
import json
import math
import pickle
import random

import cv2
import numpy as np
import pytest
import shapely

from drivelaw.data.clip import parse_clip
from drivelaw.data.convert.common import DatasetError, EncodeOptions, RawClip, Skip, run_conversion
from drivelaw.data.convert.nuscenes import (
    HOLD_S,
    TABLES,
    NuScenesConverter,
    Track,
    _hole_free,
    agents_at,
    discretize_arcline,
    load_splits,
)
from drivelaw.data.inspect_shards import inspect_shards
from drivelaw.data.pipeline import read_shard
from drivelaw.data.schema import AGENT, EGO

T0 = 1532402927612460  # a nuScenes-like Unix time stamp (us)
SPEED, KEYFRAMES, SWEEPS = 5.0, 5, 5  # 5 keyframes 0.5 s apart, 5 sweeps between: 25 frames, 2 s
SCENES = {
    # name: (location, ego start x, y, heading)
    "scene-0061": ("singapore-onenorth", 600.0, 1600.0, 0.3),
    "scene-0103": ("boston-seaport", 300.0, 1100.0, -2.0),
}
CAR = dict(size=[1.8, 4.5, 1.5], yaw=0.1, speed=2.0)  # moves +x, annotated at every keyframe
PEDESTRIAN = dict(size=[0.6, 0.7, 1.8], yaw=math.pi / 2, speed=1.0)  # moves +y, keyframes 2 and 3
LIDAR_FORWARD_M = (0.943713, 0.985793)  # LIDAR_TOP's x in the ego frame on nuScenes' two cars, by scene index


def _quaternion(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _ego_xy(name: str, t_us: int) -> tuple[float, float]:
    _, x0, y0, heading = SCENES[name]
    tau = (t_us - _scene_t0(name)) / 1e6
    return x0 + SPEED * math.cos(heading) * tau, y0 + SPEED * math.sin(heading) * tau


def _scene_t0(name: str) -> int:
    return T0 + (sorted(SCENES).index(name) if name in SCENES else 0) * 100_000_000


def _frame_times(name: str) -> list[int]:
    return [_scene_t0(name) + round(i * 1e6 / 12) for i in range((KEYFRAMES - 1) * (SWEEPS + 1) + 1)]


def _sample_time(name: str, k: int) -> int:
    return _frame_times(name)[k * (SWEEPS + 1)] + 4_000  # the lidar sweep, 4 ms after the image


def _brightness(i: int) -> int:
    return 20 + 8 * i


def _link(rows: list[dict]) -> None:
    for a, b in zip(rows, rows[1:]):
        a["next"], b["prev"] = b["token"], a["token"]


def write_nuscenes(root, version="v1.0-mini", names=tuple(SCENES), annotations=True, expansion=True):
    """A nuScenes root with ``names`` (ego on a straight line at SPEED), rows shuffled."""
    tables = {name: [] for name in (*TABLES, "map", "attribute", "visibility")}
    tables["sensor"] = [
        {"token": "sensor-cam-front", "channel": "CAM_FRONT", "modality": "camera"},
        {"token": "sensor-cam-back", "channel": "CAM_BACK", "modality": "camera"},
        {"token": "sensor-lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
    ]
    tables["category"] = [
        {"token": "cat-car", "name": "vehicle.car", "description": "", "index": 17},
        {"token": "cat-ped", "name": "human.pedestrian.adult", "description": "", "index": 2},
    ]
    for folder in ("samples/CAM_FRONT", "sweeps/CAM_FRONT", "samples/CAM_BACK", "sweeps/CAM_BACK"):
        (root / folder).mkdir(parents=True, exist_ok=True)
    for s, name in enumerate(names):
        location = SCENES.get(name, SCENES["scene-0061"])[0]
        logfile = f"n015-2018-07-24-11-2{s}-45+0800"
        tables["log"].append(
            {
                "token": f"log-{s}",
                "logfile": logfile,
                "vehicle": "n015",
                "date_captured": "2018-07-24",
                "location": location,
            }
        )
        tables["map"].append(
            {
                "token": f"map-{s}",
                "log_tokens": [f"log-{s}"],
                "category": "semantic_prior",
                "filename": f"maps/{s}.png",
            }
        )
        for sensor, intrinsic, translation in (
            ("cam-front", [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]], [1.70, 0.016, 1.51]),
            ("cam-back", [[809.2, 0.0, 829.2], [0.0, 809.2, 481.8], [0.0, 0.0, 1.0]], [1.70, 0.016, 1.51]),
            ("lidar", [], [LIDAR_FORWARD_M[s % 2], 0.0, 1.84]),
        ):
            tables["calibrated_sensor"].append(
                {
                    "token": f"cs-{s}-{sensor}",
                    "sensor_token": f"sensor-{sensor}",
                    "translation": translation,
                    "rotation": [0.4998, -0.5030, 0.4997, -0.4969],
                    "camera_intrinsic": intrinsic,
                }
            )
        samples = [
            {
                "token": f"sample-{s}-{k}",
                "timestamp": _sample_time(name, k),
                "scene_token": f"scene-{s}",
                "prev": "",
                "next": "",
            }
            for k in range(KEYFRAMES)
        ]
        _link(samples)
        tables["sample"] += samples
        tables["scene"].append(
            {
                "token": f"scene-{s}",
                "name": name,
                "description": "Wait at intersection, peds",
                "log_token": f"log-{s}",
                "nbr_samples": KEYFRAMES,
                "first_sample_token": samples[0]["token"],
                "last_sample_token": samples[-1]["token"],
            }
        )
        _, _, _, heading = SCENES.get(name, SCENES["scene-0061"])
        for channel, sensor in (("CAM_FRONT", "cam-front"), ("CAM_BACK", "cam-back")):
            rows = []
            for i, t in enumerate(_frame_times(name)):
                key_frame = i % (SWEEPS + 1) == 0
                folder = "samples" if key_frame else "sweeps"
                filename = f"{folder}/{channel}/{logfile}__{channel}__{t}.jpg"
                image = np.full(
                    (32, 64, 3), _brightness(i) if channel == "CAM_FRONT" else 255 - _brightness(i), np.uint8
                )
                cv2.imwrite(str(root / filename), image)
                x, y = _ego_xy(name, t) if name in SCENES else (0.0, 0.0)
                tables["ego_pose"].append(
                    {
                        "token": f"ep-{s}-{channel}-{i}",
                        "translation": [x, y, 0.0],
                        "rotation": _quaternion(heading),
                        "timestamp": t,
                    }
                )
                rows.append({
                    "token": f"sd-{s}-{channel}-{i}", "sample_token": samples[math.ceil(i / (SWEEPS + 1))]["token"],
                    "ego_pose_token": f"ep-{s}-{channel}-{i}", "calibrated_sensor_token": f"cs-{s}-{sensor}",
                    "filename": filename, "fileformat": "jpg", "width": 64, "height": 32, "timestamp": t,
                    "is_key_frame": key_frame, "prev": "", "next": "",
                })  # fmt: skip
            _link(rows)
            tables["sample_data"] += rows
        lidar = []
        for k, sample in enumerate(samples):  # keyframe lidar only (its files are not needed)
            t = sample["timestamp"]
            x, y = _ego_xy(name, t) if name in SCENES else (0.0, 0.0)
            tables["ego_pose"].append(
                {
                    "token": f"ep-{s}-lidar-{k}",
                    "translation": [x, y, 0.0],
                    "rotation": _quaternion(heading),
                    "timestamp": t,
                }
            )
            lidar.append(
                {
                    "token": f"sd-{s}-lidar-{k}",
                    "sample_token": sample["token"],
                    "ego_pose_token": f"ep-{s}-lidar-{k}",
                    "calibrated_sensor_token": f"cs-{s}-lidar",
                    "filename": f"samples/LIDAR_TOP/{logfile}__LIDAR_TOP__{t}.pcd.bin",
                    "fileformat": "pcd",
                    "width": 0,
                    "height": 0,
                    "timestamp": t,
                    "is_key_frame": True,
                    "prev": "",
                    "next": "",
                }
            )
        _link(lidar)
        tables["sample_data"] += lidar
        if annotations and name in SCENES:
            _, x0, y0, _ = SCENES[name]
            for kind, agent, keys in (("car", CAR, range(KEYFRAMES)), ("ped", PEDESTRIAN, (2, 3))):
                rows = []
                for k in keys:
                    tau = (_sample_time(name, k) - _scene_t0(name)) / 1e6
                    xy = (
                        [x0 + 10 + agent["speed"] * tau, y0 + 3]
                        if kind == "car"
                        else [x0 + 5, y0 - 4 + agent["speed"] * tau]
                    )
                    rows.append({
                        "token": f"ann-{s}-{kind}-{k}", "sample_token": samples[k]["token"], "instance_token": f"inst-{s}-{kind}",
                        "attribute_tokens": [], "visibility_token": "4", "translation": [*xy, 1.0], "size": agent["size"],
                        "rotation": _quaternion(agent["yaw"]), "num_lidar_pts": 10, "num_radar_pts": 0, "prev": "", "next": "",
                    })  # fmt: skip
                _link(rows)
                tables["sample_annotation"] += rows
                tables["instance"].append(
                    {
                        "token": f"inst-{s}-{kind}",
                        "category_token": f"cat-{kind}",
                        "nbr_annotations": len(rows),
                        "first_annotation_token": rows[0]["token"],
                        "last_annotation_token": rows[-1]["token"],
                    }
                )

    rng = random.Random(0)
    (root / version).mkdir(parents=True, exist_ok=True)
    for table, rows in tables.items():
        rng.shuffle(rows)  # only the token links may give the order
        (root / version / f"{table}.json").write_text(json.dumps(rows, indent=0))
    if expansion:
        write_expansion(root / "maps" / "expansion" / "singapore-onenorth.json")
    return root


def write_expansion(path):
    """A v1.3 map expansion: a road with a traffic island around scene-0061, far-away extras."""
    nodes, polygons = [], []

    def polygon(token, corners, holes=()):
        names = []
        for ring in (corners, *holes):
            names.append([])
            for x, y in ring:
                nodes.append({"token": f"n{len(nodes)}", "x": x, "y": y})
                names[-1].append(nodes[-1]["token"])
        polygons.append(
            {
                "token": token,
                "exterior_node_tokens": names[0],
                "holes": [{"node_tokens": h} for h in names[1:]],
            }
        )

    polygon(
        "road",
        [(300, 1590), (900, 1590), (900, 1615), (300, 1615)],
        holes=[[(620, 1600), (624, 1600), (624, 1604), (620, 1604)]],
    )
    polygon("far", [(3000, 3000), (3010, 3000), (3010, 3010), (3000, 3010)])
    polygon("lane-poly", [(300, 1600), (900, 1600), (900, 1604), (300, 1604)])
    layers = {
        "version": "1.3", "canvas_edge": [1585.6, 2025.0], "node": nodes, "polygon": polygons, "line": [],
        "drivable_area": [{"token": "da-0", "polygon_tokens": ["road", "far"]}],
        "lane": [
            {"token": "lane-main", "polygon_token": "lane-poly", "lane_type": "CAR"},
            {"token": "lane-far", "polygon_token": "far", "lane_type": "CAR"},
        ],
        "lane_connector": [{"token": "connector-left", "polygon_token": "lane-poly"}],
        "arcline_path_3": {
            "lane-main": [{"start_pose": [300.0, 1602.0, 0.0], "end_pose": [900.0, 1602.0, 0.0], "shape": "LSR", "radius": 999.999, "segment_length": [0.0, 600.0, 0.0]}],
            "lane-far": [{"start_pose": [3000.0, 3005.0, 0.0], "end_pose": [3020.0, 3005.0, 0.0], "shape": "LSR", "radius": 999.999, "segment_length": [0.0, 20.0, 0.0]}],
            "connector-left": [{"start_pose": [650.0, 1595.0, 0.0], "end_pose": [660.0, 1605.0, math.pi / 2], "shape": "LSL", "radius": 10.0, "segment_length": [5 * math.pi, 0.0, 0.0]}],
        },
        "connectivity": {}, "road_segment": [], "road_block": [], "ped_crossing": [], "walkway": [], "stop_line": [],
        "carpark_area": [], "road_divider": [], "lane_divider": [], "traffic_light": [],
    }  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(layers))


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    return write_nuscenes(tmp_path_factory.mktemp("nuscenes"))


@pytest.fixture(scope="module")
def converted(mini, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    report = run_conversion(
        NuScenesConverter(mini, version="v1.0-mini"),
        out,
        options=EncodeOptions("nuscenes", 8.0),
        progress=False,
    )
    samples = {}
    for shard in sorted(out.glob("*.tar")):
        for sample, _ in read_shard(str(shard)):
            samples[sample["__key__"]] = parse_clip(sample)
    return out, report, samples


def test_mini_converts_to_valid_shards_with_the_official_split(converted):
    out, report, samples = converted
    assert sorted(p.name for p in report.written) == ["train-nuscenes-000000.tar", "val-nuscenes-000000.tar"]
    assert report.skipped == [] and report.clips == {"train": 1, "val": 1}
    assert inspect_shards([str(out)], progress=False).ok
    train, val = samples["nuscenes-scene-0061"], samples["nuscenes-scene-0103"]
    assert (train.meta["split"], val.meta["split"]) == ("train", "val")  # mini_train / mini_val
    assert train.meta["scene_token"] == "scene-0" and train.meta["location"] == "singapore-onenorth"
    assert train.meta["camera"]["name"] == "CAM_FRONT" and train.meta["camera"]["intrinsics"][0][0] == 1266.4
    for clip, forward in ((train, LIDAR_FORWARD_M[0]), (val, LIDAR_FORWARD_M[1])):  # the ST-P3 / UniAD box, 0.5 m ahead of the LiDAR
        assert clip.meta["ego_shape"] == {"length": 4.084, "width": 1.85, "pose_to_center": pytest.approx(forward + 0.5)}


def test_frames_follow_the_token_links_at_12hz_resampled_to_8hz(converted):
    _, _, samples = converted
    clip = samples["nuscenes-scene-0061"]
    assert clip.meta["fps"] == 8.0 and clip.num_frames == 17  # 2 s
    query = clip.timestamps_us
    native = np.asarray(_frame_times("scene-0061"))
    np.testing.assert_array_equal(query, native[0] + np.round(np.arange(17) * 1e6 / 8).astype(np.int64))
    nearest = np.abs(query[:, None] - native[None, :]).argmin(axis=1)
    brightness = clip.frames().reshape(17, -1).mean(axis=1)
    # The front camera's frames (not CAM_BACK's), in time order, each the nearest native frame.
    np.testing.assert_allclose(brightness, [_brightness(i) for i in nearest], atol=4)


def test_ego_poses_and_velocities_match_the_constructed_path(converted):
    _, _, samples = converted
    for name, clip in samples.items():
        scene = name.removeprefix("nuscenes-")
        expected = np.array([_ego_xy(scene, int(t)) for t in clip.timestamps_us])
        np.testing.assert_allclose(clip.ego[:, [EGO["x"], EGO["y"]]], expected, atol=1e-3)
        np.testing.assert_allclose(clip.ego[:, EGO["yaw"]], SCENES[scene][3], atol=1e-5)
        np.testing.assert_allclose(clip.ego[:, EGO["vx"]], SPEED, atol=1e-3)
        np.testing.assert_allclose(clip.ego[:, [EGO["vy"], EGO["yaw_rate"]]], 0.0, atol=1e-3)


def test_agents_are_interpolated_keyframe_boxes(converted):
    _, _, samples = converted
    clip = samples["nuscenes-scene-0061"]
    assert clip.meta["agent_categories"] == ["vehicle.car", "human.pedestrian.adult"]  # first seen first
    agents = clip.agents
    assert agents.shape == (17, 2, 8)
    _, x0, y0, _ = SCENES["scene-0061"]
    # Boxes are placed at the output times (where the ego pose is interpolated), not at the
    # nearest native frame's (up to 25 ms off at 12 Hz -> 8 Hz).
    tau = (clip.timestamps_us - _scene_t0("scene-0061")) / 1e6
    native = np.asarray(_frame_times("scene-0061"))
    nearest = native[np.abs(clip.timestamps_us[:, None] - native[None, :]).argmin(axis=1)]
    assert np.abs(nearest - clip.timestamps_us).max() > 20_000
    np.testing.assert_array_equal(clip.meta["frame_timestamps_us"], nearest)

    car = agents[:, 0]
    first_sample = (_sample_time("scene-0061", 0) - _scene_t0("scene-0061")) / 1e6
    assert tau[0] < first_sample and car[:, AGENT["valid"]].all()  # 4 ms before the first box: held
    # Linear motion: interpolation and the velocity-moved hold are exact.
    np.testing.assert_allclose(car[:, AGENT["x"]], x0 + 10 + CAR["speed"] * tau, atol=1e-3)
    np.testing.assert_allclose(car[:, AGENT["y"]], y0 + 3, atol=1e-3)
    np.testing.assert_allclose(
        car[:, [AGENT["yaw"], AGENT["length"], AGENT["width"]]],
        np.broadcast_to([0.1, 4.5, 1.8], (17, 3)),
        atol=1e-5,
    )
    np.testing.assert_allclose(
        car[:, [AGENT["vx"], AGENT["vy"]]], np.broadcast_to([2.0, 0.0], (17, 2)), atol=1e-3
    )

    pedestrian = agents[:, 1]
    start, end = ((_sample_time("scene-0061", k) - _scene_t0("scene-0061")) / 1e6 for k in (2, 3))
    expect_valid = (tau >= start - HOLD_S) & (tau <= end + HOLD_S)
    np.testing.assert_array_equal(pedestrian[:, AGENT["valid"]], expect_valid.astype(np.float32))
    assert 0 < expect_valid.sum() < 17
    valid = expect_valid
    np.testing.assert_allclose(
        pedestrian[valid, AGENT["y"]], y0 - 4 + PEDESTRIAN["speed"] * tau[valid], atol=1e-3
    )
    np.testing.assert_allclose(pedestrian[valid, AGENT["length"]], 0.7, atol=1e-6)  # size is w, l, h
    np.testing.assert_allclose(pedestrian[valid, AGENT["vy"]], 1.0, atol=1e-3)
    assert (pedestrian[~valid] == 0).all()


def test_map_is_cropped_hole_free_drivable_area_and_lane_centerlines(converted):
    _, _, samples = converted
    assert samples["nuscenes-scene-0103"].map is None  # boston-seaport has no expansion file here
    map_data = samples["nuscenes-scene-0061"].map
    drivable = shapely.union_all([shapely.Polygon(ring) for ring in map_data["drivable_area"]])
    path = samples["nuscenes-scene-0061"].ego[:, :2]
    low, high = path.min(axis=0) - 100, path.max(axis=0) + 100
    assert math.isclose(drivable.area, (high[0] - low[0]) * 25 - 16, rel_tol=1e-3)  # the far polygon is out
    assert not drivable.contains(shapely.Point(622, 1602)) and drivable.contains(shapely.Point(622, 1610))
    lanes = [np.asarray(lane) for lane in map_data["lane_centerlines"]]
    assert len(lanes) == 2  # main lane and the connector, not the far lane
    np.testing.assert_allclose(lanes[0][[0, -1]], [[300, 1602], [900, 1602]], atol=1e-6)
    np.testing.assert_allclose(lanes[1][-1], [660, 1605], atol=1e-2)  # quarter circle to the left


def test_arcline_discretization_reaches_the_recorded_end_poses():
    # Two arcline_path_3 records of the nuScenes map expansion (quoted in the devkit's tests).
    left = {
        "start_pose": [391.7142849867393, 1100.464077182952, 2.7365754617298705],
        "end_pose": [372.7733659833846, 1093.0160135871615, -2.000208580915862],
        "shape": "LSL",
        "radius": 14.473414516079979,
        "segment_length": [22.380622583127813, 0.18854612175175053, 0.0010839266609007578],
    }
    right = {
        "start_pose": [367.53376358458553, 1097.5300417399676, 1.1738120532326812],
        "end_pose": [392.24904359636037, 1112.5206834496375, -0.4033046016493182],
        "shape": "RSR",
        "radius": 16.890467008945414,
        "segment_length": [4.423187697943063e-05, 6.490596454713637, 26.63819259666578],
    }
    for record in (left, right):
        points = discretize_arcline(record)
        np.testing.assert_allclose(points[-1], record["end_pose"][:2], atol=1e-6)
        assert np.linalg.norm(np.diff(points, axis=0), axis=1).max() <= 1.0 + 1e-9


def test_agent_rule_holds_near_the_ends_and_not_across_long_gaps():
    # A box annotated at 0 s and at 2 s (a gap past 1.5 s): never interpolated across the gap.
    track = Track(
        "inst",
        "vehicle.car",
        np.array([0, 2_000_000]),
        np.array([[0, 0, 0, 4, 2, 1, 0], [2, 0, 0, 4, 2, 1, 0]], float),
    )
    agents = agents_at(np.array([-200_000, -300_000, 100_000, 1_000_000, 1_900_000]), [track])
    np.testing.assert_array_equal(agents[:, 0, AGENT["valid"]], [1, 0, 1, 0, 1])
    np.testing.assert_allclose(agents[[0, 2, 4], 0, AGENT["x"]], [-0.2, 0.1, 1.9], atol=1e-6)  # moved by vx


def test_trainval_and_test_splits_by_scene_name(tmp_path):
    splits = load_splits()
    assert len(splits["val"]) == 150 and len(splits["mini_train"]) == 8 and len(splits["mini_val"]) == 2
    names = ("scene-0003", "scene-0001", "scene-9999")  # val, train, in no list (-> train)
    trainval = write_nuscenes(tmp_path / "trainval", "v1.0-trainval", names, expansion=False)
    units = NuScenesConverter(trainval).units(None)
    assert {u.name: u.split for u in units} == {
        "scene-0003": "val",
        "scene-0001": "train",
        "scene-9999": "train",
    }
    assert [u.name for u in NuScenesConverter(trainval).units("val")] == ["scene-0003"]
    with pytest.raises(DatasetError, match="no test scenes"):
        NuScenesConverter(trainval).units("test")

    test = write_nuscenes(tmp_path / "test", "v1.0-test", ("scene-0077",), annotations=False, expansion=False)
    converter = NuScenesConverter(test, version="v1.0-test")
    (unit,) = converter.units(None)
    (clip,) = converter.clips(unit)
    assert (
        unit.split == "test" and isinstance(clip, RawClip) and clip.agents is None and clip.map_data is None
    )


def test_missing_root_and_wrong_version_are_named(mini, tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        NuScenesConverter(tmp_path / "nope")
    with pytest.raises(DatasetError, match=r"v1.0-trainval not found; version folders there: v1.0-mini"):
        NuScenesConverter(mini).units(None)
    with pytest.raises(DatasetError, match="pass its parent folder"):
        NuScenesConverter(mini / "v1.0-mini").units(None)


def test_half_downloaded_dataset_is_named(tmp_path):
    root = write_nuscenes(tmp_path / "ns", names=("scene-0061",), expansion=False)
    (root / "v1.0-mini" / "ego_pose.json").unlink()
    with pytest.raises(DatasetError, match=r"half-downloaded: .*v1.0-mini/ego_pose.json missing"):
        NuScenesConverter(root, version="v1.0-mini").units(None)


def test_missing_sweeps_needs_them_or_keyframes_only(tmp_path):
    root = write_nuscenes(tmp_path / "ns", names=("scene-0061",), expansion=False)
    for path in (root / "sweeps" / "CAM_FRONT").iterdir():
        path.unlink()
    (root / "sweeps" / "CAM_FRONT").rmdir()
    with pytest.raises(DatasetError, match=r"sweeps/CAM_FRONT missing.*--keyframes-only"):
        NuScenesConverter(root, version="v1.0-mini").units(None)
    converter = NuScenesConverter(root, version="v1.0-mini", keyframes_only=True)
    # The default 8 Hz is refused once, up front, naming the fix (it was a skip per scene).
    with pytest.raises(DatasetError, match=r"--keyframes-only keeps the 2 Hz keyframes.*pass --fps 2"):
        run_conversion(converter, tmp_path / "out", options=EncodeOptions("nuscenes", 8.0), progress=False)
    assert not (tmp_path / "out" / "convert-nuscenes.manifest.json").exists()
    report = run_conversion(
        converter, tmp_path / "out", options=EncodeOptions("nuscenes", 2.0), progress=False
    )
    ((sample, _),) = read_shard(str(report.written[0]))
    clip = parse_clip(sample)
    assert clip.num_frames == KEYFRAMES
    np.testing.assert_allclose(
        clip.frames().reshape(KEYFRAMES, -1).mean(axis=1),
        [_brightness(6 * k) for k in range(KEYFRAMES)],
        atol=4,
    )


def test_a_scene_with_missing_images_is_skipped_not_fatal(tmp_path):
    root = write_nuscenes(tmp_path / "ns", expansion=False)
    next((root / "sweeps" / "CAM_FRONT").glob("*-11-21-45*")).unlink()  # one sweep of scene-0103
    converter = NuScenesConverter(root, version="v1.0-mini")
    clips = [clip for unit in converter.units(None) for clip in converter.clips(unit)]
    skipped = [c for c in clips if isinstance(c, Skip)]
    assert [c.key for c in skipped] == [
        "nuscenes-scene-0103"
    ] and "1 of 25 CAM_FRONT images missing" in skipped[0].reason
    report = run_conversion(
        converter, tmp_path / "out", options=EncodeOptions("nuscenes", 8.0), progress=False
    )
    assert (report.clips["train"], report.clips["val"]) == (1, 0) and report.skipped[0][
        0
    ] == "nuscenes-scene-0103"


def test_a_broken_token_link_skips_only_its_scene(tmp_path):
    root = write_nuscenes(tmp_path / "ns", expansion=False)
    table = root / "v1.0-mini" / "sample_data.json"
    table.write_text(
        json.dumps([r for r in json.loads(table.read_text()) if r["token"] != "sd-0-CAM_FRONT-3"])
    )
    converter = pickle.loads(pickle.dumps(NuScenesConverter(root, version="v1.0-mini")))  # workers get a copy
    units = pickle.loads(pickle.dumps(converter.units(None)))
    clips = {unit.name: next(iter(converter.clips(unit))) for unit in units}
    assert isinstance(clips["scene-0061"], Skip) and "broken token links" in clips["scene-0061"].reason
    assert isinstance(clips["scene-0103"], RawClip) and len(clips["scene-0103"].frames) == 25


def test_holes_are_cut_open_without_changing_the_area():
    holes = [[(x, 2), (x + 1, 2), (x + 1, 3), (x, 3)] for x in (2, 5, 8)]
    polygon = shapely.Polygon([(0, 0), (12, 0), (12, 6), (0, 6)], holes)
    pieces = _hole_free(polygon)
    assert all(not piece.interiors for piece in pieces)
    assert math.isclose(shapely.union_all(pieces).area, 72 - 3) and math.isclose(
        sum(p.area for p in pieces), 69
    )


CONVERTER_MODULES = ("nuscenes", "nuplan", "navsim", "opendv")


@pytest.mark.skipif(
    not all(importlib.util.find_spec(f"drivelaw.data.convert.{name}") for name in CONVERTER_MODULES),
    reason="the CLI imports all four converter modules",
)
def test_cli_converts_and_inspects(mini, tmp_path, capsys):
    from drivelaw.commands.main import main

    out = tmp_path / "out"
    convert = ["data", "convert", "nuscenes", "--root", str(mini), "--out", str(out)]
    assert main([*convert, "--version", "v1.0-mini", "--split", "val"]) == 0
    assert [p.name for p in out.glob("*.tar")] == ["val-nuscenes-000000.tar"]
    assert main(convert) == 2  # the default version v1.0-trainval is not there
    assert "version folders there: v1.0-mini" in capsys.readouterr().err
