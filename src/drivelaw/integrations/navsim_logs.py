"""NAVSIM scenes read from OpenScene logs as NAVSIM's own ``AgentInput``s, for ``drivelaw navsim plan``.

NAVSIM builds an agent's input with ``AgentInput.from_scene_dict_list`` (navsim v1.1,
``navsim/common/dataclasses.py``): for a scene token, the ``num_history_frames`` log frames that
end at the token's frame, oldest first; each frame's ego pose is taken relative to the token frame
(x, y, yaw of ``ego2global``), velocity and acceleration are ``ego_dynamic_state[:2]`` and
``[2:4]`` (ego frame), the command is the frame's ``driving_command`` one-hot, and a camera is
``np.array(PIL.Image.open(sensor_blobs / data_path))``. This module builds the same fields from the
same logs with the NAVSIM converter's reader (:mod:`drivelaw.data.convert.navsim`), so that
:func:`drivelaw.integrations.navsim.agent_input_features` turns them into the planner's batch
exactly as inside NAVSIM. Only history frames are read, as an agent sees no more. (navtest has no
download of its own: it is a scene filter on OpenScene's ``test`` split, and NAVSIM's
``download/download_test.sh`` fetches that split's camera and lidar blobs for every frame of its
logs, future ones included.)
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from drivelaw.data.convert.common import read_image
from drivelaw.data.convert.navsim import load_log, world_poses
from drivelaw.data.ego import to_ego_frame

CAMERA_FOLDERS = {"cam_f0": "CAM_F0", "cam_l0": "CAM_L0", "cam_l1": "CAM_L1", "cam_l2": "CAM_L2",
                  "cam_r0": "CAM_R0", "cam_r1": "CAM_R1", "cam_r2": "CAM_R2", "cam_b0": "CAM_B0"}
"""NAVSIM's camera attribute names and the log's ``cams`` keys."""


@dataclass
class EgoStatus:
    """NAVSIM's ``EgoStatus`` fields: pose (x, y, heading) relative to the current frame, ego-frame
    velocity (m/s) and acceleration (m/s^2), the one-hot driving command."""

    ego_pose: np.ndarray
    ego_velocity: np.ndarray
    ego_acceleration: np.ndarray
    driving_command: np.ndarray
    in_global_frame: bool = False


@dataclass
class AgentInput:
    """NAVSIM's ``AgentInput`` fields: one ego status and one set of cameras per history frame."""

    ego_statuses: list[EgoStatus]
    cameras: list[SimpleNamespace]
    lidars: list[SimpleNamespace] = field(default_factory=list)


def history_agent_input(frames: list[dict], sensors: Path, camera: str = "cam_f0") -> AgentInput:
    """The ``AgentInput`` of the history ``frames`` (oldest first, the token frame last) with only
    ``camera`` loaded; a missing image raises ``FileNotFoundError`` naming it."""
    poses = world_poses(frames)  # (T, 3)
    local = to_ego_frame(poses, poses[-1])  # (T, 3), relative to the token frame
    statuses, cameras = [], []
    for frame, pose in zip(frames, local):
        dynamic = np.asarray(frame["ego_dynamic_state"], np.float32)
        statuses.append(EgoStatus(
            ego_pose=pose.astype(np.float32), ego_velocity=dynamic[:2].copy(), ego_acceleration=dynamic[2:4].copy(),
            driving_command=np.asarray(frame["driving_command"]),
        ))
        image = read_image(sensors / frame["cams"][CAMERA_FOLDERS[camera]]["data_path"])
        cameras.append(SimpleNamespace(**{name: SimpleNamespace(image=image if name == camera else None) for name in CAMERA_FOLDERS}))
    return AgentInput(statuses, cameras, [SimpleNamespace(lidar_pc=None) for _ in frames])


def scene_agent_inputs(
    logs: Path,
    sensors: Path,
    tokens: list[str] | None,
    log_names: set[str] | None = None,
    history_frames: int = 4,
    camera: str = "cam_f0",
    skip_tokens: set[str] = frozenset(),
) -> Iterator[tuple[str, AgentInput | str]]:
    """``(token, AgentInput)`` for every scene token of the logs in ``logs`` (``<log>.pkl``), or
    ``(token, reason)`` for one that cannot be planned (too little history, a missing image, a token
    in no log). ``tokens=None`` takes every frame with enough history; ``skip_tokens`` are passed over
    without reading their images. Logs are unpickled: the caller asks for trust first."""
    wanted = None if tokens is None else set(tokens)
    found: set[str] = set()
    for path in sorted(Path(logs).glob("*.pkl")):
        if log_names is not None and path.stem not in log_names:
            continue
        frames = load_log(path)
        for index, frame in enumerate(frames):
            token = str(frame.get("token"))
            if (wanted is not None and token not in wanted) or token in found:
                continue
            found.add(token)
            if token in skip_tokens:
                continue
            if index < history_frames - 1:
                yield token, f"frame {index} of log {path.stem} has {index} earlier frames; NAVSIM's scene needs {history_frames - 1}"
                continue
            try:
                yield token, history_agent_input(frames[index - history_frames + 1 : index + 1], Path(sensors), camera)
            except (FileNotFoundError, KeyError, TypeError, ValueError, IndexError) as error:
                yield token, f"{type(error).__name__}: {error}"
    for token in tokens or ():
        if token not in found:
            yield token, f"in no log under {logs}" + (" (restricted to the filter's log_names)" if log_names else "")
