"""NAVSIM / OpenScene logs into ``drivelaw.clip/1``: one planning clip per NAVSIM scene token.

The released metadata are per-log pickles (``navsim_logs/<split>/<log>.pkl``, written by
OpenScene's ``create_openscene_metadata.py``): a list of frame dicts in time order at 2 Hz. A
NAVSIM *scene* (``navsim.common.dataloader.filter_scenes``) is a run of consecutive frames of one
log whose token is the frame at ``num_history_frames - 1``; this module cuts the same runs, with
exactly the 8 future frames (4 s at 0.5 s) that drivelaw's planning view needs, so the clip's
only valid anchor is the token frame.
"""

from __future__ import annotations

import argparse
import pickle
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from drivelaw.data.convert.common import (
    Converter,
    DatasetError,
    RawClip,
    Skip,
    Unit,
    path_option,
    yaw_from_quaternion,
)
from drivelaw.data.ego import wrap_angle
from drivelaw.data.schema import COMMAND_UNKNOWN, NAVSIM_EGO, SPLITS

CAMERA = "CAM_F0"
HISTORY_FRAMES = 4
"""NAVSIM's ``num_history_frames``: 1.5 s of history including the current (token) frame."""
FUTURE_FRAMES = 8
"""Future frames: NAVSIM's 8 trajectory poses at 0.5 s (its scene filters load 10; 8 keep one anchor)."""
ANCHOR_INDEX = HISTORY_FRAMES - 1
INTERVAL_US = 500_000
"""NAVSIM_INTERVAL_LENGTH: NAVSIM treats consecutive log frames as exactly 0.5 s apart."""
GAP_TOLERANCE_US = 100_000
"""A recorded gap further than this from 0.5 s means a frame was dropped from the log."""
FOLDER_SPLITS = {"trainval": "train", "test": "test", "mini": "train"}
"""drivelaw split of each OpenScene split folder (without a scene filter)."""

TRUST_HELP = (
    "allow reading the NAVSIM log pickles (navsim_logs/<split>/*.pkl). Unpickling runs arbitrary code "
    "stored in the file, so pass this only for files downloaded from the official OpenScene / NAVSIM source"
)


@dataclass(frozen=True)
class LogRef:
    """What to convert from one log (the picklable ``Unit.ref``)."""

    folder: str
    """OpenScene split folder under ``navsim_logs`` and ``sensor_blobs`` (``trainval``, ``test``, ...)."""
    tokens: tuple[str, ...] | None = None
    """Scene tokens of this log, in log order; ``None``: every ``stride``-th frame with enough context."""
    has_route: bool = False
    """With ``tokens=None``: keep only frames with route roadblocks (a scene filter's ``has_route``)."""


