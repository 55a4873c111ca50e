"""The nuPlan converter on log databases written here in the real SQLite schema (BLOB tokens)."""

from __future__ import annotations

import importlib.util
import pickle
import sqlite3
from contextlib import closing
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivelaw.data.clip import parse_clip
from drivelaw.data.convert.common import DatasetError, EncodeOptions, Skip, run_conversion
from drivelaw.data.convert.nuplan import NuPlanConverter, clip_ranges, folder_split
from drivelaw.data.inspect_shards import inspect_shards
from drivelaw.data.pipeline import read_shard
from drivelaw.data.schema import AGENT, EGO

T0 = 1_620_857_889_651_124
"""First image time of every fixture log (Unix microseconds, as nuPlan stores them)."""

# The tables the converter reads, with the column names and types of the devkit's ORM
# (nuplan/database/nuplan_db_orm/*.py) and its minimal test database.
SCHEMA_SQL = """
CREATE TABLE log (token BLOB NOT NULL, vehicle_name VARCHAR(64), date VARCHAR(64), timestamp INTEGER,
    logfile VARCHAR(64), location VARCHAR(64), map_version VARCHAR(64), PRIMARY KEY (token));
CREATE TABLE camera (token BLOB NOT NULL, log_token BLOB NOT NULL, channel VARCHAR(64), model VARCHAR(64),
    translation BLOB, rotation BLOB, intrinsic BLOB, distortion BLOB, width INTEGER, height INTEGER,
    PRIMARY KEY (token));
CREATE TABLE ego_pose (token BLOB NOT NULL, timestamp INTEGER, x FLOAT, y FLOAT, z FLOAT, qw FLOAT, qx FLOAT,
    qy FLOAT, qz FLOAT, vx FLOAT, vy FLOAT, vz FLOAT, acceleration_x FLOAT, acceleration_y FLOAT,
    acceleration_z FLOAT, angular_rate_x FLOAT, angular_rate_y FLOAT, angular_rate_z FLOAT, epsg INTEGER,
    log_token BLOB NOT NULL, PRIMARY KEY (token));
CREATE TABLE image (token BLOB NOT NULL, next_token BLOB, prev_token BLOB, ego_pose_token BLOB NOT NULL,
    camera_token BLOB NOT NULL, filename_jpg VARCHAR(128), timestamp INTEGER, PRIMARY KEY (token));
CREATE TABLE lidar_pc (token BLOB NOT NULL, next_token BLOB, prev_token BLOB, ego_pose_token BLOB NOT NULL,
    lidar_token BLOB NOT NULL, scene_token BLOB, filename VARCHAR(128), timestamp INTEGER, PRIMARY KEY (token));
CREATE TABLE category (token BLOB NOT NULL, name VARCHAR(64), description TEXT, PRIMARY KEY (token));
CREATE TABLE track (token BLOB NOT NULL, category_token BLOB NOT NULL, width FLOAT, length FLOAT, height FLOAT,
    PRIMARY KEY (token));
CREATE TABLE lidar_box (token BLOB NOT NULL, lidar_pc_token BLOB NOT NULL, track_token BLOB NOT NULL,
    next_token BLOB, prev_token BLOB, x FLOAT, y FLOAT, z FLOAT, width FLOAT, length FLOAT, height FLOAT,
    vx FLOAT, vy FLOAT, vz FLOAT, yaw FLOAT, confidence FLOAT, PRIMARY KEY (token));
"""

# Ego motion of every fixture log, t in seconds since T0: poses linear in t, so the converter's
# linear interpolation at the 8 Hz times is exact. The measured ego-frame velocity and
# acceleration are deliberately not those of the path: they must be passed through as stored.
X0, Y0, VX_WORLD, VY_WORLD, YAW0, YAW_RATE = 100.0, 200.0, 5.0, 2.0, 0.3, 0.1
MEASURED = {"vx": 5.5, "vy": 0.25, "ax": 0.1, "ay": -0.2}


def ego_at(t_s):
    t_s = np.asarray(t_s, dtype=np.float64)
    return X0 + VX_WORLD * t_s, Y0 + VY_WORLD * t_s, YAW0 + YAW_RATE * t_s


def token(kind: int, index: int) -> bytes:
    """An 8-byte BLOB token (the devkit's HexLen8)."""
    return bytes([kind]) + index.to_bytes(7, "big")


def image_times(count: int) -> np.ndarray:
    # 10 Hz with a sub-millisecond jitter that repeats every 10 frames (clip starts stay on it).
    index = np.arange(count)
    return T0 + index * 100_000 + (index % 10) * 97


