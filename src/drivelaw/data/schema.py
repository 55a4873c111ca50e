"""The ``drivelaw.clip/1`` shard contract: one WebDataset sample is one front-camera clip.

Keys of a sample (WebDataset strips the leading dot of the suffix):

======================  ====================================================================
``mp4``                 frames at constant ``meta.fps``, RGB, ``meta.width`` x ``meta.height``
``ego.npy``             float32 ``[T, 8]``: x, y, yaw (world; m, rad), vx, vy, ax, ay
                        (ego frame; m/s, m/s^2), yaw_rate (rad/s). Omitted only for video-only
                        sources, whose ``json`` says ``"has_ego": false``.
``json``                :data:`META_FIELDS` (see :func:`validate_meta`), optionally ``ego_shape``:
                        ``{"length", "width", "pose_to_center"}`` in metres (:class:`EgoShape`)
``agents.npy``          optional float32 ``[T, A, 8]``: valid, x, y, yaw, length, width, vx, vy (world)
``map.json``            optional: ``drivable_area`` polygons and ``lane_centerlines`` (world, m)
======================  ====================================================================

No pickle anywhere: arrays are ``.npy`` read with ``allow_pickle=False``, metadata is JSON.
"""

from __future__ import annotations

import functools
import io
import json
import math
from dataclasses import astuple, dataclass
from typing import Any

import numpy as np

SCHEMA = "drivelaw.clip/1"

# Column layout of ego.npy and agents.npy; index with these instead of bare numbers.
EGO_FIELDS = ("x", "y", "yaw", "vx", "vy", "ax", "ay", "yaw_rate")
EGO = {name: i for i, name in enumerate(EGO_FIELDS)}
AGENT_FIELDS = ("valid", "x", "y", "yaw", "length", "width", "vx", "vy")
AGENT = {name: i for i, name in enumerate(AGENT_FIELDS)}

# Driving commands, NAVSIM's one-hot order.
COMMANDS = ("left", "straight", "right", "unknown")
COMMAND_LEFT, COMMAND_STRAIGHT, COMMAND_RIGHT, COMMAND_UNKNOWN = range(4)

SPLITS = ("train", "val", "test")

META_FIELDS: dict[str, type | tuple[type, ...]] = {
    "schema": str,
    "source": str,
    "scene": str,
    "split": str,
    "fps": (int, float),
    "width": int,
    "height": int,
    "num_frames": int,
    "timestamps_us": list,
    "command": list,
    "camera": dict,
}


class SchemaError(ValueError):
    """A sample that does not follow ``drivelaw.clip/1``; the message names the key and the fix."""


# ---------------------------------------------------------------------------------------------
# Ego geometry
# ---------------------------------------------------------------------------------------------

EGO_SHAPE_FIELDS = ("length", "width", "pose_to_center")
"""Keys of ``json["ego_shape"]`` and columns of the planning batch's ``ego_shape`` ``(B, 3)``."""


@dataclass(frozen=True)
class EgoShape:
    """The ego footprint that collisions and drivable-area checks use: a ``length`` x ``width`` box
    whose centre lies ``pose_to_center`` ahead of the pose ``ego.npy`` records, along its heading.

    A clip's ``json`` carries it as ``"ego_shape": {"length": .., "width": .., "pose_to_center": ..}``
    (metres). Defaults: the size of the ST-P3/UniAD protocols' box, centred at the pose.
    """

    length: float = 4.084
    """Length along the heading, metres."""
    width: float = 1.85
    """Width, metres."""
    pose_to_center: float = 0.0
    """Distance from the pose to the box centre along the heading, metres (> 0 for rear-axle poses)."""

    def to_json(self) -> dict:
        """The ``json["ego_shape"]`` object."""
        return {name: float(value) for name, value in zip(EGO_SHAPE_FIELDS, astuple(self))}

    def as_array(self) -> np.ndarray:
        """float32 ``(3,)``: length, width, pose_to_center (the planning batch's ``ego_shape`` row)."""
        return np.asarray(astuple(self), dtype=np.float32)


STP3_BOX_AHEAD_OF_LIDAR_M = 0.5
"""ST-P3 / UniAD / VAD place their ego box 0.5 m ahead of the LiDAR along the heading (their planning
metrics' footprint; SparseDrive's collision check says "follow uniad, add a 0.5m offset")."""
NUSCENES_LIDAR_FORWARD_M = 0.96
"""LIDAR_TOP's forward offset from the rear axle (the nuScenes ego frame's origin), metres: 0.9437
and 0.9858 in the calibrations of nuScenes' two cars. The converter reads each scene's own; this is
the box of nuScenes clips whose ``json`` has no ``ego_shape``."""