class NavsimConverter(Converter):
    """NAVSIM / OpenScene logs (2 Hz): one CAM_F0 planning clip per scene token, with ego status and agents.

    Layout (NAVSIM docs/install.md; --root is OPENSCENE_DATA_ROOT):
    <root>/navsim_logs/{trainval,test,mini}/<log_name>.pkl and
    <root>/sensor_blobs/{trainval,test,mini}/<log_name>/CAM_F0/<file>.jpg; each frame's
    cams.CAM_F0.data_path is relative to sensor_blobs/<split>. The logs are pickles: they are only
    read with --trust-pickle. Clips: NAVSIM's scene definition with 4 history frames (the token
    frame is the 4th, anchor_index 3) and 8 future frames, 12 frames = 5.5 s, key navsim-<token>.
    Timestamps are the 0.5 s grid around the token frame's timestamp, as NAVSIM treats the frames
    (the recorded ones are in json frame_timestamps_us); a clip whose recorded gaps are off by more
    than 0.1 s (a frame dropped from the log) is skipped, and so is one with a missing CAM_F0 image
    (the separate navtrain sensor download holds current and history frames only, so future frames
    need the full sensor blobs). Poses: ego2global_translation x, y and the yaw of
    ego2global_rotation (w, x, y, z; rear axle); velocity and acceleration: the measured
    ego_dynamic_state (vx, vy, ax, ay, ego frame); commands: the dataset's one-hot driving_command,
    whose order (left, straight, right, unknown) is drivelaw's. Agents: anns.gt_boxes (x, y, z,
    length, width, height, heading in the ego frame) taken to the world with ego2global,
    gt_velocity_3d (lidar frame) with ego2global and lidar2ego, matched across frames by
    track_tokens; every annotated class is kept. Map: omitted (nuPlan's GeoPackage maps need
    geopandas). Splits: with --scene-filter (a NAVSIM scene filter YAML such as
    scene_filter/navtrain.yaml), the clips are its tokens (restricted to its log_names) in the
    split --filter-split (navtrain* -> train, navtest* -> test), searched in every folder under
    navsim_logs; finding the tokens reads each candidate log once before converting, and a token
    in no log is reported as skipped. Without one, every --stride-th frame of every log with enough
    history and future is a clip (with a route or not; default stride 1: one clip per frame, like
    navtrain's frame_interval 1; stride 12 gives non-overlapping clips), split by folder: trainval -> train,
    test -> test, mini -> train; a log in several folders (mini repeats trainval and test logs) is
    taken from the first of trainval, test, mini. Unit: one log.
    """

    source = "navsim"
    default_fps = 2.0
    units_per_shard = 16

    def __init__(
        self,
        root: str | Path,
        trust_pickle: bool = False,
        scene_filter: str | Path | None = None,
        filter_split: str | None = None,
        stride: int = 1,
        **options,
    ) -> None:
        # trust_pickle is a permission, not an option of the output: not recorded.
        super().__init__(root, scene_filter=path_option(scene_filter), filter_split=filter_split, stride=int(stride), **options)
        self.trust_pickle = bool(trust_pickle)
        self.stride = int(stride)
        if self.stride < 1:
            raise DatasetError(f"--stride must be at least 1, got {stride}")
        self.scene_filter = None if scene_filter is None else str(scene_filter)
        if self.scene_filter is None:
            if filter_split is not None:
                raise DatasetError("--filter-split only applies together with --scene-filter")
            self.filter_split = None
            return
        if not Path(self.scene_filter).is_file():
            raise DatasetError(f"scene filter {self.scene_filter} does not exist (--scene-filter)")
        name = Path(self.scene_filter).name
        if filter_split is None:
            filter_split = "train" if name.startswith("navtrain") else "test" if name.startswith("navtest") else None
        if filter_split not in SPLITS:
            raise DatasetError(
                f"give --filter-split {{{','.join(SPLITS)}}} for the scene filter {name}: only navtrain* (train) "
                "and navtest* (test) files have a default"
            )
        self.filter_split = filter_split

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--trust-pickle", action="store_true", help=TRUST_HELP)
        parser.add_argument(
            "--scene-filter", metavar="FILE.yaml",
            help="NAVSIM scene filter YAML (e.g. scene_filter/navtrain.yaml): convert only its tokens (and log_names)",
        )
        parser.add_argument(
            "--filter-split", choices=SPLITS,
            help="drivelaw split of the scene filter's clips (default: train for navtrain*, test for navtest*)",
        )
        parser.add_argument(
            "--stride", type=int, default=1,
            help="without --scene-filter (or one without tokens): a clip every STRIDE frames (default 1: every frame)",
        )

    # -- units -----------------------------------------------------------------------------------

    def units(self, split: str | None) -> list[Unit]:
        if split is not None and split not in SPLITS:
            raise DatasetError(f"split must be one of {SPLITS}, got {split!r}")
        logs_root = self.root / "navsim_logs"
        if not logs_root.is_dir():
            raise DatasetError(
                f"{logs_root} is missing: expected <root>/navsim_logs/<split>/<log>.pkl and "
                "<root>/sensor_blobs/<split>/<log>/CAM_F0/*.jpg (NAVSIM docs/install.md); "
                "--root is the folder OPENSCENE_DATA_ROOT points to"
            )
        if self.scene_filter is not None:
            return self._filter_units(logs_root, split)
        if split == "val":
            raise DatasetError(
                "OpenScene has no validation folder (trainval, test, mini); make one from a scene filter "
                "with --scene-filter FILE.yaml --filter-split val"
            )
        folders = [f for f in FOLDER_SPLITS if (logs_root / f).is_dir()]
        wanted = [f for f in FOLDER_SPLITS if split is None or FOLDER_SPLITS[f] == split]
        if not any(f in folders for f in wanted):
            raise DatasetError(
                f"no {' or '.join(f'navsim_logs/{f}' for f in wanted)} folder under {self.root}: download and "
                "extract the OpenScene metadata (openscene_metadata_<split>.tgz) into it"
            )
        self._require_trust(logs_root)
        owner: dict[str, str] = {}  # log name -> first folder holding it
        for folder in folders:
            for path in self._log_files(logs_root / folder, required=folder in wanted):
                owner.setdefault(path.stem, folder)
        units = [
            Unit(name, FOLDER_SPLITS[folder], LogRef(folder))
            for name, folder in sorted(owner.items())
            if split is None or FOLDER_SPLITS[folder] == split
        ]
        self._require_blobs({u.ref.folder for u in units})
        return units

    def _filter_units(self, logs_root: Path, split: str | None) -> list[Unit]:
        """Units of the scene filter: its logs, each with the filter tokens it holds."""
        if split is not None and split != self.filter_split:
            raise DatasetError(
                f"--split {split} selects nothing: the clips of {Path(self.scene_filter).name} are the "
                f"{self.filter_split} split (--filter-split); pass --split {self.filter_split} or leave it out"
            )
        tokens, log_names, has_route = read_scene_filter(self.scene_filter)
        known = [f for f in FOLDER_SPLITS if (logs_root / f).is_dir()]
        folders = known + sorted(p.name for p in logs_root.iterdir() if p.is_dir() and p.name not in known)
        if not folders:
            raise DatasetError(f"{logs_root} holds no split folder (trainval, test, mini, ...) of log pickles")
        self._require_trust(logs_root)
        owner: dict[str, str] = {}
        for folder in folders:
            for path in self._log_files(logs_root / folder, required=False):
                if log_names is None or path.stem in log_names:
                    owner.setdefault(path.stem, folder)
        where = f"navsim_logs/{{{','.join(folders)}}}"
        absent = ""
        if log_names:
            absent = f"; {len(log_names - owner.keys())} of its {len(log_names)} log_names are not there"
        if tokens is None:
            units = [Unit(n, self.filter_split, LogRef(f, None, has_route)) for n, f in sorted(owner.items())]
            if not units:
                raise DatasetError(f"none of the log_names of {self.scene_filter} are under {where}")
            self._require_blobs({f for f in owner.values()})
            return units

        wanted = set(tokens)
        found: dict[str, list[str]] = {}
        for name, folder in tqdm(sorted(owner.items()), desc="find scene-filter tokens", unit="log", disable=None):
            try:
                hits = [str(f.get("token")) for f in self._load_log(logs_root / folder / f"{name}.pkl")]
            except ValueError as error:
                raise DatasetError(str(error)) from error
            hits = [token for token in hits if token in wanted]
            if hits:
                found[name] = hits
        located = {token for hits in found.values() for token in hits}
        missing = tuple(token for token in tokens if token not in located)
        if not found:
            raise DatasetError(
                f"none of the {len(tokens)} tokens of {self.scene_filter} are in the logs under {where}{absent}: "
                "download the logs of the split it filters (navtrain: trainval, navtest: test)"
            )
        reason = f"scene-filter token in no log under {where} ({len(missing)} of {len(tokens)} tokens{absent})"
        units = [
            Unit(name, self.filter_split, LogRef(owner[name], tuple(hits)))
            for name, hits in sorted(found.items())
        ]
        self.listing_skips = [(f"navsim-{token}", reason) for token in missing]
        self._require_blobs({u.ref.folder for u in units})
        return units

    def _log_files(self, folder: Path, required: bool) -> list[Path]:
        files = sorted(folder.glob("*.pkl"))
        if required and not files:
            raise DatasetError(
                f"{folder} holds no <log_name>.pkl files: the OpenScene metadata download is missing or was not "
                "extracted there"
            )
        return files

    def _require_blobs(self, folders: set[str]) -> None:
        for folder in sorted(folders):
            blobs = self.root / "sensor_blobs" / folder
            if not blobs.is_dir():
                raise DatasetError(
                    f"{blobs} is missing: navsim_logs/{folder} has logs but their camera images are not there; "
                    f"download the {folder} sensor blobs into sensor_blobs/{folder}/<log_name>/CAM_F0/"
                )

    def _require_trust(self, logs_root: Path) -> None:
        if not self.trust_pickle:
            raise DatasetError(
                f"the NAVSIM logs under {logs_root} are Python pickles, and unpickling a file runs any code stored "
                "in it: pass --trust-pickle (trust_pickle=True) only if you downloaded them from the official "
                "OpenScene / NAVSIM source (drivelaw's own shards never contain pickles)"
            )

    def _load_log(self, path: Path) -> list[dict]:
        """The frame dicts of one log pickle, in time order."""
        self._require_trust(path.parent.parent)
        return load_log(path)

    # -- clips -----------------------------------------------------------------------------------

    def clips(self, unit: Unit) -> Iterator[RawClip | Skip]:
        ref: LogRef = unit.ref
        frames = self._load_log(self.root / "navsim_logs" / ref.folder / f"{unit.name}.pkl")
        if ref.tokens is None:
            anchors = [
                i for i in range(ANCHOR_INDEX, len(frames) - FUTURE_FRAMES, self.stride)
                if not ref.has_route or len(frames[i].get("roadblock_ids") or ()) > 0
            ]
        else:
            index = {str(frame.get("token")): i for i, frame in enumerate(frames)}
            anchors = [index[token] for token in ref.tokens if token in index]
        for anchor in anchors:
            yield self._clip(unit, frames, anchor)

    def _clip(self, unit: Unit, frames: list[dict], anchor: int) -> RawClip | Skip:
        key = f"navsim-{frames[anchor].get('token')}"
        later = len(frames) - 1 - anchor
        if anchor < ANCHOR_INDEX or later < FUTURE_FRAMES:
            return Skip(
                key, f"frame {anchor} of log {unit.name} has {anchor} earlier and {later} later frames; a clip needs "
                f"{ANCHOR_INDEX} and {FUTURE_FRAMES}",
            )
        window = frames[anchor - ANCHOR_INDEX : anchor + FUTURE_FRAMES + 1]
        try:
            return self._raw_clip(unit, key, window)
        except (KeyError, TypeError, ValueError, IndexError) as error:
            return Skip(key, f"malformed frame dict in log {unit.name}: {type(error).__name__}: {error}")

    def _raw_clip(self, unit: Unit, key: str, window: list[dict]) -> RawClip | Skip:
        recorded = np.array([int(frame["timestamp"]) for frame in window], dtype=np.int64)
        gaps = np.diff(recorded)
        if (np.abs(gaps - INTERVAL_US) > GAP_TOLERANCE_US).any():
            seconds = np.round(gaps / 1e6, 3).tolist()
            return Skip(key, f"frames are not 0.5 s apart (gaps {seconds} s): the log misses a frame")
        blobs = self.root / "sensor_blobs" / unit.ref.folder
        images = [blobs / frame["cams"][CAMERA]["data_path"] for frame in window]
        absent = [path for path in images if not path.is_file()]
        if absent:
            return Skip(key, f"{len(absent)} of {len(images)} {CAMERA} images missing, e.g. {absent[0]}")

        poses = world_poses(window)  # (T, 3)
        yaw = poses[:, 2]
        dynamic = np.array([np.asarray(frame["ego_dynamic_state"], np.float64)[:4] for frame in window])
        current = window[ANCHOR_INDEX]
        return RawClip(
            key=key,
            scene=unit.name,
            split=unit.split,
            # NAVSIM's frame spacing, not the recorded jitter: future pose k is exactly frame anchor + k.
            timestamps_us=recorded[ANCHOR_INDEX] + (np.arange(len(window)) - ANCHOR_INDEX) * INTERVAL_US,
            frames=images,
            camera={"name": CAMERA, "intrinsics": np.asarray(current["cams"][CAMERA]["cam_intrinsic"], float).tolist()},
            poses=poses,
            velocity=dynamic[:, :2],
            acceleration=dynamic[:, 2:4],
            agents=frame_agents(window, yaw),
            commands=np.array([command_index(frame["driving_command"]) for frame in window]),
            ego_shape=NAVSIM_EGO,  # the Pacifica at its rear-axle pose, as NAVSIM scores it
            extra={
                "token": str(current["token"]),
                "log_name": str(current.get("log_name", unit.name)),
                "log_split": unit.ref.folder,
                "anchor_index": ANCHOR_INDEX,
                "map_location": str(current.get("map_location", "")),
                "roadblock_ids": [str(r) for r in current.get("roadblock_ids") or ()],
                "nuplan_scene_token": str(current.get("scene_token", "")),
                "frame_timestamps_us": [int(t) for t in recorded],
            },
        )


