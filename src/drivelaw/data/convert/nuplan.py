"""nuPlan v1.1 log databases (SQLite) and camera blobs into ``drivelaw.clip/1`` clips.

The facts this reads are the nuplan-devkit's: the table and column names of
``nuplan/database/nuplan_db_orm/*.py`` and ``docs/nuplan_schema.md``, the SQL of
``nuplan/database/nuplan_db/nuplan_scenario_queries.py`` and the folder layout of
``docs/dataset_setup.md``. Tokens are 8-byte BLOBs (the devkit's ``HexLen8``); they are written
out as hex, the devkit's string form.
"""

from __future__ import annotations

import argparse
import sqlite3
from collections.abc import Iterator
from contextlib import closing
from functools import partial
from pathlib import Path
from urllib.parse import quote

import numpy as np

from drivelaw.data.convert.common import (
    Converter,
    DatasetError,
    RawClip,
    Skip,
    Unit,
    path_option,
    yaw_from_quaternion,
)
from drivelaw.data.ego import nearest_frames
from drivelaw.data.schema import NAVSIM_EGO

VERSION = "nuplan-v1.1"
REQUIRED_TABLES = ("log", "camera", "image", "ego_pose", "lidar_pc", "lidar_box", "track", "category")
SPLIT_FOLDERS = {"val": "val", "test": "test", "trainval": "train", "train": "train", "mini": "train"}
"""Split folder name -> split; ``train_<city>`` folders (the unpacked archives) are train too."""
LIDAR_MATCH_US = 50_000
"""Boxes come from the lidar_pc (20 Hz) nearest an output frame's time; none within this -> no
boxes that frame."""
SQL_CHUNK = 500
"""Tokens per ``IN (...)`` query, under SQLite's bound-parameter limit (999 in old builds)."""


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def connect(path: Path) -> sqlite3.Connection:
    """Open a log database read-only (the URI is quoted so odd characters in paths survive)."""
    return sqlite3.connect(f"file:{quote(str(path.resolve()))}?mode=ro", uri=True)


def folder_split(name: str) -> str | None:
    """Split of a folder of ``.db`` files by its name; ``None`` for a folder that is not a split."""
    return SPLIT_FOLDERS.get(name) or ("train" if name.startswith("train_") else None)