def nuscenes_ego(lidar_forward_m: float = NUSCENES_LIDAR_FORWARD_M) -> EgoShape:
    """The ego box of the ST-P3 / UniAD planning metrics (``PlanningMetric``: ``ego_width, ego_length
    = 1.85, 4.084``) for nuScenes' rear-axle poses: their trajectories are LiDAR-frame and their box
    sits :data:`STP3_BOX_AHEAD_OF_LIDAR_M` ahead of the LiDAR, so its centre is ``lidar_forward_m +
    0.5`` m ahead of the rear axle (about 1.46 m; a box centred at the rear axle would reach only
    2 m forward and miss what the car's front hits)."""
    return EgoShape(pose_to_center=lidar_forward_m + STP3_BOX_AHEAD_OF_LIDAR_M)  # the defaults' ST-P3 size


NUSCENES_EGO = nuscenes_ego()
"""nuScenes clips without their own ``ego_shape``: the ST-P3 / UniAD box at the fleet's LiDAR offset."""
NAVSIM_EGO = EgoShape(5.176, 2.297, 1.461)
"""NAVSIM / nuPlan: nuplan-devkit's ``get_pacifica_parameters()`` (length 5.176, width 2.297,
``rear_axle_to_center`` 1.461), which NAVSIM's PDM score uses; their poses are rear-axle poses."""
SYNTHETIC_EGO = EgoShape(4.6, 1.9, 0.0)
"""The synthetic world's ego car (``drivelaw.data.synth.world.WorldParams.ego_length_m`` /
``ego_width_m``); the world places a vehicle by its centre, so the pose is the box centre."""
DEFAULT_EGO = EgoShape()
"""The box of a clip of an unknown source without ``json["ego_shape"]``: the ST-P3 / UniAD size,
centred at the pose (where such a pose sits in the car is not known)."""
SOURCE_EGO_SHAPES = {"nuscenes": NUSCENES_EGO, "navsim": NAVSIM_EGO, "nuplan": NAVSIM_EGO, "synthetic": SYNTHETIC_EGO}
"""Per source, the box its clips were written with: shards converted before ``json["ego_shape"]``
existed read with their dataset's box, other sources with :data:`DEFAULT_EGO`."""


def ego_shape_of(meta: dict) -> EgoShape:
    """The ego box of a clip (or derived sample) ``json``: its ``ego_shape``, else its source's
    (:data:`SOURCE_EGO_SHAPES`), else :data:`DEFAULT_EGO`. ``meta`` is assumed validated."""
    if "ego_shape" in meta:
        return EgoShape(*(float(meta["ego_shape"][name]) for name in EGO_SHAPE_FIELDS))
    return SOURCE_EGO_SHAPES.get(str(meta.get("source")), DEFAULT_EGO)


def validate_ego_shape(value: Any) -> None:
    """``json["ego_shape"]``: exactly :data:`EGO_SHAPE_FIELDS`, length and width positive, all finite (m)."""
    example = '{"length": 5.176, "width": 2.297, "pose_to_center": 1.461}'
    if not isinstance(value, dict) or set(value) != set(EGO_SHAPE_FIELDS):
        found = sorted(value) if isinstance(value, dict) else type(value).__name__
        raise SchemaError(f"json ego_shape is {found}, expected an object with {list(EGO_SHAPE_FIELDS)} in metres, e.g. {example}")
    for name in EGO_SHAPE_FIELDS:
        number = value[name]
        if isinstance(number, bool) or not isinstance(number, (int, float)) or not math.isfinite(number):
            raise SchemaError(f"json ego_shape.{name} is {number!r}, expected a finite number of metres")
        if name != "pose_to_center" and number <= 0:
            raise SchemaError(f"json ego_shape.{name} is {number!r} m; the ego box needs a positive {name}")


# ---------------------------------------------------------------------------------------------
# Encoding / decoding of single fields
# ---------------------------------------------------------------------------------------------


def encode_npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def decode_npy(data: bytes) -> np.ndarray:
    """A ``.npy`` file's bytes -> a writable array, as ``np.load`` reads it (and fails on it).

    A shard's headers repeat from sample to sample, so each distinct header is parsed once: a planning
    sample holds ten small arrays, and ``np.load`` spent most of its 20 us each on the header."""
    try:
        size = 2 if data[6] == 1 else 4  # header-length bytes: format 1.0, or 2.0 / 3.0
        end = 8 + size + int.from_bytes(data[8 : 8 + size], "little")
        shape, fortran_order, dtype = _npy_header(bytes(data[:end]))
        array = np.frombuffer(data, dtype, count=math.prod(shape), offset=end)
    except (ValueError, IndexError, TypeError):
        return np.load(io.BytesIO(data), allow_pickle=False)  # malformed: numpy's own error
    return array.reshape(shape, order="F" if fortran_order else "C").copy()


@functools.lru_cache(maxsize=1024)
def _npy_header(header: bytes) -> tuple[tuple[int, ...], bool, np.dtype]:
    """``(shape, fortran_order, dtype)`` of a ``.npy`` header (magic string included)."""
    stream = io.BytesIO(header)
    major, _ = np.lib.format.read_magic(stream)
    read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
    shape, fortran_order, dtype = read(stream)
    if dtype.hasobject:
        raise ValueError("object arrays are not allowed")  # np.load(allow_pickle=False) says why
    return shape, fortran_order, dtype