def world_poses(frames: list[dict]) -> np.ndarray:
    """World x, y (m) and yaw (rad) of each frame dict's ``ego2global`` (rear axle): ``(T, 3)`` float64."""
    translation = np.array([np.asarray(frame["ego2global_translation"], np.float64)[:2] for frame in frames])
    rotation = np.array([np.asarray(frame["ego2global_rotation"], np.float64)[:4] for frame in frames])
    yaw = yaw_from_quaternion(rotation[:, 0], rotation[:, 1], rotation[:, 2], rotation[:, 3])
    return np.column_stack([translation, yaw])


def load_log(path: Path) -> list[dict]:
    """The frame dicts of one OpenScene log pickle, in time order. Unpickling runs code stored in the
    file: callers ask for ``--trust-pickle`` first (:data:`TRUST_HELP`)."""
    try:
        with open(path, "rb") as handle:
            frames = pickle.load(handle)  # only reached with --trust-pickle (TRUST_HELP)
    except Exception as error:  # unpickling raises anything; a ValueError skips just this log
        raise ValueError(f"cannot unpickle {path} ({type(error).__name__}: {error}); re-download or re-extract it") from error
    if not isinstance(frames, list) or not all(isinstance(frame, dict) for frame in frames):
        raise ValueError(f"{path} is not a NAVSIM log: expected a list of frame dicts")
    return frames


