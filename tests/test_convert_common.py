"""The shared converter machinery: resampling, finite-difference ego, resumable sharding, skips."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from drivelaw.data.clip import parse_clip
from drivelaw.data.convert.common import (
    Converter,
    DatasetError,
    EncodeOptions,
    RawClip,
    Skip,
    Unit,
    ego_from_poses,
    encode_raw_clip,
    native_fps,
    resample_times,
    run_conversion,
    split_at_gaps,
    yaw_from_quaternion,
)
from drivelaw.data.inspect_shards import inspect_shards
from drivelaw.data.pipeline import read_shard
from drivelaw.data.schema import EGO, NAVSIM_EGO


def test_ego_from_poses_on_a_circle():
    # Constant speed 10 m/s on a circle of radius 50 m, counter-clockwise: vx = 10, vy = 0,
    # lateral acceleration v^2 / r = 2 m/s^2 to the left, yaw rate v / r = 0.2 rad/s.
    t_us = np.arange(0, 5_000_001, 50_000)
    angle = 0.2 * t_us / 1e6
    poses = np.stack([50 * np.sin(angle), 50 * (1 - np.cos(angle)), angle], axis=-1)
    ego = ego_from_poses(t_us, poses)
    inner = slice(2, -2)
    np.testing.assert_allclose(ego[inner, EGO["vx"]], 10.0, atol=0.01)
    np.testing.assert_allclose(ego[inner, EGO["vy"]], 0.0, atol=0.01)
    np.testing.assert_allclose(ego[inner, EGO["ax"]], 0.0, atol=0.02)
    np.testing.assert_allclose(ego[inner, EGO["ay"]], 2.0, atol=0.02)
    np.testing.assert_allclose(ego[:, EGO["yaw_rate"]], 0.2, atol=1e-4)


def test_yaw_from_quaternion():
    for yaw in (-3.0, -0.5, 0.0, 1.2, 3.1):
        assert math.isclose(float(yaw_from_quaternion(math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))), yaw, abs_tol=1e-9)


def test_resample_times_12hz_to_8hz():
    native = np.round(np.arange(25) * 1e6 / 12).astype(np.int64)  # 2 s at 12 Hz
    query = resample_times(native, 8.0)
    assert len(query) == 17 and query[0] == 0 and query[-1] == 2_000_000


def _image_files(tmp_path, count, width=64, height=32):
    paths = []
    for i in range(count):
        image = np.full((height, width, 3), (i * 10) % 256, np.uint8)
        path = tmp_path / f"frame{i:03d}.jpg"
        cv2.imwrite(str(path), image)
        paths.append(path)
    return paths


def _raw_clip(tmp_path, key="clip0", split="train", count=25, rate=12.0):
    t_us = np.round(np.arange(count) * 1e6 / rate).astype(np.int64)
    poses = np.stack([5.0 * t_us / 1e6, np.zeros(count), np.zeros(count)], axis=-1)
    return RawClip(key, key, split, t_us, _image_files(tmp_path, count), {"name": "CAM", "intrinsics": np.eye(3).tolist()}, poses)


def test_encode_raw_clip_resamples_and_differences(tmp_path):
    sample = encode_raw_clip(_raw_clip(tmp_path), EncodeOptions("test", 8.0, 64, 32))
    clip = parse_clip(sample)
    assert clip.meta["num_frames"] == 17 and clip.meta["fps"] == 8.0
    assert clip.frames().shape == (17, 32, 64, 3)
    np.testing.assert_allclose(clip.ego[:, EGO["x"]], 5.0 * np.arange(17) / 8, atol=1e-5)
    np.testing.assert_allclose(clip.ego[:, EGO["vx"]], 5.0, atol=1e-4)
    assert "ego_shape" not in clip.meta  # the clip gave none: readers use the default box


def test_encode_raw_clip_writes_the_ego_shape_it_is_given(tmp_path):
    raw = dataclasses.replace(_raw_clip(tmp_path), ego_shape=NAVSIM_EGO)
    clip = parse_clip(encode_raw_clip(raw, EncodeOptions("test", 8.0, 64, 32)))
    assert clip.meta["ego_shape"] == {"length": 5.176, "width": 2.297, "pose_to_center": 1.461}
    assert clip.ego_shape == NAVSIM_EGO
    video_only = dataclasses.replace(raw, poses=None)  # no ego: the box is left out, never orphaned
    assert "ego_shape" not in parse_clip(encode_raw_clip(video_only, EncodeOptions("test", 8.0, 64, 32))).meta


class ListConverter(Converter):
    """A converter over units held in memory (for testing the job)."""

    source = "testset"
    units_per_shard = 2

    def __init__(self, root, tmp_path, names, broken=()):
        super().__init__(root)
        self.tmp_path, self.names, self.broken = tmp_path, names, set(broken)

    def units(self, split):
        return [Unit(name, "val" if name.endswith("v") else "train") for name in self.names if split in (None, ("val" if name.endswith("v") else "train"))]

    def clips(self, unit):
        if unit.name in self.broken:
            raise ValueError(f"unit {unit.name} is broken")
        folder = self.tmp_path / unit.name
        folder.mkdir(exist_ok=True)
        yield _raw_clip(folder, key=unit.name, split=unit.split)
        yield Skip(f"{unit.name}-extra", "too short")


def test_run_conversion_shards_resumes_and_skips(tmp_path):
    names = ["a", "b", "c", "dv", "e"]
    converter = ListConverter(tmp_path, tmp_path, names, broken={"e"})
    out = tmp_path / "out"
    report = run_conversion(converter, out, options=EncodeOptions("testset", 8.0), progress=False)
    assert sorted(p.name for p in report.written) == ["train-testset-000000.tar", "train-testset-000001.tar", "val-testset-000000.tar"]
    assert report.clips == {"train": 3, "val": 1}
    assert ("e", "ValueError: unit e is broken") in report.skipped and ("a-extra", "too short") in report.skipped
    keys = [sample["__key__"] for sample, _ in read_shard(str(out / "train-testset-000000.tar"))]
    assert keys == ["a", "b"]
    assert inspect_shards([str(out)], progress=False).ok
    assert not list(out.glob("*.tmp"))

    before = (out / "train-testset-000000.tar").stat().st_mtime_ns
    again = run_conversion(converter, out, workers=2, options=EncodeOptions("testset", 8.0), progress=False)
    assert len(again.resumed) == 3 and (out / "train-testset-000000.tar").stat().st_mtime_ns == before
    # The shard with the broken unit had a good unit too, so it exists and is kept.
    assert again.written == []
    # The resumed report still names what the first run skipped, and counts the kept clips.
    assert ("e", "ValueError: unit e is broken") in again.skipped and ("a-extra", "too short") in again.skipped
    assert again.clips == {"train": 3, "val": 1}


def test_a_rerun_with_other_parameters_or_listing_is_refused_until_overwrite(tmp_path):
    converter = ListConverter(tmp_path, tmp_path, ["a", "b", "c"])
    out = tmp_path / "out"
    run_conversion(converter, out, options=EncodeOptions("testset", 8.0), progress=False)
    assert (out / "convert-testset.manifest.json").is_file()
    with pytest.raises(DatasetError, match=r"encoding.fps 8.0 -> 10.0.*--overwrite"):
        run_conversion(converter, out, options=EncodeOptions("testset", 10.0), progress=False)
    grown = ListConverter(tmp_path, tmp_path, ["0", "a", "b", "c"])  # a scene added in front shifts the shards
    with pytest.raises(DatasetError, match=r"the train listing \(3 units then, 4 now"):
        run_conversion(grown, out, options=EncodeOptions("testset", 8.0), progress=False)
    redone = run_conversion(grown, out, options=EncodeOptions("testset", 10.0), progress=False, overwrite=True)
    assert redone.resumed == [] and redone.clips == {"train": 4}
    assert [parse_clip(sample).meta["fps"] for sample, _ in read_shard(str(out / "train-testset-000000.tar"))] == [10.0, 10.0]
    assert run_conversion(grown, out, options=EncodeOptions("testset", 10.0), progress=False).written == []  # resumes


def test_missing_root_is_named(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        ListConverter(tmp_path / "nope", tmp_path, [])


def _lidar_grid_times(count: int, drop: int | None = None) -> np.ndarray:
    """nuScenes CAM_FRONT-like times (us): 100, 100, 50 ms gaps on the 50 ms lidar grid (~12 Hz),
    optionally without frame ``drop`` (a frame dropped under load)."""
    gaps = np.resize([100_000, 100_000, 50_000], count - 1)
    times = 162_000 + np.concatenate([[0], np.cumsum(gaps)]).astype(np.int64)
    return times if drop is None else np.delete(times, drop)


def test_native_rate_is_the_mean_rate_so_12hz_is_allowed_on_the_lidar_grid(tmp_path):
    t_us = _lidar_grid_times(37)  # 3 s at 12 Hz; the median gap is 100 ms (10 Hz)
    assert math.isclose(native_fps(t_us), 12.0)
    poses = np.stack([5.0 * t_us / 1e6, np.zeros(37), np.zeros(37)], axis=-1)
    raw = RawClip("grid", "grid", "train", t_us, _image_files(tmp_path, 37), {"name": "CAM", "intrinsics": None}, poses)
    clip = parse_clip(encode_raw_clip(raw, EncodeOptions("test", 12.0, 64, 32)))
    assert clip.num_frames == 37


def _timed_clip(tmp_path, key, t_us):
    poses = np.stack([5.0 * t_us / 1e6, np.zeros(len(t_us)), np.zeros(len(t_us))], axis=-1)
    files = _image_files(tmp_path, len(t_us))
    return RawClip(key, key, "train", t_us, files, {"name": "CAM", "intrinsics": None}, poses)


def test_one_dropped_frame_on_the_lidar_grid_is_bridged_not_fatal(tmp_path):
    # 100, 100, 50 ms gaps (nuScenes CAM_FRONT, devkit issue #1025) and frame 10 dropped: a 200 ms
    # gap whose middle is 100 ms from both neighbours; half an 8 Hz period (62.5 ms) refused it.
    t_us = _lidar_grid_times(61, drop=10)
    assert np.diff(t_us).max() == 200_000
    raw = _timed_clip(tmp_path, "dropped", t_us)
    parts, short = split_at_gaps(raw, EncodeOptions("test", 8.0))
    assert short == [] and [part.key for part, _ in parts] == ["dropped"]
    clip = parse_clip(encode_raw_clip(raw, EncodeOptions("test", 8.0, 64, 32)))
    assert clip.num_frames == 41  # 5 s at 8 Hz, nothing lost
    np.testing.assert_allclose(clip.ego[:, EGO["x"]], 5.0 * clip.timestamps_us / 1e6, atol=1e-4)  # poses at the query times


def test_a_real_gap_splits_the_clip_and_short_parts_are_counted(tmp_path):
    # 10 Hz (nuPlan): 4 s, a 1 s hole, 5 s, a 0.5 s hole, 1 s. Two dropped frames in a row (300 ms) split too.
    t_us = np.concatenate([np.arange(0, 4_000_001, 100_000), np.arange(5_000_000, 10_000_001, 100_000),
                           np.arange(10_500_000, 11_500_001, 100_000)])  # fmt: skip
    raw = _timed_clip(tmp_path, "log-000000", t_us)
    parts, short = split_at_gaps(raw, EncodeOptions("test", 8.0))
    assert [(part.key, part.extra) for part, _ in parts] == [
        ("log-000000-part0", {"split_from": "log-000000", "part": 0}),
        ("log-000000-part1", {"split_from": "log-000000", "part": 1}),
    ]
    assert [skip.key for skip in short] == ["log-000000-part2"] and "shorter than 3 s" in short[0].reason
    first, second = (parse_clip(encode_raw_clip(part, EncodeOptions("test", 8.0), gap)) for part, gap in parts)
    assert (first.num_frames, second.num_frames) == (33, 41) and second.timestamps_us[0] == 5_000_000
    with pytest.raises(ValueError, match="1.000 s gap"):
        encode_raw_clip(raw, EncodeOptions("test", 8.0))
    two_dropped = np.delete(np.arange(0, 8_000_001, 100_000), [40, 41])
    assert len(split_at_gaps(_timed_clip(tmp_path, "two", two_dropped), EncodeOptions("test", 8.0))[0]) == 2


class GapConverter(Converter):
    source = "gapset"

    def __init__(self, root, clip):
        super().__init__(root)
        self.clip = clip

    def units(self, split):
        return [Unit("only", "train")]

    def clips(self, unit):
        yield self.clip


def test_the_job_writes_the_parts_and_reports_the_short_ones(tmp_path):
    t_us = np.concatenate([np.arange(0, 4_000_001, 100_000), np.arange(5_000_000, 6_000_001, 100_000)])
    report = run_conversion(GapConverter(tmp_path, _timed_clip(tmp_path, "clip", t_us)), tmp_path / "out",
                            options=EncodeOptions("gapset", 8.0), progress=False)  # fmt: skip
    assert report.clips == {"train": 1} and [key for key, _ in report.skipped] == ["clip-part1"]
    ((sample, _),) = read_shard(str(report.written[0]))
    assert sample["__key__"] == "clip-part0" and parse_clip(sample).meta["split_from"] == "clip"