def write_log(db_path: Path, sensor_root: Path, log: str, images: int = 24, jpgs: bool = True) -> None:
    """A nuPlan log database: CAM_F0 at 10 Hz (+3 CAM_L0 images), lidar_pc at 20 Hz, two tracks."""
    db_path.parent.mkdir(parents=True, exist_ok=True)
    log_token = token(1, 0)
    with closing(sqlite3.connect(db_path)) as db:
        db.executescript(SCHEMA_SQL)
        db.execute("INSERT INTO log VALUES (?,?,?,?,?,?,?)",
                   (log_token, "veh-35", "2021-05-12", T0, log, "us-nv-las-vegas-strip", "9.15.1915"))
        cameras = {"CAM_F0": token(2, 0), "CAM_L0": token(2, 1)}
        for channel, camera_token in cameras.items():
            # The devkit pickles these columns (SimplePickleType); the converter must not load them.
            db.execute(
                "INSERT INTO camera VALUES (?,?,?,?,?,?,?,?,?,?)",
                (camera_token, log_token, channel, "model", pickle.dumps([1.0, 0.0, 1.5]), pickle.dumps([1, 0, 0, 0]),
                 pickle.dumps([[1545.0, 0.0, 960.0], [0.0, 1545.0, 560.0], [0.0, 0.0, 1.0]]),
                 pickle.dumps([0.0] * 5), 1920, 1080),
            )
        poses = []

        def ego_pose(timestamp: int) -> bytes:
            x, y, yaw = ego_at((timestamp - T0) / 1e6)
            pose_token = token(3, len(poses))
            poses.append((pose_token, int(timestamp), float(x), float(y), 0.5, float(np.cos(yaw / 2)), 0.0, 0.0,
                          float(np.sin(yaw / 2)), MEASURED["vx"], MEASURED["vy"], 0.0, MEASURED["ax"], MEASURED["ay"],
                          0.0, 0.0, 0.0, YAW_RATE, 32611, log_token))
            return pose_token

        folder = sensor_root / log / "CAM_F0"
        for i, timestamp in enumerate(image_times(images)):
            image_token = token(4, i)
            filename = f"{log}/CAM_F0/{image_token.hex()}.jpg"
            db.execute("INSERT INTO image VALUES (?,?,?,?,?,?,?)",
                       (image_token, None, None, ego_pose(timestamp), cameras["CAM_F0"], filename, int(timestamp)))
            if jpgs:
                folder.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(sensor_root / filename), np.full((32, 64, 3), (i * 10) % 256, np.uint8))
        for i in range(min(images, 3)):
            timestamp = T0 + i * 100_000 + 500
            db.execute("INSERT INTO image VALUES (?,?,?,?,?,?,?)",
                       (token(5, i), None, None, ego_pose(timestamp), cameras["CAM_L0"],
                        f"{log}/CAM_L0/{token(5, i).hex()}.jpg", timestamp))

        categories = {"vehicle": token(6, 0), "pedestrian": token(6, 1)}
        db.executemany("INSERT INTO category VALUES (?,?,?)", [(t, n, "") for n, t in categories.items()])
        car, walker = token(7, 0), token(7, 1)
        db.executemany("INSERT INTO track VALUES (?,?,?,?,?)",
                       [(car, categories["vehicle"], 2.0, 4.5, 1.6), (walker, categories["pedestrian"], 0.6, 0.7, 1.8)])
        boxes = []
        for j in range(2 * images):
            timestamp = T0 + j * 50_000 + 10_000
            lidar_token = token(8, j)
            db.execute("INSERT INTO lidar_pc VALUES (?,?,?,?,?,?,?,?)",
                       (lidar_token, None, None, ego_pose(timestamp), token(9, 0), token(10, 0),
                        f"{log}/MergedPointCloud/{lidar_token.hex()}.pcd", timestamp))
            t = (timestamp - T0) / 1e6
            boxes.append((lidar_token, car, 110.0 + 3.0 * t, 195.0, 1.0, 2.0, 4.5, 3.0, 0.0))
            if j < 16:  # the pedestrian leaves after 0.8 s
                boxes.append((lidar_token, walker, 120.0, 210.0 + t, -0.5, 0.6, 0.7, 0.0, 1.0))
        db.executemany(
            "INSERT INTO lidar_box VALUES (?,?,?,?,?,?,?,0.8,?,?,1.5,?,?,0.0,?,0.9)",
            [(token(11, k), lp, tr, None, None, x, y, w, length, vx, vy, yaw)
             for k, (lp, tr, x, y, yaw, w, length, vx, vy) in enumerate(boxes)],
        )
        db.executemany("INSERT INTO ego_pose VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)", poses)
        db.commit()