def read_log_list(path: str | Path, option: str = "--val-logs") -> frozenset[str]:
    """Log names of a text file, one a line; ``#`` comments, blank lines, a ``- `` or ``.db`` ignored.

    The ``- `` lets a list cut from the devkit's splitter YAML be used as it is.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"log list {path} does not exist ({option} takes a text file, one log name a line)")
    names = set()
    for line in path.read_text().splitlines():
        name = line.split("#", 1)[0].strip().removeprefix("- ").strip()
        if name:
            names.add(name.removesuffix(".db"))
    return frozenset(names)


class NuPlanConverter(Converter):
    """nuPlan v1.1: front-camera clips cut from each log database, ego poses and tracked boxes.

    Layout (the devkit's docs/dataset_setup.md): --root is the folder holding nuplan-v1.1 (the
    devkit's NUPLAN_DATA_ROOT, e.g. ~/nuplan/dataset); log databases are
    nuplan-v1.1/splits/<split>/<log>.db and images nuplan-v1.1/sensor_blobs/<log>/CAM_F0/<token>.jpg
    (image.filename_jpg is relative to sensor_blobs). --db-dir replaces nuplan-v1.1/splits (a
    folder of split folders, or of .db files) and --sensor-root replaces nuplan-v1.1/sensor_blobs.

    Splits: split folders mini, trainval, train and train_<city> (the unpacked archives) are
    train, except the logs named in --val-logs / --test-logs (text files, one log name a line; the
    devkit assigns val and test by log name in nuplan/planning/script/config/common/splitter/nuplan.yaml,
    whose "- <log>" lines under val: / test: can be pasted in as they are) which are val / test; a
    val folder is val, a test folder test.
    Other folders are ignored. A log in several folders (mini repeats trainval logs) is converted
    once, from val, test, trainval, train, train_<city>, mini in that order.

    One unit is one log. Its --camera images (default CAM_F0, 10 Hz) are cut into consecutive
    clips of --clip-seconds (default 20): key nuplan-<log>-<first image index> (dots of the log
    name become dashes); a last partial clip shorter than half of that is dropped. Ego pose per
    image from image.ego_pose_token: x, y and yaw from the quaternion (nuPlan's ego pose is the
    rear axle); vx, vy, acceleration_x, acceleration_y are measured in the ego frame (docs:
    "local coordinates") and stored as they are, not differenced. Agents: the lidar_box rows of
    the lidar_pc (20 Hz) nearest each output frame's time (where the ego pose is interpolated;
    at most 25 ms off, not the image's up to 50 ms), one agent per track token in the clip, world x, y,
    yaw, length, width and vx, vy (world, next to the global box pose in the devkit); static
    objects are included, their categories are in the json (agent_categories), a missing
    velocity is 0. Left out: camera intrinsics (camera.intrinsic is a Python pickle, which this
    project never loads, so intrinsics are null; the image size is kept), lidar, and the map
    (map.json omitted: nuPlan maps are GeoPackage files that need geopandas). Logs without
    images of the camera (nuPlan ships sensor data for a subset of logs) or without their
    sensor_blobs folder are skipped with the reason.
    """

    source = "nuplan"
    default_fps = 8.0
    units_per_shard = 1

    def __init__(
        self,
        root: str | Path,
        db_dir: str | Path | None = None,
        sensor_root: str | Path | None = None,
        camera: str = "CAM_F0",
        clip_seconds: float = 20.0,
        val_logs: str | Path | None = None,
        test_logs: str | Path | None = None,
        **options,
    ) -> None:
        if not clip_seconds > 0:
            raise ValueError(f"clip_seconds must be positive, got {clip_seconds}")
        super().__init__(
            root, db_dir=path_option(db_dir), sensor_root=path_option(sensor_root), camera=camera,
            clip_seconds=float(clip_seconds), val_logs=path_option(val_logs), test_logs=path_option(test_logs),
            **options,
        )  # fmt: skip
        self.db_dir = None if db_dir is None else Path(db_dir)
        self.sensor_root = Path(sensor_root) if sensor_root is not None else self.root / VERSION / "sensor_blobs"
        self.camera = camera
        self.clip_us = int(round(clip_seconds * 1e6))
        self.val_logs = frozenset() if val_logs is None else read_log_list(val_logs, "--val-logs")
        self.test_logs = frozenset() if test_logs is None else read_log_list(test_logs, "--test-logs")
        both = sorted(self.val_logs & self.test_logs)
        if both:
            raise DatasetError(f"{len(both)} log(s) are in both --val-logs and --test-logs, e.g. {both[0]}")

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--db-dir", help=f"folder of split folders or .db files (default <root>/{VERSION}/splits)")
        parser.add_argument("--sensor-root", help=f"camera blob root (default <root>/{VERSION}/sensor_blobs)")
        parser.add_argument("--camera", default="CAM_F0", help="camera channel (default CAM_F0)")
        parser.add_argument(
            "--clip-seconds", type=_positive_float, default=20.0, help="clip length in seconds (default 20)"
        )
        parser.add_argument("--val-logs", metavar="FILE", help="text file of log names that are val (one a line)")
        parser.add_argument("--test-logs", metavar="FILE", help="text file of log names that are test (one a line)")

    # -----------------------------------------------------------------------------------------
    # Layout
    # -----------------------------------------------------------------------------------------

    def _splits_dir(self) -> Path:
        if self.db_dir is not None:
            if not self.db_dir.is_dir():
                raise DatasetError(f"--db-dir {self.db_dir} does not exist or is not a folder")
            return self.db_dir
        version = self.root / VERSION
        if not version.is_dir():
            hint = " (--root is the folder that holds it, the parent of splits/)" if (self.root / "splits").is_dir() else ""
            raise DatasetError(
                f"no {VERSION} folder in {self.root}{hint}; found: {_listing(self.root)}. Unpack the nuPlan "
                f"v1.1 archives there (devkit docs/dataset_setup.md) or pass --db-dir and --sensor-root"
            )
        splits = version / "splits"
        if not splits.is_dir():
            raise DatasetError(
                f"no splits folder in {version}; found: {_listing(version)}. The log databases belong in "
                f"{splits}/<split>/<log>.db (or pass --db-dir)"
            )
        return splits

    def _db_folders(self, splits: Path) -> list[tuple[Path, str | None]]:
        """``(folder, split by folder name)`` of every folder of ``.db`` files, in dedup priority."""
        folders = [(path, folder_split(path.name)) for path in sorted(splits.iterdir()) if path.is_dir()]
        folders = [(path, split) for path, split in folders if split is not None and any(path.glob("*.db"))]
        folders.sort(key=lambda item: (_folder_rank(item[0].name), item[0].name))
        if any(splits.glob("*.db")):  # --db-dir pointing at the .db files themselves
            folders.append((splits, folder_split(splits.name) or "train"))
        if not folders:
            raise DatasetError(
                f"no .db files in {splits} or in its split folders ({', '.join(SPLIT_FOLDERS)}, train_<city>); "
                f"found: {_listing(splits)}. Is the download unpacked?"
            )
        return folders

    def units(self, split: str | None) -> list[Unit]:
        splits = self._splits_dir()
        if not self.sensor_root.is_dir():
            raise DatasetError(
                f"no camera blob folder {self.sensor_root} (<log>/{self.camera}/*.jpg): download and unpack "
                f"the nuPlan sensor archives there, or pass --sensor-root"
            )
        units, seen = [], set()
        for folder, folder_default in self._db_folders(splits):
            for path in sorted(folder.glob("*.db")):
                log = path.stem
                if log in seen:
                    continue
                seen.add(log)
                log_split = folder_default
                if folder_default == "train":
                    log_split = "val" if log in self.val_logs else "test" if log in self.test_logs else "train"
                if split is None or log_split == split:
                    check_tables(path)
                    units.append(Unit(log, log_split, path))
        return sorted(units, key=lambda unit: unit.name)

    # -----------------------------------------------------------------------------------------
    # One log
    # -----------------------------------------------------------------------------------------

    def clips(self, unit: Unit) -> Iterator[RawClip | Skip]:
        path = Path(unit.ref)
        try:
            with closing(connect(path)) as db:
                yield from self._log_clips(db, unit, path)
        except sqlite3.Error as error:  # not a ValueError: the job would not catch it
            raise DatasetError(f"{path}: {error} (is the download complete?)") from error

    def _log_clips(self, db: sqlite3.Connection, unit: Unit, path: Path) -> Iterator[RawClip | Skip]:
        log = unit.name
        log_key = f"nuplan-{log.replace('.', '-')}"
        cameras = db.execute("SELECT width, height FROM camera WHERE channel = ?", (self.camera,)).fetchall()
        if not cameras:
            channels = sorted({row[0] for row in db.execute("SELECT channel FROM camera")})
            yield Skip(log_key, f"no {self.camera} camera in {path} (channels: {', '.join(channels) or 'none'})")
            return
        rows = db.execute(
            """
            SELECT img.filename_jpg, img.timestamp, ep.x, ep.y, ep.qw, ep.qx, ep.qy, ep.qz,
                   ep.vx, ep.vy, ep.acceleration_x, ep.acceleration_y
            FROM image AS img
              INNER JOIN camera AS cam ON cam.token = img.camera_token
              INNER JOIN ego_pose AS ep ON ep.token = img.ego_pose_token
            WHERE cam.channel = ? AND img.filename_jpg IS NOT NULL AND img.timestamp IS NOT NULL
            ORDER BY img.timestamp ASC
            """,
            (self.camera,),
        ).fetchall()
        if not rows:
            yield Skip(log_key, f"no {self.camera} images in {path} (nuPlan has camera data for part of its logs only)")
            return
        folder = (self.sensor_root / rows[0][0]).parent
        if not folder.is_dir():
            yield Skip(log_key, f"no sensor blobs folder {folder}: download this log's camera archive or fix --sensor-root")
            return

        timestamps = np.array([row[1] for row in rows], dtype=np.int64)
        keep = np.unique(timestamps, return_index=True)[1]  # sorted, duplicates dropped
        rows = [rows[i] for i in keep]
        timestamps = timestamps[keep]
        files = [self.sensor_root / row[0] for row in rows]
        values = np.array([row[2:] for row in rows], dtype=np.float64)  # NULL -> nan
        poses = np.stack([values[:, 0], values[:, 1], yaw_from_quaternion(*values[:, 2:6].T)], axis=-1)
        motion = np.nan_to_num(values[:, 6:10])  # vx, vy, ax, ay (ego frame); a missing one is 0

        log_row = db.execute("SELECT logfile, location, map_version, vehicle_name FROM log").fetchone() or (None,) * 4
        width, height = cameras[0]
        camera = {
            "name": self.camera,
            "intrinsics": None,  # camera.intrinsic is a pickle; not loaded (see the class docstring)
            "width": None if width is None else int(width),
            "height": None if height is None else int(height),
        }
        lidar = db.execute("SELECT token, timestamp FROM lidar_pc ORDER BY timestamp ASC").fetchall()
        lidar_tokens = [row[0] for row in lidar]
        lidar_times = np.array([row[1] for row in lidar], dtype=np.int64)

        for start, end in clip_ranges(timestamps, self.clip_us):
            span, key = slice(start, end), f"{log_key}-{start:06d}"
            if not np.isfinite(poses[span]).all():
                yield Skip(key, f"ego_pose rows with NULL x, y or quaternion in {path}")
                continue
            yield RawClip(
                key=key,
                scene=log,
                split=unit.split,
                timestamps_us=timestamps[span],
                frames=files[span],
                camera=camera,
                poses=poses[span],
                velocity=motion[span, 0:2],
                acceleration=motion[span, 2:4],
                # Boxes of the lidar_pc nearest each output time (not each image's).
                agents_at=partial(log_agents, path, lidar_tokens, lidar_times),
                ego_shape=NAVSIM_EGO,  # nuPlan's Pacifica at its rear-axle pose
                extra={
                    "log_name": log,
                    "logfile": log_row[0],
                    "location": log_row[1],
                    "map_version": log_row[2],
                    "vehicle_name": log_row[3],
                    "first_image_index": int(start),
                },
            )

    @staticmethod
    def _agents(
        db: sqlite3.Connection, times: np.ndarray, lidar_tokens: list[bytes], lidar_times: np.ndarray
    ) -> tuple[np.ndarray, dict]:
        """Boxes of the lidar_pc nearest each of ``times``: float32 ``[T, A, 8]`` and the json
        ``agent_tracks`` (track tokens) and ``agent_categories`` of its columns."""
        agents = np.zeros((len(times), 0, 8), np.float32)
        if len(lidar_times) < 2:
            return agents, {"agent_tracks": [], "agent_categories": []}
        index = nearest_frames(lidar_times, times, tolerance_us=np.inf)
        matched = np.abs(lidar_times[index] - times) <= LIDAR_MATCH_US
        frames_of: dict[bytes, list[int]] = {}
        for frame in np.flatnonzero(matched):
            frames_of.setdefault(lidar_tokens[index[frame]], []).append(int(frame))
        tokens = list(frames_of)
        rows = []
        for chunk in range(0, len(tokens), SQL_CHUNK):
            part = tokens[chunk : chunk + SQL_CHUNK]
            rows += db.execute(
                f"""
                SELECT lb.lidar_pc_token, lb.track_token, lb.x, lb.y, lb.yaw, lb.length, lb.width, lb.vx, lb.vy,
                       c.name
                FROM lidar_box AS lb
                  LEFT JOIN track AS t ON t.token = lb.track_token
                  LEFT JOIN category AS c ON c.token = t.category_token
                WHERE lb.lidar_pc_token IN ({",".join("?" * len(part))}) AND lb.track_token IS NOT NULL
                """,
                part,
            ).fetchall()
        first_seen: dict[bytes, tuple[int, str]] = {}
        for row in rows:
            when = min(frames_of[row[0]])
            if row[1] not in first_seen or when < first_seen[row[1]][0]:
                first_seen[row[1]] = (when, row[9] or "unknown")
        # Agents in order of first appearance, then token: stable across runs.
        order = sorted(first_seen, key=lambda track: (first_seen[track][0], track))
        column = {track: i for i, track in enumerate(order)}
        agents = np.zeros((len(times), len(order), 8), np.float32)
        for row in rows:
            state = np.nan_to_num(np.array([1.0, *row[2:9]], dtype=np.float64))
            for frame in frames_of[row[0]]:
                agents[frame, column[row[1]]] = state
        return agents, {"agent_tracks": [_hex(track) for track in order], "agent_categories": [first_seen[track][1] for track in order]}


def log_agents(
    path: Path, lidar_tokens: list[bytes], lidar_times: np.ndarray, times: np.ndarray
) -> tuple[np.ndarray, dict]:
    """``RawClip.agents_at`` of a log: :meth:`NuPlanConverter._agents` on its own connection, so
    it works after :meth:`NuPlanConverter.clips` has closed its one."""
    try:
        with closing(connect(path)) as db:
            return NuPlanConverter._agents(db, times, lidar_tokens, lidar_times)
    except sqlite3.Error as error:
        raise DatasetError(f"{path}: {error} (is the download complete?)") from error


def clip_ranges(timestamps_us: np.ndarray, clip_us: int) -> list[tuple[int, int]]:
    """``(start, end)`` image index ranges of consecutive clips of ``clip_us`` microseconds.

    A clip holds the images in ``[t_start, t_start + clip_us)``; the last one is kept only if it
    covers at least half a clip (its span plus one frame period).
    """
    timestamps = np.asarray(timestamps_us, dtype=np.int64)
    period = float(np.median(np.diff(timestamps))) if len(timestamps) > 1 else 0.0
    ranges, start = [], 0
    while start < len(timestamps):
        end = int(np.searchsorted(timestamps, timestamps[start] + clip_us, side="left"))
        if end == len(timestamps) and timestamps[-1] - timestamps[start] + period < 0.5 * clip_us:
            break
        ranges.append((start, end))
        start = end
    return ranges


def check_tables(path: Path) -> None:
    """Raise :class:`DatasetError` if ``path`` is not a nuPlan log database with the tables used."""
    try:
        with closing(connect(path)) as db:
            names = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type IN ('table', 'view')")}
    except sqlite3.Error as error:
        raise DatasetError(f"{path} is not a readable SQLite database ({error}): is the download complete?") from error
    missing = [table for table in REQUIRED_TABLES if table not in names]
    if missing:
        raise DatasetError(
            f"{path} has no table {', '.join(missing)} (a nuPlan v1.1 log database has "
            f"{', '.join(REQUIRED_TABLES)}): is the download complete?"
        )


def _folder_rank(name: str) -> float:
    """Which copy of a log wins when folders repeat it: val, test, trainval, train, train_<city>, mini."""
    order = ["val", "test", "trainval", "train", "mini"]
    return order.index(name) if name in order else 3.5


def _hex(token: bytes | str) -> str:
    """The devkit's string form of a token: BLOB -> hex (a text token is kept)."""
    return token.hex() if isinstance(token, bytes) else str(token)


def _listing(folder: Path, limit: int = 12) -> str:
    names = sorted(path.name + ("/" if path.is_dir() else "") for path in folder.iterdir())
    if not names:
        return "nothing"
    return ", ".join(names[:limit]) + (f", ... ({len(names)} entries)" if len(names) > limit else "")
