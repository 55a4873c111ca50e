"""The planning view of a clip (stage 3), in NAVSIM's conventions.

Around an anchor frame (the "current" frame):

- ``history_frames`` camera frames at ``history_rate_hz`` ending at the anchor (oldest first),
  and the ego poses at those times in the anchor's ego frame;
- ego status at the anchor: velocity and acceleration (ego frame, m/s and m/s^2) and the
  driving command one-hot (left, straight, right, unknown);
- ``future_poses`` poses (x, y, heading) at ``1 / future_rate_hz`` steps in the anchor's ego
  frame: 8 poses at 0.5 s cover 4 s;
- for metrics, the agents at the anchor and at each future pose time (anchor ego frame), the
  map (drivable area, lane centerlines) in the anchor's ego frame, and the ego box ``ego_shape``
  (length, width, pose to box centre; metres) the clip was recorded with.

Future poses are interpolated in time (poses are continuous); camera frames and agents are taken
from the nearest frame. Training draws the anchor at random from ``(seed, epoch, key)`` among the
frames with enough history and future; evaluation takes the first such frame (``eval_anchors:
first``, one example per clip: NAVSIM's scenes are clips of one anchor) or every one on an
``anchor_rate_hz`` grid (``eval_anchors: all``: a nuScenes scene is one clip of ~40 keyframe
anchors at 2 Hz, the samples of ST-P3 / UniAD's open-loop tables), each keyed
``<clip key>-a<anchor index>`` and decoded from one pass over the clip.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from drivelaw.data.clip import Clip, parse_clip
from drivelaw.data.ego import interpolate_poses, nearest_frames, points_to_ego_frame, to_ego_frame, wrap_angle
from drivelaw.data.prompts import PromptBins, motion_prompt
from drivelaw.data.schema import AGENT, COMMANDS, EGO, SchemaError
from drivelaw.data.video_view import frames_out, resize_cover

PLANNING_VIEW_FIELDS = ("width", "height", "history_frames", "history_rate_hz", "future_poses", "future_rate_hz")
"""What a planner saw of a clip: frame size (px), history frames and their rate (Hz), future poses
and their rate (Hz). ``ChainedPlanner`` saves them in its checkpoint (``drivelaw.planning_view``),
from which the NAVSIM agent builds its input."""


def anchor_key(clip_key: str, anchor_index: int | None) -> str:
    """``<clip key>-a<anchor index>``, or the clip key when the anchor is unknown."""
    if "." in clip_key:
        raise ValueError(f"sample key {clip_key!r} must not contain '.' (WebDataset splits key and suffix there)")
    return clip_key if anchor_index is None else f"{clip_key}-a{int(anchor_index)}"


@dataclass
class PlanningView:
    """Turns a raw clip sample into a planning example (see module docstring)."""

    history_frames: int = 4
    history_rate_hz: float = 2.0
    future_poses: int = 8
    future_rate_hz: float = 2.0
    width: int = 512
    """Width of the history frames (multiple of 32: they go through the video VAE)."""
    height: int = 256
    with_future_frames: bool = False
    """Also return the camera frames at the future pose times (for the video loss of stage 3)."""
    uint8_frames: bool = False
    """Yield ``history`` / ``future`` as uint8; the DataModule converts them after transfer."""
    eval_anchors: Literal["first", "all"] = "first"
    """Evaluation anchors (``train: false``): the first valid one of a clip, or all of them on the
    ``anchor_rate_hz`` grid (one example each; see the module docstring)."""
    anchor_rate_hz: float | None = None
    """With ``eval_anchors: all``: anchors every ``1 / anchor_rate_hz`` s from the clip's first frame
    (nuScenes keyframes: 2 Hz; its clips start at a keyframe); null: every frame."""
    prompt_future_s: float | None = None
    """Seconds of future the motion prompt names; null: the view's horizon. Scoring a planner on a
    shorter horizon than it was trained on, keep its training prompt (``configs/nuscenes_eval.yaml``: 4)."""
    agent_categories: tuple[str, ...] | None = None
    """Category prefixes (``json["agent_categories"]``) of the agents kept valid for the metrics, e.g.
    ``("vehicle.", "human.")``: the boxes ST-P3 / UniAD / VAD's collision check rasterises; null: all."""
    train: bool = True
    seed: int = 0
    prompt_bins: PromptBins = field(default_factory=PromptBins)

    def __post_init__(self) -> None:
        if self.history_frames < 1 or self.future_poses < 1:
            raise ValueError(f"history_frames={self.history_frames} and future_poses={self.future_poses} must be >= 1")
        if self.eval_anchors not in ("first", "all"):
            raise ValueError(f"eval_anchors must be 'first' or 'all', got {self.eval_anchors!r}")
        if self.anchor_rate_hz is not None and self.anchor_rate_hz <= 0:
            raise ValueError(f"anchor_rate_hz={self.anchor_rate_hz} must be > 0 (or null: every frame)")
        for name, size in (("width", self.width), ("height", self.height)):
            if size < 32 or size % 32:
                raise ValueError(f"planning {name}={size} must be a multiple of 32; use {max(32, size // 32 * 32)}")

    @property
    def record(self) -> dict:
        """The :data:`PLANNING_VIEW_FIELDS` of this view."""
        return {name: getattr(self, name) for name in PLANNING_VIEW_FIELDS}

    @property
    def history_s(self) -> float:
        return (self.history_frames - 1) / self.history_rate_hz

    @property
    def horizon_s(self) -> float:
        return self.future_poses / self.future_rate_hz

    def anchor_index(self, timestamps_us: np.ndarray, key: str, epoch: int) -> int:
        first, last = timestamps_us[0], timestamps_us[-1]  # for the error message
        valid = self.valid_anchors(timestamps_us)
        if len(valid) == 0:
            raise ValueError(
                f"clip too short: {(last - first) / 1e6:.2f} s, the planning view needs "
                f"{self.history_s:.1f} s of history and {self.horizon_s:.1f} s of future"
            )
        if not self.train:
            return int(valid[0])
        return int(valid[random.Random(f"{self.seed}-{epoch}-{key}").randrange(len(valid))])

    def valid_anchors(self, timestamps_us: np.ndarray) -> np.ndarray:
        """Frame indices with enough history and future (the candidates of :meth:`anchor_index`)."""
        first, last = timestamps_us[0], timestamps_us[-1]
        return np.flatnonzero(
            (timestamps_us - self.history_s * 1e6 >= first - 1.0) & (timestamps_us + self.horizon_s * 1e6 <= last + 1.0)
        )

    def anchor_grid(self, timestamps_us: np.ndarray) -> np.ndarray:
        """The valid anchors every ``1 / anchor_rate_hz`` s from the first frame (each grid time's
        nearest frame within a quarter period), or every valid anchor without a rate."""
        valid = self.valid_anchors(timestamps_us)
        if self.anchor_rate_hz is None or len(valid) == 0:
            return valid
        period_us = 1e6 / self.anchor_rate_hz
        first = float(timestamps_us[0])
        grid = first + np.arange(np.ceil((timestamps_us[valid[0]] - first) / period_us - 1e-6),
                                 np.floor((timestamps_us[valid[-1]] - first) / period_us + 1e-6) + 1) * period_us  # fmt: skip
        nearest = nearest_frames(timestamps_us, grid, tolerance_us=np.inf)
        close = np.abs(timestamps_us[nearest] - grid) <= 0.25 * period_us
        return np.intersect1d(nearest[close], valid)

    @property
    def many_examples(self) -> bool:
        """Whether a sample becomes ``{"key", "examples": [...]}`` (evaluation at every anchor)."""
        return not self.train and self.eval_anchors == "all"

    def __call__(self, sample: dict, epoch: int = 0) -> dict:
        clip = self.parse(sample)
        if not self.many_examples:
            return self.example(clip, self.anchor_index(clip.timestamps_us, clip.key, epoch))
        anchors = [int(a) for a in self.anchor_grid(clip.timestamps_us)]
        if not anchors:
            self.anchor_index(clip.timestamps_us, clip.key, epoch)  # raises the "clip too short" error
            raise ValueError(f"clip {clip.key}: no valid anchor on the {self.anchor_rate_hz:g} Hz anchor grid")
        examples = self.examples(clip, anchors)
        for anchor, example in zip(anchors, examples):
            example["key"] = anchor_key(clip.key, anchor)
        return {"key": clip.key, "examples": examples}

    def examples(self, clip: Clip, anchors: list[int]) -> list[dict]:
        """The examples of ``clip`` at ``anchors`` (ascending), the clip decoded once for all of them."""
        decoded = clip.frames(stop_after=self.frames_needed(clip.timestamps_us, anchors[-1])) if len(anchors) > 1 else None
        return [self.example(clip, anchor, decoded) for anchor in anchors]

    def trajectory_only(self, sample: dict, epoch: int = 0) -> dict:
        """``key``, ``trajectory`` ``(future_poses, 3)`` and ``ego_status`` ``(8,)`` of the example at the
        same anchor as ``self(sample, epoch)``, from ``ego.npy`` and ``json`` alone (no frame is decoded)."""
        clip = self.parse(sample)
        anchor = self.anchor_index(clip.timestamps_us, clip.key, epoch)
        return {"key": clip.key, "trajectory": torch.from_numpy(self.trajectory(clip, anchor).astype(np.float32)),
                "ego_status": torch.from_numpy(self.ego_status(clip, anchor))}  # fmt: skip

    def ego_status(self, clip: Clip, anchor: int) -> np.ndarray:
        """Velocity (2, m/s), acceleration (2, m/s^2) and command one-hot (4) at ``anchor``: ``(8,)`` float32."""
        status = clip.ego[anchor]
        command = np.zeros(len(COMMANDS), np.float32)
        command[int(clip.meta["command"][anchor])] = 1.0
        return np.concatenate([status[[EGO["vx"], EGO["vy"]]], status[[EGO["ax"], EGO["ay"]]], command]).astype(np.float32)

    def trajectory(self, clip: Clip, anchor: int) -> np.ndarray:
        """Future poses ``(future_poses, 3)`` in the anchor's ego frame (x, y in m, heading in rad)."""
        poses = clip.ego[:, [EGO["x"], EGO["y"], EGO["yaw"]]].astype(np.float64)
        _, _, future_times, _ = self._times(clip.timestamps_us, anchor)
        return to_ego_frame(interpolate_poses(clip.timestamps_us, poses, future_times), poses[anchor])

    @staticmethod
    def parse(sample: dict) -> Clip:
        clip = parse_clip(sample)
        if clip.ego is None:
            raise SchemaError("the planning view needs ego.npy; this clip is video-only")
        return clip

    def _times(self, timestamps: np.ndarray, anchor: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """History times and their nearest frames, future pose times and their nearest frames."""
        now = float(timestamps[anchor])
        history_times = now - np.arange(self.history_frames)[::-1] * 1e6 / self.history_rate_hz
        history_index = nearest_frames(timestamps, history_times, tolerance_us=0.25e6 / self.history_rate_hz)
        future_times = now + np.arange(1, self.future_poses + 1) * 1e6 / self.future_rate_hz
        future_index = nearest_frames(timestamps, future_times, tolerance_us=0.25e6 / self.future_rate_hz)
        return history_times, history_index, future_times, future_index

    def frames_needed(self, timestamps: np.ndarray, anchor: int) -> int:
        """How many frames from the clip's start the example at ``anchor`` decodes (not its tail)."""
        _, history_index, _, future_index = self._times(timestamps, anchor)
        return int(max(history_index.max(), future_index.max() if self.with_future_frames else 0)) + 1

    def example(self, clip: Clip, anchor: int, decoded: np.ndarray | None = None) -> dict:
        """The planning example of ``clip`` at frame ``anchor``; ``decoded`` reuses frames decoded
        for an earlier anchor (they must reach the frames this one needs)."""
        timestamps = clip.timestamps_us
        poses = clip.ego[:, [EGO["x"], EGO["y"], EGO["yaw"]]].astype(np.float64)
        anchor_pose = poses[anchor]
        _, history_index, future_times, future_index = self._times(timestamps, anchor)
        needed = self.frames_needed(timestamps, anchor)
        if decoded is None or len(decoded) < needed:
            decoded = clip.frames(stop_after=needed)  # the clip's tail is not needed
        frames = resize_cover(decoded[history_index], self.width, self.height)
        trajectory = self.trajectory(clip, anchor)
        history_poses = to_ego_frame(poses[history_index], anchor_pose)
        ego_status = self.ego_status(clip, anchor)
        velocity, acceleration, command = ego_status[:2], ego_status[2:4], ego_status[4:]
        history_ego = clip.ego[history_index]
        now_s = (float(timestamps[anchor]) - float(timestamps[0])) / 1e6
        future_events = [e["kind"] for e in clip.meta.get("events", []) if now_s < float(e["t0"]) <= now_s + self.horizon_s + 1e-6]
        example = {
            "key": clip.key,
            "history": frames_out(frames, self.uint8_frames, "history"),  # (3, history_frames, H, W)
            "history_poses": torch.from_numpy(history_poses.astype(np.float32)),  # (history_frames, 3)
            "velocity": torch.from_numpy(velocity.copy()),  # (2,)
            "acceleration": torch.from_numpy(acceleration.copy()),  # (2,)
            "command": torch.from_numpy(command.copy()),  # (4,)
            "ego_status": torch.from_numpy(ego_status),
            "trajectory": torch.from_numpy(trajectory.astype(np.float32)),  # (future_poses, 3)
            "agents": torch.from_numpy(self._agents(clip, np.concatenate([[anchor], future_index]), anchor_pose, self.agent_categories)),
            "ego_shape": torch.from_numpy(clip.ego_shape.as_array()),  # (3,) length, width, pose_to_center (m)
            "map": self._map(clip, anchor_pose),
            # Kinds of the recorded events (synthetic clips) whose onset lies in this example's future,
            # comma-separated; "" when there is none: the "eyes needed" subset is the non-empty ones.
            "events": ",".join(future_events),
            "prompt": motion_prompt(
                history_ego, self.history_rate_hz, self.history_frames, "past", self.prompt_bins,
                future_s=self.horizon_s if self.prompt_future_s is None else self.prompt_future_s,
            ),
        }
        if self.with_future_frames:
            future = resize_cover(decoded[future_index], self.width, self.height)
            example["future"] = frames_out(future, self.uint8_frames, "future")  # (3, future_poses, H, W)
        return example

    @staticmethod
    def _agents(
        clip: Clip, frame_index: np.ndarray, anchor_pose: np.ndarray, categories: tuple[str, ...] | None = None
    ) -> np.ndarray:
        """Agents at the anchor and each future time, anchor ego frame: float32 ``[1 + F, A, 8]``;
        with ``categories``, agents whose category starts with none of them are marked invalid."""
        if clip.agents is None:
            return np.zeros((len(frame_index), 0, 8), np.float32)
        agents = clip.agents[frame_index].astype(np.float64)
        if categories is not None:
            names = clip.meta.get("agent_categories")
            if names is None or len(names) != agents.shape[1]:
                raise SchemaError(
                    f"{clip.key}: agent_categories={list(categories)} needs the json's agent_categories, one per agent "
                    f"({agents.shape[1]}), got {None if names is None else len(names)}; reconvert the clip, or set "
                    "data.init_args.agent_categories: null"
                )
            keep = np.array([str(name).startswith(tuple(categories)) for name in names], dtype=bool)
            agents[..., ~keep, AGENT["valid"]] = 0.0
        out = agents.copy()
        out[..., [AGENT["x"], AGENT["y"], AGENT["yaw"]]] = to_ego_frame(
            agents[..., [AGENT["x"], AGENT["y"], AGENT["yaw"]]], anchor_pose
        )
        cos, sin = np.cos(anchor_pose[2]), np.sin(anchor_pose[2])
        vx, vy = agents[..., AGENT["vx"]], agents[..., AGENT["vy"]]
        out[..., AGENT["vx"]] = cos * vx + sin * vy
        out[..., AGENT["vy"]] = -sin * vx + cos * vy
        out[..., AGENT["yaw"]] = wrap_angle(out[..., AGENT["yaw"]])
        return out.astype(np.float32)

    @staticmethod
    def _map(clip: Clip, anchor_pose: np.ndarray) -> dict:
        """Map polygons and centerlines in the anchor ego frame (lists of ``[N, 2]`` float32 arrays)."""
        if clip.map is None:
            return {"drivable_area": [], "lane_centerlines": []}
        return {
            name: [points_to_ego_frame(np.asarray(item, np.float64), anchor_pose).astype(np.float32) for item in clip.map.get(name, [])]
            for name in ("drivable_area", "lane_centerlines")
        }
