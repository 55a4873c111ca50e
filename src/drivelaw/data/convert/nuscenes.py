"""nuScenes (v1.0 JSON tables, camera blobs, map expansion) into ``drivelaw.clip/1`` clips.

The tables are read as plain JSON (nuscenes-devkit pins numpy<2 and cannot share this
environment); the table and field names are those of the devkit's ``docs/schema_nuscenes.md``,
the map layers those its ``map_expansion/map_api.py`` loads. All JSON is read once, in
:meth:`NuScenesConverter.units`, into a small per-scene :class:`SceneIndex` carried by the unit,
so the worker processes only read images and never hold the multi-GB tables.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import partial
from importlib import resources
from pathlib import Path

import numpy as np

from drivelaw.data.convert.common import (
    Converter,
    DatasetError,
    EncodeOptions,
    RawClip,
    Skip,
    Unit,
    yaw_from_quaternion,
)
from drivelaw.data.ego import wrap_angle
from drivelaw.data.schema import NUSCENES_EGO, EgoShape, nuscenes_ego

VERSIONS = ("v1.0-trainval", "v1.0-test", "v1.0-mini")
CAMERA = "CAM_FRONT"
LIDAR = "LIDAR_TOP"
TABLES = (
    "scene",
    "sample",
    "sample_data",
    "ego_pose",
    "calibrated_sensor",
    "sensor",
    "sample_annotation",
    "instance",
    "category",
    "log",
)

MAX_GAP_S = 1.5
"""Longest gap between two annotations of one instance that is interpolated (also the devkit's
``box_velocity`` limit for a one-sided difference; doubled for a centred one)."""
HOLD_S = 0.25
"""How far past its first / last annotation a box is kept (half the 2 Hz keyframe period)."""
KEYFRAME_HZ = 2.0
"""Rate of the annotated keyframes (samples/): what --keyframes-only keeps."""
LANE_STEP_M = 1.0
"""Spacing of the points of the discretised lane centerlines."""


def load_splits() -> dict[str, set[str]]:
    """The devkit's ``val``, ``mini_train`` and ``mini_val`` scene-name lists (package data)."""
    text = resources.files("drivelaw.data.convert").joinpath("nuscenes_splits.json").read_text()
    return {name: set(names) for name, names in json.loads(text).items() if not name.startswith("_")}


def scene_split(version: str, name: str, splits: dict[str, set[str]]) -> str:
    """``train`` / ``val`` / ``test`` of scene ``name`` in ``version`` (unlisted names are train)."""
    if version == "v1.0-test":
        return "test"
    return "val" if name in splits["mini_val" if version == "v1.0-mini" else "val"] else "train"


@dataclass(eq=False)
class Track:
    """The keyframe annotations of one instance: times and box states, in time order."""

    instance: str
    category: str
    timestamps_us: np.ndarray
    """int64 ``[K]``: the timestamps of the annotated samples."""
    states: np.ndarray
    """float64 ``[K, 7]``: x, y, yaw (world; m, rad), length, width (m), vx, vy (world, m/s)."""


@dataclass(eq=False)
class SceneIndex:
    """Everything a worker needs for one scene, taken from the tables in the main process."""

    name: str
    token: str
    location: str
    log: str
    description: str
    files: list[str] = field(default_factory=list)
    """``sample_data.filename`` of each CAM_FRONT frame (relative to the root), time order."""
    timestamps_us: np.ndarray | None = None
    poses: np.ndarray | None = None
    """float64 ``[T, 3]`` ego x, y, yaw of each frame (``ego_pose``)."""
    camera: dict = field(default_factory=dict)
    ego_shape: EgoShape = NUSCENES_EGO
    """The ST-P3 / UniAD box at this scene's LIDAR_TOP calibration (the fleet's offset without one)."""
    tracks: list[Track] | None = None
    """``None`` when the version has no annotations (``v1.0-test``)."""
    map_data: dict | None = None
    problem: str | None = None
    """Why the scene cannot be converted (a broken token link); it is then skipped."""


