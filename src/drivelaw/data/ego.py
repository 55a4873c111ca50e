"""Ego-motion geometry: frame changes, pose interpolation, driving commands.

Conventions (NAVSIM's): world x/y in metres, yaw counter-clockwise from +x in radians; the ego
frame has x forward and y to the left, so a positive lateral offset is to the left.
"""

from __future__ import annotations

import numpy as np

from drivelaw.data.schema import COMMAND_LEFT, COMMAND_RIGHT, COMMAND_STRAIGHT, COMMAND_UNKNOWN, EGO


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def to_ego_frame(poses: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """Express world poses ``[..., 3]`` (x, y, yaw) in the frame of ``anchor`` ``(3,)``.

    Returns ``[..., 3]``: forward (m), left (m), heading relative to the anchor (rad, wrapped).
    """
    poses = np.asarray(poses, dtype=np.float64)
    dx = poses[..., 0] - anchor[0]
    dy = poses[..., 1] - anchor[1]
    cos, sin = np.cos(anchor[2]), np.sin(anchor[2])
    forward = cos * dx + sin * dy
    left = -sin * dx + cos * dy
    heading = wrap_angle(poses[..., 2] - anchor[2])
    return np.stack([forward, left, heading], axis=-1)


def points_to_ego_frame(points: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """World points ``[..., 2]`` in the frame of ``anchor`` (x, y, yaw): ``[..., 2]``."""
    points = np.asarray(points, dtype=np.float64)
    full = np.concatenate([points, np.zeros(points.shape[:-1] + (1,))], axis=-1)
    return to_ego_frame(full, anchor)[..., :2]


def interpolate_poses(timestamps_us: np.ndarray, poses: np.ndarray, query_us: np.ndarray) -> np.ndarray:
    """Linearly interpolate poses ``[T, 3]`` (x, y, yaw) at ``query_us`` (microseconds).

    Yaw is unwrapped before interpolating so a crossing of +-pi does not spin the car. Queries
    must lie inside the clip's time span; callers check that first.
    """
    timestamps = np.asarray(timestamps_us, dtype=np.float64)
    query = np.asarray(query_us, dtype=np.float64)
    yaw = np.unwrap(poses[:, 2])
    columns = [np.interp(query, timestamps, poses[:, 0]), np.interp(query, timestamps, poses[:, 1])]
    columns.append(wrap_angle(np.interp(query, timestamps, yaw)))
    return np.stack(columns, axis=-1)


def nearest_frames(timestamps_us: np.ndarray, query_us: np.ndarray, tolerance_us: float) -> np.ndarray:
    """Index of the frame closest to each query time; raises ``ValueError`` past ``tolerance_us``.

    Images cannot be interpolated, so resampling a video to another rate picks the nearest frame.
    """
    timestamps = np.asarray(timestamps_us, dtype=np.float64)
    query = np.asarray(query_us, dtype=np.float64)
    index = np.clip(np.searchsorted(timestamps, query), 1, len(timestamps) - 1)
    before, after = timestamps[index - 1], timestamps[index]
    index = np.where(np.abs(query - before) <= np.abs(after - query), index - 1, index)
    error = np.abs(timestamps[index] - query)
    if (error > tolerance_us).any():
        worst = float(error.max()) / 1e6
        raise ValueError(f"no frame within {tolerance_us / 1e6:.3f} s of a requested time (gap {worst:.3f} s)")
    return index


def driving_commands(
    ego: np.ndarray,
    timestamps_us: np.ndarray,
    horizon_s: float = 4.0,
    lateral_threshold_m: float = 2.0,
    min_future_s: float = 1.0,
) -> np.ndarray:
    """High-level command of each frame from the ego's own future path: int ``[T]``.

    The rule (the one ST-P3 / UniAD use on nuScenes and that NAVSIM's navtrain commands follow in
    spirit): take the ego position ``horizon_s`` ahead (or the last frame if the clip ends
    sooner), in the current ego frame; a lateral offset above ``lateral_threshold_m`` is *left*,
    below minus it *right*, otherwise *straight*. Frames with less than ``min_future_s`` of
    future left get *unknown*.
    """
    timestamps = np.asarray(timestamps_us, dtype=np.float64)
    poses = ego[:, [EGO["x"], EGO["y"], EGO["yaw"]]].astype(np.float64)
    commands = np.full(len(ego), COMMAND_UNKNOWN, dtype=np.int64)
    for index, now in enumerate(timestamps):
        future_s = (timestamps[-1] - now) / 1e6
        if future_s < min_future_s:
            continue
        target = min(now + horizon_s * 1e6, timestamps[-1])
        end = interpolate_poses(timestamps, poses, np.array([target]))[0]
        lateral = to_ego_frame(end, poses[index])[1]
        if lateral > lateral_threshold_m:
            commands[index] = COMMAND_LEFT
        elif lateral < -lateral_threshold_m:
            commands[index] = COMMAND_RIGHT
        else:
            commands[index] = COMMAND_STRAIGHT
    return commands