LOG_A = "2021.05.12.22.00.38_veh-35_01008_01518"
LOG_B = "2021.06.09.17.23.18_veh-38_00773_01140"
LOG_C = "2021.10.11.08.31.07_veh-50_01750_01948"
LOG_D = "2021.07.16.20.45.29_veh-35_01095_01486"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """``<root>/nuplan-v1.1/{splits/{mini,trainval,test},sensor_blobs}`` with four logs.

    A is in mini and trainval (converted once), B is in trainval and listed as val, C is a test
    log, D has no sensor blobs folder.
    """
    root = tmp_path_factory.mktemp("nuplan")
    base = root / "nuplan-v1.1"
    sensors = base / "sensor_blobs"
    write_log(base / "splits" / "mini" / f"{LOG_A}.db", sensors, LOG_A)
    write_log(base / "splits" / "trainval" / f"{LOG_A}.db", sensors, LOG_A)
    write_log(base / "splits" / "trainval" / f"{LOG_B}.db", sensors, LOG_B, images=12)
    write_log(base / "splits" / "test" / f"{LOG_C}.db", sensors, LOG_C, images=12)
    write_log(base / "splits" / "trainval" / f"{LOG_D}.db", sensors, LOG_D, images=12, jpgs=False)
    (root / "maps").mkdir()
    (root / "val_logs.txt").write_text(f"# nuPlan val logs\n  - {LOG_B}\n\n")
    return root


def converter(root: Path, **options) -> NuPlanConverter:
    return NuPlanConverter(root, clip_seconds=1.0, val_logs=root / "val_logs.txt", **options)


def test_units_splits_and_dedup(dataset):
    units = {unit.name: unit for unit in converter(dataset).units(None)}
    assert {name: unit.split for name, unit in units.items()} == {LOG_A: "train", LOG_B: "val", LOG_C: "test", LOG_D: "train"}
    assert Path(units[LOG_A].ref).parent.name == "trainval"  # the mini copy is not converted twice
    assert [unit.name for unit in converter(dataset).units("val")] == [LOG_B]
    # Without --val-logs every trainval log is train.
    assert {unit.split for unit in NuPlanConverter(dataset).units(None) if unit.name != LOG_C} == {"train"}


def test_test_logs_name_test_logs_as_the_devkit_splitter_does(dataset, tmp_path):
    # nuplan.yaml of the devkit's splitter lists "- <log>" lines under test: as under val:.
    test_list = tmp_path / "test_logs.txt"
    test_list.write_text(f"test:\n  - {LOG_A}.db\n")
    units = converter(dataset, test_logs=test_list).units(None)
    assert {unit.name: unit.split for unit in units} == {LOG_A: "test", LOG_B: "val", LOG_C: "test", LOG_D: "train"}
    both = tmp_path / "both.txt"
    both.write_text(f"- {LOG_B}\n")
    with pytest.raises(DatasetError, match="in both --val-logs and --test-logs"):
        converter(dataset, test_logs=both)
    with pytest.raises(DatasetError, match=r"--test-logs takes a text file"):
        converter(dataset, test_logs=tmp_path / "nope.txt")


def test_folder_split():
    assert [folder_split(name) for name in ("mini", "trainval", "train_vegas_3", "val", "test", "maps")] == [
        "train", "train", "train", "val", "test", None
    ]


def test_clip_ranges_cut_and_drop_short_tail():
    times = image_times(25)
    assert clip_ranges(times, 1_000_000) == [(0, 10), (10, 20), (20, 25)]  # tail covers exactly half
    assert clip_ranges(times[:24], 1_000_000) == [(0, 10), (10, 20)]  # tail of 0.4 s dropped
    assert clip_ranges(times[:3], 1_000_000) == []