class NuScenesConverter(Converter):
    """nuScenes: one CAM_FRONT clip per scene (keyframes and sweeps, ~12 Hz), ego, boxes, map.

    Layout (as the nuScenes downloads extract into one root):

      <root>/<version>/{scene,sample,sample_data,ego_pose,calibrated_sensor,sensor,
                        sample_annotation,instance,category,log}.json   metadata tables
      <root>/samples/CAM_FRONT/*.jpg     keyframe images (2 Hz)
      <root>/sweeps/CAM_FRONT/*.jpg      the images between keyframes (with them ~12 Hz)
      <root>/maps/expansion/<location>.json   optional map expansion (v1.3)

    with version v1.0-trainval, v1.0-test or v1.0-mini (--version). Rules:

    - One unit = one scene = one clip (key nuscenes-<scene name>). Its frames are every CAM_FRONT
      sample_data of the scene in time order, found by the token links only: the CAM_FRONT
      keyframe of scene.first_sample_token, then sample_data.prev / .next while they stay in the
      scene's samples (CAM_FRONT = calibrated_sensor -> sensor.channel). --keyframes-only keeps
      the 2 Hz keyframes and needs no sweeps/ folder (pass --fps 2 with it: a higher rate is refused before anything is converted).
    - Split: the scene-name lists of nuscenes-devkit's utils/splits.py (shipped as
      nuscenes_splits.json). v1.0-trainval: val if in the val list, else train; v1.0-mini:
      mini_val -> val, else train (mini_train); v1.0-test: test. A scene in no list is train.
    - Ego: ego_pose of each frame's sample_data (x, y, yaw of the rotation quaternion; the rear
      axle); speeds and accelerations are finite differences. json ego_shape: the ST-P3 / UniAD
      box, its centre 0.5 m ahead of the scene's LIDAR_TOP (calibrated_sensor of its first
      keyframe's lidar sample_data; about 1.46 m ahead of the rear axle), as their metrics place
      it. Camera: calibrated_sensor.camera_intrinsic of the 1600x900 images (plus image_size and
      the sensor-to-ego extrinsics).
    - Agents [T, A, 8]: A = the instances annotated in the scene (column order: first
      annotation time, then token; json agent_categories / agent_instance_tokens name them).
      Boxes exist at the 2 Hz keyframes only and are placed at each stored frame's time (the
      output times, where the ego pose is interpolated; the image is the nearest frame's): a time between two consecutive annotations of an
      instance (at most 1.5 s apart) gets their linear interpolation (yaw on the short arc), a
      frame within 0.25 s of the first / last annotation that annotation moved by its velocity,
      any other frame valid 0. length = size[1], width = size[0] (nuScenes size is w, l, h).
      Box velocity is the devkit's box_velocity rule: centred difference of the neighbouring
      annotations' positions over their sample times (one-sided at the track ends; none past
      1.5 s, 3 s centred), 0 where undefined. v1.0-test has no annotations: no agents.npy.
    - Map (only with maps/expansion/<log.location>.json): drivable_area polygons clipped to the
      box of the ego path widened by --map-radius (100 m), holes removed by cutting the polygon
      through them (the clip format has no holes, and their union keeps them out);
      lane_centerlines are the lane and lane_connector arcline_path_3 paths discretised every
      1 m, those with a point in that box. Without the expansion file: no map.json.
    - Left out: the other five cameras, lidar points, radar, attributes and visibility.
    """

    source = "nuscenes"
    default_fps = 8.0
    units_per_shard = 8

    def __init__(
        self,
        root: str | Path,
        version: str = "v1.0-trainval",
        keyframes_only: bool = False,
        map_radius: float = 100.0,
        **options,
    ) -> None:
        super().__init__(root, version=version, keyframes_only=bool(keyframes_only), map_radius=float(map_radius), **options)
        if version not in VERSIONS:
            raise DatasetError(
                f"unknown nuScenes version {version!r}; expected one of {', '.join(VERSIONS)} (--version)"
            )
        self.version = version
        self.keyframes_only = bool(keyframes_only)
        self.map_radius = float(map_radius)

    def check_encoding(self, options: EncodeOptions) -> None:
        # The same 10 % margin as the job's "above the camera's rate" check, here once up front.
        if self.keyframes_only and options.fps > 1.1 * KEYFRAME_HZ:
            raise DatasetError(
                f"--keyframes-only keeps the {KEYFRAME_HZ:g} Hz keyframes, --fps {options.fps:g} would repeat frames "
                f"(every scene would be skipped): pass --fps {KEYFRAME_HZ:g}, or leave out --keyframes-only for ~12 Hz clips"
            )

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--version",
            choices=VERSIONS,
            default="v1.0-trainval",
            help="metadata folder under the root (default v1.0-trainval)",
        )
        parser.add_argument(
            "--keyframes-only",
            action="store_true",
            help="only the 2 Hz keyframes (no sweeps/ needed; use with --fps 2)",
        )
        parser.add_argument(
            "--map-radius",
            type=float,
            default=100.0,
            help="map kept around the ego path, metres (default 100)",
        )

    # -----------------------------------------------------------------------------------------
    # Layout checks and the scene index
    # -----------------------------------------------------------------------------------------

    def check_layout(self) -> None:
        """Raise :class:`DatasetError` naming the first missing folder or every missing table."""
        meta = self.root / self.version
        if not meta.is_dir():
            found = sorted(p.name for p in self.root.iterdir() if p.is_dir() and (p / "scene.json").is_file())
            if found:
                hint = f"version folders there: {', '.join(found)} (pick one with --version)"
            elif (self.root / "scene.json").is_file():
                hint = f"{self.root} holds the tables itself: pass its parent folder as --root"
            else:
                hint = "no version folder there: extract the metadata archive into the root"
            raise DatasetError(f"nuScenes version folder {meta} not found; {hint}")
        missing = [str(meta / f"{table}.json") for table in TABLES if not (meta / f"{table}.json").is_file()]
        if missing:
            raise DatasetError(
                f"half-downloaded: {', '.join(missing)} missing (re-extract the {self.version} metadata archive)"
            )
        if not (self.root / "samples" / CAMERA).is_dir():
            raise DatasetError(
                f"{self.root / 'samples' / CAMERA} missing: extract the camera blobs (samples/ and sweeps/) into the root"
            )
        if not self.keyframes_only and not (self.root / "sweeps" / CAMERA).is_dir():
            raise DatasetError(
                f"{self.root / 'sweeps' / CAMERA} missing: the ~12 Hz clips need the sweeps of the camera blobs; "
                "extract them into the root, or pass --keyframes-only for 2 Hz keyframe clips (with --fps 2)"
            )

    def units(self, split: str | None) -> list[Unit]:
        self.check_layout()
        splits = load_splits()
        scenes = self._load("scene")
        chosen = [(s, scene_split(self.version, s["name"], splits)) for s in scenes]
        present = sorted({name for _, name in chosen})
        chosen = [(s, name) for s, name in chosen if split in (None, name)]
        if not chosen:
            raise DatasetError(
                f"{self.root / self.version} has no {split} scenes (its scenes are {', '.join(present) or 'none'})"
            )
        indices = self._index([s for s, _ in chosen])
        return [Unit(s["name"], name, indices[s["token"]]) for s, name in chosen]

    def _load(self, table: str) -> list[dict]:
        path = self.root / self.version / f"{table}.json"
        try:
            with open(path) as handle:
                return json.load(handle)
        except (OSError, ValueError) as error:
            raise DatasetError(f"cannot read {path} ({error}); is the metadata download complete?") from error

    def _index(self, scenes: list[dict]) -> dict[str, SceneIndex]:
        """One :class:`SceneIndex` per scene; the big tables are dropped once it is built."""
        logs = {r["token"]: r for r in self._load("log")}
        samples = {r["token"]: r for r in self._load("sample")}
        sensors = {r["token"]: r["channel"] for r in self._load("sensor")}
        calibrated = self._load("calibrated_sensor")
        calibrations = {r["token"]: r for r in calibrated if sensors.get(r["sensor_token"]) == CAMERA}
        lidar_forward = {r["token"]: float(r["translation"][0]) for r in calibrated if sensors.get(r["sensor_token"]) == LIDAR}
        sample_data = self._load("sample_data")
        cam_data = {r["token"]: r for r in sample_data if r["calibrated_sensor_token"] in calibrations}
        lidar_forward_of_sample = {
            r["sample_token"]: lidar_forward[r["calibrated_sensor_token"]]
            for r in sample_data
            if r["is_key_frame"] and r["calibrated_sensor_token"] in lidar_forward
        }
        del calibrated, sample_data
        keyframe_of = {r["sample_token"]: r["token"] for r in cam_data.values() if r["is_key_frame"]}

        indices: dict[str, SceneIndex] = {}
        scene_samples: dict[str, list[str]] = {}
        pose_tokens: dict[str, list[str]] = {}
        for scene in scenes:
            log = logs.get(scene["log_token"], {})
            index = SceneIndex(
                scene["name"],
                scene["token"],
                log.get("location", ""),
                log.get("logfile", ""),
                scene.get("description", ""),
            )
            indices[scene["token"]] = index
            try:
                in_scene = _linked(
                    samples,
                    scene["first_sample_token"],
                    "next",
                    keep=lambda r, s=scene: r["scene_token"] == s["token"],
                )
                frames = self._frames(in_scene, cam_data, keyframe_of)
            except (KeyError, ValueError) as error:
                index.problem = (
                    f"broken token links in scene {scene['name']}: {type(error).__name__}: {error}"
                )
                continue
            scene_samples[scene["token"]] = in_scene
            pose_tokens[scene["token"]] = [r["ego_pose_token"] for r in frames]
            index.files = [r["filename"] for r in frames]
            index.timestamps_us = np.array([r["timestamp"] for r in frames], dtype=np.int64)
            if in_scene[0] in lidar_forward_of_sample:
                index.ego_shape = nuscenes_ego(lidar_forward_of_sample[in_scene[0]])
            calibration = calibrations[frames[0]["calibrated_sensor_token"]]
            index.camera = {
                "name": CAMERA,
                "intrinsics": calibration["camera_intrinsic"],
                "image_size": [frames[0].get("width", 0), frames[0].get("height", 0)],
                "sensor_to_ego": {
                    "translation": calibration["translation"],
                    "rotation_wxyz": calibration["rotation"],
                },
            }
        del cam_data, keyframe_of, lidar_forward_of_sample

        self._add_poses(indices, pose_tokens)
        self._add_tracks(indices, scene_samples, samples)
        self._add_maps(indices)
        return indices

    def _frames(self, sample_tokens: list[str], cam_data: dict, keyframe_of: dict) -> list[dict]:
        """The CAM_FRONT sample_data of a scene in time order, by the prev / next links."""
        if not sample_tokens or sample_tokens[0] not in keyframe_of:
            raise KeyError(f"no {CAMERA} keyframe for the first sample {sample_tokens[:1]}")
        in_scene = set(sample_tokens)
        start = keyframe_of[sample_tokens[0]]
        # The docs say the first keyframe has no prev; walk back anyway while still in the scene.
        before = _linked(cam_data, start, "prev", keep=lambda r: r["sample_token"] in in_scene)[1:]
        after = _linked(cam_data, start, "next", keep=lambda r: r["sample_token"] in in_scene)
        frames = [cam_data[t] for t in before[::-1] + after]
        if self.keyframes_only:
            frames = [r for r in frames if r["is_key_frame"]]
        if len(frames) < 2:
            raise ValueError(f"{len(frames)} {CAMERA} frame(s)")
        return frames

    def _add_poses(self, indices: dict[str, SceneIndex], pose_tokens: dict[str, list[str]]) -> None:
        wanted = {t for tokens in pose_tokens.values() for t in tokens}
        poses = {r["token"]: r for r in self._load("ego_pose") if r["token"] in wanted}
        for scene, tokens in pose_tokens.items():
            index = indices[scene]
            missing = [t for t in tokens if t not in poses]
            if missing:
                index.problem = (
                    f"{len(missing)} ego_pose record(s) missing for scene {index.name} (first {missing[0]})"
                )
                continue
            records = [poses[t] for t in tokens]
            xy = np.array([r["translation"][:2] for r in records], dtype=np.float64)
            yaw = yaw_from_quaternion(*np.array([r["rotation"] for r in records], dtype=np.float64).T)
            index.poses = np.column_stack([xy, yaw])

    def _add_tracks(
        self, indices: dict[str, SceneIndex], scene_samples: dict[str, list[str]], samples: dict
    ) -> None:
        """Each scene's instances as :class:`Track` (box velocities as the devkit's box_velocity)."""
        annotations = {r["token"]: r for r in self._load("sample_annotation")}
        if not annotations:  # v1.0-test ships the table empty
            return
        categories = {r["token"]: r["name"] for r in self._load("category")}
        instances = {r["token"]: r for r in self._load("instance")}
        scene_of_sample = {s: scene for scene, tokens in scene_samples.items() for s in tokens}
        by_scene: dict[str, set[str]] = defaultdict(set)
        for record in annotations.values():
            scene = scene_of_sample.get(record["sample_token"])
            if scene is not None:
                by_scene[scene].add(record["instance_token"])
        for token, index in indices.items():
            if index.problem is not None:
                continue
            try:
                tracks = [
                    self._track(instances[i], annotations, samples, categories)
                    for i in by_scene.get(token, ())
                ]
            except (KeyError, ValueError, IndexError) as error:
                index.problem = f"broken annotations in scene {index.name}: {type(error).__name__}: {error}"
                continue
            index.tracks = sorted(tracks, key=lambda track: (int(track.timestamps_us[0]), track.instance))

    @staticmethod
    def _track(instance: dict, annotations: dict, samples: dict, categories: dict) -> Track:
        """One instance's annotations, in the order of their ``next`` links from the first."""
        records = [annotations[t] for t in _linked(annotations, instance["first_annotation_token"], "next")]
        times = np.array([samples[r["sample_token"]]["timestamp"] for r in records], dtype=np.int64)
        size = np.array([r["size"] for r in records], dtype=np.float64)  # width, length, height
        states = np.column_stack(
            [
                np.array([r["translation"][:2] for r in records], dtype=np.float64),
                yaw_from_quaternion(*np.array([r["rotation"] for r in records], dtype=np.float64).T),
                size[:, 1],
                size[:, 0],
            ]
        )
        velocity = _box_velocities(times, states[:, :2])
        category = categories.get(instance["category_token"], "")
        return Track(instance["token"], category, times, np.concatenate([states, velocity], axis=-1))

    def _add_maps(self, indices: dict[str, SceneIndex]) -> None:
        maps: dict[str, MapExpansion | None] = {}
        for index in indices.values():
            if index.poses is None or index.problem is not None:
                continue
            if index.location not in maps:
                path = self.root / "maps" / "expansion" / f"{index.location}.json"
                maps[index.location] = MapExpansion.load(path) if path.is_file() else None
            expansion = maps[index.location]
            if expansion is not None:
                low = index.poses[:, :2].min(axis=0) - self.map_radius
                high = index.poses[:, :2].max(axis=0) + self.map_radius
                index.map_data = expansion.crop(low, high)

    # -----------------------------------------------------------------------------------------
    # One scene in a worker
    # -----------------------------------------------------------------------------------------

    def clips(self, unit: Unit) -> Iterator[RawClip | Skip]:
        index: SceneIndex = unit.ref
        key = f"nuscenes-{index.name}"
        if index.problem is not None:
            yield Skip(key, index.problem)
            return
        paths = [self.root / name for name in index.files]
        missing = [p for p in paths if not p.is_file()]
        if missing:
            yield Skip(
                key,
                f"{len(missing)} of {len(paths)} {CAMERA} images missing (first {missing[0]}): is the blob download complete?",
            )
            return
        boxes = extra = None
        if index.tracks is not None:
            boxes = partial(_agents_and_names, index.tracks)  # boxes at the output times
            extra = {
                "agent_categories": [t.category for t in index.tracks],
                "agent_instance_tokens": [t.instance for t in index.tracks],
            }
        yield RawClip(
            key=key,
            scene=index.name,
            split=unit.split,
            timestamps_us=index.timestamps_us,
            frames=paths,
            camera=index.camera,
            poses=index.poses,
            agents_at=boxes,
            map_data=index.map_data,
            ego_shape=index.ego_shape,
            extra={
                "scene_token": index.token,
                "location": index.location,
                "log": index.log,
                "description": index.description,
                "version": self.version,
                **(extra or {}),
            },
        )