def read_scene_filter(path: str | Path) -> tuple[list[str] | None, set[str] | None, bool]:
    """``(tokens, log_names, has_route)`` of a NAVSIM scene filter YAML (``None``: no restriction)."""
    import yaml

    try:
        with open(path, encoding="utf-8") as handle:
            # The C loader when built: navtrain lists ~100k tokens. Both are the safe loader.
            spec = yaml.load(handle, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError as error:
        raise DatasetError(f"scene filter {path} is not valid YAML: {error}") from None
    if not isinstance(spec, dict) or not ({"tokens", "log_names"} & spec.keys()):
        raise DatasetError(
            f"{path} is not a NAVSIM scene filter (no tokens / log_names): pass the file under "
            "train_test_split/scene_filter/, not the train_test_split config that names it"
        )
    tokens, log_names = spec.get("tokens"), spec.get("log_names")
    for field, value in (("tokens", tokens), ("log_names", log_names)):
        if value is not None and not isinstance(value, list):
            raise DatasetError(f"scene filter {path}: {field} must be a list or null, got {type(value).__name__}")
    tokens = None if tokens is None else list(dict.fromkeys(str(token) for token in tokens))
    log_names = None if log_names is None else {str(name) for name in log_names}
    return tokens, log_names, bool(spec.get("has_route", False))


def command_index(one_hot) -> int:
    """Index of NAVSIM's one-hot ``driving_command`` (left, straight, right, unknown); unknown if empty."""
    values = np.asarray(one_hot, dtype=np.float64).reshape(-1)
    return int(np.argmax(values)) if values.size == 4 and values.max() > 0 else COMMAND_UNKNOWN


def frame_agents(window: list[dict], ego_yaw: np.ndarray) -> np.ndarray | None:
    """World agents of a run of frames, one column per ``track_token``: float32 ``[T, A, 8]``.

    ``anns.gt_boxes`` rows are x, y, z, length, width, height, heading in the ego frame
    (OpenScene subtracts the ego pose and yaw); ``gt_velocity_3d`` is in the lidar frame: OpenScene's
    writer (``DriveEngine/process_data/create_openscene_metadata.py``) takes nuPlan's global box
    velocity through the inverse ego2global rotation, then the inverse lidar2ego one, and
    ``ego2global @ lidar2ego`` undoes both. (NAVSIM's scenario builder, ``annotations_to_detection_tracks``,
    rotates it by the ego heading alone, as if it were ego-frame: the two differ by lidar2ego's rotation.)
    ``None`` when no frame has ``anns`` (e.g. private test logs).
    """
    if not any("anns" in frame for frame in window):
        return None
    columns: dict[str, int] = {}
    rows: list[tuple[int, int, np.ndarray]] = []  # (frame, column, agent row)
    for t, frame in enumerate(window):
        anns = frame.get("anns")
        if not anns:
            continue
        boxes = np.asarray(anns["gt_boxes"], np.float64).reshape(-1, 7)
        velocity = np.asarray(anns["gt_velocity_3d"], np.float64).reshape(-1, 3)
        ego2global = np.asarray(frame["ego2global"], np.float64).reshape(4, 4)
        lidar2ego = np.asarray(frame.get("lidar2ego", np.eye(4)), np.float64).reshape(4, 4)
        position = boxes[:, :3] @ ego2global[:3, :3].T + ego2global[:3, 3]
        world_velocity = np.nan_to_num(velocity) @ (ego2global[:3, :3] @ lidar2ego[:3, :3]).T
        heading = wrap_angle(boxes[:, 6] + ego_yaw[t])
        for i, track in enumerate(anns["track_tokens"]):
            column = columns.setdefault(str(track), len(columns))
            row = [1.0, position[i, 0], position[i, 1], heading[i], boxes[i, 3], boxes[i, 4], *world_velocity[i, :2]]
            rows.append((t, column, np.array(row)))
    agents = np.zeros((len(window), len(columns), 8), np.float32)
    for t, column, row in rows:
        agents[t, column] = row
    return agents