def test_clips_poses_velocities_agents(dataset):
    nuplan = converter(dataset)
    unit = next(unit for unit in nuplan.units("train") if unit.name == LOG_A)
    clips = list(nuplan.clips(unit))
    key = "nuplan-2021-05-12-22-00-38_veh-35_01008_01518"
    assert [clip.key for clip in clips] == [f"{key}-000000", f"{key}-000010"]
    first, second = clips
    np.testing.assert_array_equal(first.timestamps_us, image_times(24)[:10])
    assert first.camera == {"name": "CAM_F0", "intrinsics": None, "width": 1920, "height": 1080}
    assert all(path.is_file() and path.parent.name == "CAM_F0" for path in first.frames)
    x, y, yaw = ego_at((first.timestamps_us - T0) / 1e6)
    np.testing.assert_allclose(first.poses, np.stack([x, y, yaw], axis=-1), atol=1e-9)
    np.testing.assert_allclose(first.velocity, [[MEASURED["vx"], MEASURED["vy"]]] * 10)
    np.testing.assert_allclose(first.acceleration, [[MEASURED["ax"], MEASURED["ay"]]] * 10)
    # Boxes are placed at the times the clip is stored at; here at the images' own times.
    (agents, names), (second_agents, second_names) = (c.agents_at(c.timestamps_us) for c in (first, second))
    assert agents.shape == (10, 2, 8) and second_agents.shape == (10, 1, 8)
    assert names["agent_categories"] == ["vehicle", "pedestrian"] and second_names["agent_categories"] == ["vehicle"]
    assert names["agent_tracks"] == [token(7, 0).hex(), token(7, 1).hex()]
    assert first.extra["location"] == "us-nv-las-vegas-strip" and first.extra["log_name"] == LOG_A
    # Image i is matched with lidar_pc 2i (10 ms later); the pedestrian is there for images 0..7.
    lidar_t = (np.arange(10) * 100_000 + 10_000) / 1e6
    car = agents[:, 0]
    np.testing.assert_allclose(car[:, AGENT["valid"]], 1.0)
    np.testing.assert_allclose(car[:, AGENT["x"]], 110.0 + 3.0 * lidar_t, atol=1e-4)
    np.testing.assert_allclose(car[:, [AGENT["yaw"], AGENT["length"], AGENT["width"], AGENT["vx"]]], [[1.0, 4.5, 2.0, 3.0]] * 10)
    walker = agents[:, 1]
    np.testing.assert_array_equal(walker[:, AGENT["valid"]], [1] * 8 + [0] * 2)
    np.testing.assert_allclose(walker[:8, AGENT["y"]], 210.0 + lidar_t[:8], atol=1e-4)


def test_run_conversion_writes_valid_shards(dataset, tmp_path):
    out = tmp_path / "out"
    report = run_conversion(converter(dataset), out, options=EncodeOptions("nuplan", 8.0), progress=False)
    # Log D (train shard 1) has no clips, so that shard is not written.
    assert sorted(p.name for p in report.written) == ["test-nuplan-000000.tar", "train-nuplan-000000.tar", "val-nuplan-000000.tar"]
    assert report.clips == {"train": 2, "val": 1, "test": 1}
    (key, reason), = report.skipped
    assert key == "nuplan-2021-07-16-20-45-29_veh-35_01095_01486" and str(Path(LOG_D) / "CAM_F0") in reason
    assert inspect_shards([str(out)], progress=False).ok

    samples = [sample for sample, _ in read_shard(str(out / "train-nuplan-000000.tar"))]
    clip = parse_clip(samples[0])
    assert clip.meta["num_frames"] == 8 and clip.meta["split"] == "train" and clip.meta["scene"] == LOG_A
    assert clip.meta["ego_shape"] == {"length": 5.176, "width": 2.297, "pose_to_center": 1.461}  # the Pacifica, rear axle
    query = np.array(clip.meta["timestamps_us"])
    np.testing.assert_array_equal(query, T0 + np.arange(8) * 125_000)
    x, y, yaw = ego_at((query - T0) / 1e6)
    np.testing.assert_allclose(clip.ego[:, EGO["x"]], x, atol=1e-4)
    np.testing.assert_allclose(clip.ego[:, EGO["y"]], y, atol=1e-4)
    np.testing.assert_allclose(clip.ego[:, EGO["yaw"]], yaw, atol=1e-5)
    for name in ("vx", "vy", "ax", "ay"):  # measured, not differenced
        np.testing.assert_allclose(clip.ego[:, EGO[name]], MEASURED[name], atol=1e-5)
    np.testing.assert_allclose(clip.ego[:, EGO["yaw_rate"]], YAW_RATE, atol=1e-4)
    assert clip.agents.shape == (8, 2, 8) and clip.frames().shape == (8, 32, 64, 3)
    assert clip.meta["agent_categories"] == ["vehicle", "pedestrian"]
    # Boxes come from the lidar_pc (20 Hz, 10 ms past each 50 ms) nearest each output time, not
    # the one of the nearest image: at 250 ms the image is 50 ms off, the lidar_pc 10 ms.
    lidar_t = np.round((query - T0 - 10_000) / 50_000) * 0.05 + 0.01
    np.testing.assert_allclose(clip.agents[:, 0, AGENT["x"]], 110.0 + 3.0 * lidar_t, atol=1e-4)
    assert clip.meta["frame_timestamps_us"][2] == image_times(24)[2]  # each image's own time is kept