def _linked(table: dict, start: str, link: str, keep=None) -> list[str]:
    """Tokens from ``start`` along the ``link`` field ("next" / "prev") until it is empty,
    ``keep(record)`` is false, or a token repeats; a token missing from ``table`` raises KeyError."""
    tokens: list[str] = []
    seen: set[str] = set()
    token = start
    while token and token not in seen:
        record = table[token]
        if keep is not None and not keep(record):
            break
        tokens.append(token)
        seen.add(token)
        token = record[link]
    return tokens


def _box_velocities(timestamps_us: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """World ``[K, 2]`` velocity (m/s) of each annotation of a track, the devkit's rule.

    Centred difference of the previous and next annotation, one-sided at the ends; 0 when the
    track has one annotation or the time span exceeds ``MAX_GAP_S`` (twice that when centred).
    """
    count = len(timestamps_us)
    velocity = np.zeros((count, 2))
    t = np.asarray(timestamps_us, dtype=np.float64) / 1e6
    for k in range(count):
        first, last = max(k - 1, 0), min(k + 1, count - 1)
        if first == last:
            continue
        limit = MAX_GAP_S * (2 if 0 < k < count - 1 else 1)
        span = t[last] - t[first]
        if 0 < span <= limit:
            velocity[k] = (xy[last] - xy[first]) / span
    return velocity


def _agents_and_names(tracks: list[Track], timestamps_us: np.ndarray) -> tuple[np.ndarray, dict]:
    """:func:`agents_at` as ``RawClip.agents_at`` wants it (the names are in the clip's extra)."""
    return agents_at(timestamps_us, tracks), {}


def agents_at(timestamps_us: np.ndarray, tracks: list[Track]) -> np.ndarray:
    """Boxes of ``tracks`` at frame times ``timestamps_us``: float32 ``[T, A, 8]``.

    Between two annotations at most ``MAX_GAP_S`` apart: linear interpolation (yaw on the short
    arc); within ``HOLD_S`` of the nearest annotation otherwise: that box moved by its velocity;
    else invalid (all 0).
    """
    t = np.asarray(timestamps_us, dtype=np.float64) / 1e6
    agents = np.zeros((len(t), len(tracks), 8), dtype=np.float64)
    for a, track in enumerate(tracks):
        tk = track.timestamps_us.astype(np.float64) / 1e6
        states = track.states
        state = np.zeros((len(t), 7))
        valid = np.zeros(len(t), dtype=bool)

        nearest = np.abs(t[:, None] - tk[None, :]).argmin(axis=1)
        dt = t - tk[nearest]
        held = np.abs(dt) <= HOLD_S
        state[held] = states[nearest[held]]
        state[held, 0:2] += states[nearest[held], 5:7] * dt[held, None]
        valid |= held

        i = np.searchsorted(tk, t, side="right") - 1
        inside = (i >= 0) & (i < len(tk) - 1)
        i, j = np.clip(i, 0, len(tk) - 1), np.clip(i + 1, 0, len(tk) - 1)
        gap = tk[j] - tk[i]
        between = inside & (gap > 0) & (gap <= MAX_GAP_S)
        frac = np.where(between, (t - tk[i]) / np.where(gap > 0, gap, 1.0), 0.0)[:, None]
        lerp = states[i] + frac * (states[j] - states[i])
        lerp[:, 2] = states[i, 2] + frac[:, 0] * wrap_angle(states[j, 2] - states[i, 2])
        state[between] = lerp[between]
        valid |= between

        state[:, 2] = wrap_angle(state[:, 2])
        agents[valid, a, 0] = 1.0
        agents[valid, a, 1:] = state[valid]
    return agents.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Map expansion
# ---------------------------------------------------------------------------------------------


def discretize_arcline(path: dict, step_m: float = LANE_STEP_M) -> np.ndarray:
    """Points ``[N, 2]`` (m) along one ``arcline_path_3`` record.

    A record is three constant-curvature pieces from ``start_pose`` (x, y, yaw): the letters of
    ``shape`` (L, S, R) turn left, go straight or turn right with ``radius``, for the lengths in
    ``segment_length``.
    """
    x, y, heading = (float(v) for v in path["start_pose"][:3])
    points = [(x, y)]
    for letter, length in zip(path["shape"], path["segment_length"]):
        if length <= 0:
            continue
        curvature = {"L": 1.0, "S": 0.0, "R": -1.0}[letter] / float(path["radius"])
        s = np.linspace(0.0, length, max(2, math.ceil(length / step_m) + 1))[1:]
        if abs(curvature) < 1e-9:
            xs, ys = x + s * math.cos(heading), y + s * math.sin(heading)
        else:
            xs = x + (np.sin(heading + curvature * s) - math.sin(heading)) / curvature
            ys = y - (np.cos(heading + curvature * s) - math.cos(heading)) / curvature
        points += zip(xs.tolist(), ys.tolist())
        x, y, heading = float(xs[-1]), float(ys[-1]), heading + curvature * length
    return np.asarray(points, dtype=np.float64)


@dataclass(eq=False)
class MapExpansion:
    """One location's map expansion: drivable polygons (shapely) and discretised lanes."""

    drivable: list
    """shapely polygons (holes kept), made valid."""
    lanes: list[np.ndarray]
    """``[N, 2]`` lane / lane-connector centerlines (m)."""

    @classmethod
    def load(cls, path: Path) -> MapExpansion:
        import shapely

        try:
            with open(path) as handle:
                layers = json.load(handle)
            nodes = {n["token"]: (n["x"], n["y"]) for n in layers["node"]}
            polygons = {p["token"]: p for p in layers["polygon"]}
            drivable = []
            for record in layers["drivable_area"]:
                for token in record["polygon_tokens"]:
                    polygon = polygons[token]
                    shell = [nodes[n] for n in polygon["exterior_node_tokens"]]
                    holes = [[nodes[n] for n in hole["node_tokens"]] for hole in polygon.get("holes", [])]
                    if len(shell) >= 3:
                        drivable.append(
                            shapely.make_valid(shapely.Polygon(shell, [h for h in holes if len(h) >= 3]))
                        )
            # Map versions before 1.3 have no arcline paths: no centerlines then.
            arclines = layers.get("arcline_path_3", {})
            lanes = [
                np.concatenate([discretize_arcline(p) for p in arclines[r["token"]]])
                for r in layers.get("lane", []) + layers.get("lane_connector", [])
                if arclines.get(r["token"])
            ]
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise DatasetError(
                f"cannot read the map expansion {path} ({type(error).__name__}: {error}); re-download it or remove it"
            ) from error
        return cls(drivable, lanes)

    def crop(self, low: np.ndarray, high: np.ndarray) -> dict:
        """``map.json`` for the box ``low``..``high`` (world x, y): hole-free polygons, lanes."""
        import shapely

        region = shapely.box(low[0], low[1], high[0], high[1])
        drivable = []
        for polygon in self.drivable:
            if polygon.intersects(region):
                for piece in _hole_free(polygon.intersection(region)):
                    drivable.append(np.round(np.asarray(piece.exterior.coords)[:-1], 2).tolist())
        inside = [np.all((lane >= low) & (lane <= high), axis=1).any() for lane in self.lanes]
        lanes = [np.round(lane, 2).tolist() for lane, keep in zip(self.lanes, inside) if keep]
        return {"drivable_area": drivable, "lane_centerlines": lanes}


def _hole_free(geometry) -> list:
    """The polygons of ``geometry`` cut into pieces without holes (same union).

    A polygon with a hole is cut along the vertical line through a point inside the hole; that
    opens the hole in both halves, so every cut leaves pieces with fewer holes.
    """
    import shapely

    pieces, todo = [], list(shapely.get_parts(geometry))
    while todo:
        part = todo.pop()
        if part.geom_type in ("MultiPolygon", "GeometryCollection"):
            todo += list(shapely.get_parts(part))
        elif part.geom_type != "Polygon" or part.is_empty or part.area <= 0:
            continue  # lines and points left by the clipping
        elif not part.interiors:
            pieces.append(part)
        else:
            x = shapely.Polygon(part.interiors[0]).representative_point().x
            minx, miny, maxx, maxy = part.bounds
            todo += [
                part.intersection(shapely.box(minx - 1, miny - 1, x, maxy + 1)),
                part.intersection(shapely.box(x, miny - 1, maxx + 1, maxy + 1)),
            ]
    return pieces