def encode_json(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode("utf-8")


def decode_json(data: bytes) -> Any:
    return json.loads(data.decode("utf-8"))


# ---------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------


def validate_meta(meta: dict) -> None:
    """Check the ``json`` of a clip sample; raise :class:`SchemaError` naming the bad field."""
    if not isinstance(meta, dict):
        raise SchemaError(f"json must be an object, got {type(meta).__name__}")
    for field, kind in META_FIELDS.items():
        if field not in meta:
            raise SchemaError(f"json is missing field {field!r} (required by {SCHEMA})")
        if not isinstance(meta[field], kind) or isinstance(meta[field], bool):
            raise SchemaError(f"json field {field!r} has type {type(meta[field]).__name__}, expected {kind}")
    if meta["schema"] != SCHEMA:
        raise SchemaError(f"json schema is {meta['schema']!r}, this reader understands {SCHEMA!r}")
    if meta["split"] not in SPLITS:
        raise SchemaError(f"json split is {meta['split']!r}, expected one of {SPLITS}")
    num_frames = meta["num_frames"]
    if num_frames < 1 or meta["fps"] <= 0 or meta["width"] < 1 or meta["height"] < 1:
        raise SchemaError(
            f"json has num_frames={num_frames}, fps={meta['fps']}, size {meta['width']}x{meta['height']}: "
            "all must be positive"
        )
    for field in ("timestamps_us", "command"):
        if len(meta[field]) != num_frames:
            raise SchemaError(f"json {field} has {len(meta[field])} entries for num_frames={num_frames}")
    if any(c not in range(len(COMMANDS)) for c in meta["command"]):
        raise SchemaError(f"json command values must be in 0..3 ({', '.join(COMMANDS)})")
    timestamps = meta["timestamps_us"]
    if not all(isinstance(t, int) and not isinstance(t, bool) for t in timestamps):
        raise SchemaError("json timestamps_us must be integers (microseconds)")
    for index in range(1, len(timestamps)):
        if timestamps[index] <= timestamps[index - 1]:
            raise SchemaError(
                f"json timestamps_us must be strictly increasing: entry {index} ({timestamps[index]}) follows "
                f"{timestamps[index - 1]}; write the frames in time order"
            )
    if "ego_shape" in meta:
        if not has_ego(meta):
            raise SchemaError('json has an ego_shape but says "has_ego": false; drop one of them')
        validate_ego_shape(meta["ego_shape"])


def has_ego(meta: dict) -> bool:
    return bool(meta.get("has_ego", True))


def validate_arrays(meta: dict, ego: np.ndarray | None, agents: np.ndarray | None = None) -> None:
    """Check ``ego.npy`` / ``agents.npy`` against the meta's frame count."""
    num_frames = meta["num_frames"]
    if ego is None:
        if has_ego(meta):
            raise SchemaError('sample has no ego.npy; video-only sources must say "has_ego": false in json')
    else:
        if ego.dtype != np.float32 or ego.shape != (num_frames, len(EGO_FIELDS)):
            raise SchemaError(
                f"ego.npy is {ego.dtype}{list(ego.shape)}, expected float32[{num_frames}, {len(EGO_FIELDS)}]"
            )
        if not np.isfinite(ego).all():
            raise SchemaError("ego.npy holds NaN or inf values")
    if agents is not None:
        if agents.dtype != np.float32 or agents.ndim != 3 or agents.shape[0] != num_frames or agents.shape[2] != 8:
            raise SchemaError(
                f"agents.npy is {agents.dtype}{list(agents.shape)}, expected float32[{num_frames}, A, 8]"
            )
        if not np.isfinite(agents).all():
            raise SchemaError("agents.npy holds NaN or inf values (write 0 with valid = 0 for an absent agent)")


def _bad_coordinate(value: Any) -> Any:
    """The first entry of a nested list of coordinates that is not a finite number (None: all are)."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, list):
            stack.extend(item)
        elif isinstance(item, bool) or not isinstance(item, (int, float)) or not math.isfinite(item):
            return item
    return None


def validate_map(map_data: dict) -> None:
    """``map.json``: lists ``drivable_area`` and ``lane_centerlines`` of point lists, every coordinate
    a finite number (JSON's ``NaN`` / ``Infinity``, which Python's parser accepts, are refused)."""
    for field in ("drivable_area", "lane_centerlines"):
        if not isinstance(map_data.get(field), list):
            raise SchemaError(f"map.json needs a list {field!r} (world coordinates, metres)")
        bad = _bad_coordinate(map_data[field])
        if bad is not None:
            raise SchemaError(f"map.json {field!r} holds {bad!r} where a finite coordinate (metres) belongs")


def shard_name(split: str, source: str) -> str:
    """The WebDataset ``ShardWriter`` pattern for a split and source: ``<split>-<source>-%06d.tar``."""
    return f"{split}-{source}-%06d.tar"