def test_db_dir_and_sensor_root_overrides(tmp_path):
    # The archives unpacked as they come: data/cache/train_<city>/*.db, blobs elsewhere.
    sensors = tmp_path / "blobs"
    write_log(tmp_path / "data" / "cache" / "train_boston" / f"{LOG_A}.db", sensors, LOG_A, images=12)
    nuplan = NuPlanConverter(tmp_path, db_dir=tmp_path / "data" / "cache", sensor_root=sensors, clip_seconds=1.0)
    (unit,) = nuplan.units(None)
    assert unit.split == "train" and len(list(nuplan.clips(unit))) == 1


def test_log_without_front_images_is_skipped(tmp_path):
    base = tmp_path / "nuplan-v1.1"
    write_log(base / "splits" / "mini" / f"{LOG_A}.db", base / "sensor_blobs", LOG_A, images=0)
    (base / "sensor_blobs").mkdir()
    nuplan = NuPlanConverter(tmp_path)
    (skip,) = nuplan.clips(nuplan.units(None)[0])
    assert isinstance(skip, Skip) and "no CAM_F0 images" in skip.reason
    (skip,) = NuPlanConverter(tmp_path, camera="CAM_X9").clips(nuplan.units(None)[0])
    assert "no CAM_X9 camera" in skip.reason and "CAM_F0, CAM_L0" in skip.reason


def test_layout_errors_name_what_is_missing(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        NuPlanConverter(tmp_path / "nope")
    (tmp_path / "maps").mkdir()
    (tmp_path / "nuplan-v1.0").mkdir()
    with pytest.raises(DatasetError, match=r"no nuplan-v1.1 folder .* found: maps/, nuplan-v1.0/"):
        NuPlanConverter(tmp_path).units(None)
    base = tmp_path / "nuplan-v1.1"
    (base / "sensor_blobs").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"no splits folder in .*nuplan-v1.1; found: sensor_blobs/"):
        NuPlanConverter(tmp_path).units(None)
    with pytest.raises(DatasetError, match="the parent of splits"):
        (base / "splits").mkdir()
        NuPlanConverter(base).units(None)
    (base / "splits" / "mini").mkdir()
    with pytest.raises(DatasetError, match=r"no \.db files in .*splits.*found: mini/"):
        NuPlanConverter(tmp_path).units(None)
    with pytest.raises(DatasetError, match="log list .* does not exist"):
        NuPlanConverter(tmp_path, val_logs=tmp_path / "val.txt")


def test_half_downloaded_dataset_errors(tmp_path):
    base = tmp_path / "nuplan-v1.1"
    db_path = base / "splits" / "trainval" / f"{LOG_A}.db"
    write_log(db_path, base / "sensor_blobs", LOG_A, images=2)
    with closing(sqlite3.connect(db_path)) as db:
        db.execute("DROP TABLE lidar_box")
    with pytest.raises(DatasetError, match=rf"{LOG_A}\.db has no table lidar_box .* is the download complete\?"):
        NuPlanConverter(tmp_path).units(None)
    db_path.write_bytes(b"SQLite format 3\x00" + b"\x07" * 200)  # a cut-off download
    with pytest.raises(DatasetError, match="not a readable SQLite database"):
        NuPlanConverter(tmp_path).units(None)
    db_path.unlink()
    write_log(db_path, base / "sensor_blobs", LOG_A, images=2)
    for path in sorted((base / "sensor_blobs").rglob("*"), reverse=True):
        path.unlink() if path.is_file() else path.rmdir()
    (base / "sensor_blobs").rmdir()
    with pytest.raises(DatasetError, match=r"no camera blob folder .*sensor_blobs .*--sensor-root"):
        NuPlanConverter(tmp_path).units(None)


CONVERTER_MODULES = [f"drivelaw.data.convert.{name}" for name in ("nuscenes", "nuplan", "navsim", "opendv")]


@pytest.mark.skipif(
    not all(importlib.util.find_spec(name) for name in CONVERTER_MODULES),
    reason="the CLI imports all four converter modules",
)
def test_cli_converts(dataset, tmp_path):
    from drivelaw.commands.main import main

    out = tmp_path / "cli"
    argv = ["data", "convert", "nuplan", "--root", str(dataset), "--out", str(out), "--split", "val",
            "--clip-seconds", "1", "--val-logs", str(dataset / "val_logs.txt")]
    assert main(argv) == 0
    assert [p.name for p in out.glob("*.tar")] == ["val-nuplan-000000.tar"]
