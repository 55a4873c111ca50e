"""NAVSIM adapter: a drivelaw planner checkpoint as a NAVSIM agent, and plain per-token plans.

Official PDMS comes from NAVSIM's own scripts (README, "NAVSIM"). Two routes lead there:

1. **One environment with navsim and drivelaw.** :class:`DriveLawAgent` subclasses NAVSIM's
   ``AbstractAgent``; a Hydra agent config names it
   (``_target_: drivelaw.integrations.navsim.DriveLawAgent``, ``checkpoint_path: ...``) for
   ``run_pdm_score.py`` or ``run_create_submission_pickle.py``.
2. **Apart.** NAVSIM's pinned environment (Python 3.9, torch 2.0.1, numpy 1.23.4,
   pytorch-lightning 2.2.1) does not meet drivelaw's requirements, so drivelaw can write plain
   per-token poses with :func:`export_plans_json`, and ``scripts/navsim_submission.py`` (stdlib,
   numpy and navsim only) turns them into the submission pickle inside NAVSIM's environment.

NAVSIM facts this module relies on, read from navsim's source (tags v1.1 and v2.2):

- ``AbstractAgent`` (``navsim/agents/abstract_agent.py``) is a ``torch.nn.Module``. v1.1:
  ``__init__(requires_scene=False)``; v2.x: ``__init__(trajectory_sampling, requires_scene=False)``,
  kept as ``self._trajectory_sampling``. Abstract: ``name``, ``get_sensor_config``,
  ``initialize``; ``forward(features)`` returns ``{"trajectory": (B, N, 3)}``; the base
  ``compute_trajectory`` runs the feature builders, adds a batch dimension and calls ``forward``.
- ``AgentInput`` holds one ``EgoStatus``, ``Cameras`` and ``Lidar`` per history frame, oldest
  first (4 frames at 0.5 s in the standard scene filter). ``EgoStatus.ego_pose`` is (x, y, heading)
  relative to the last (current) frame; velocity and acceleration are ego-frame (2,) arrays;
  ``driving_command`` is a one-hot (4,) array. A camera that the sensor config does not load at
  a frame is an empty ``Camera()`` (``image is None``); a loaded ``Camera.image`` is
  ``np.array(PIL.Image.open(...))``, i.e. uint8 ``[H, W, 3]``, although annotated float32.
- ``Trajectory(poses, trajectory_sampling=TrajectorySampling(time_horizon=4, interval_length=0.5))``:
  poses ``(num_poses, 3)`` x, y, heading in the current ego frame.
- The submission pickle (``run_create_submission_pickle.py``) is a dict with ``team_name``,
  ``authors``, ``email``, ``institution``, ``country / region`` and, in v1.1 (navtest, the PDMS
  leaderboard), ``predictions = [{token: Trajectory}]``; v2.x's two-stage splits write
  ``first_stage_predictions`` and ``second_stage_predictions`` instead. There is no separate
  sampling entry: every ``Trajectory`` carries its own ``trajectory_sampling``.

Assumed, not read from navsim: the driving command's one-hot order is (left, straight, right,
unknown), the order drivelaw's schema uses for its NAVSIM-derived shards.

Imports: at module level only the standard library, numpy and torch (and navsim when it is
installed). The whole path of the agent, :meth:`DriveLawAgent.initialize` and planning included,
needs torch, numpy, diffusers and transformers (the models) and drivelaw's light modules: no
Lightning, WebDataset or OpenCV (``tests/test_navsim_light_path.py`` checks it in a fresh process),
so that it runs in NAVSIM's pinned environment (README, "NAVSIM").
"""

from __future__ import annotations

import dataclasses
import importlib.util
import inspect
import json
import math
import pickle
import sys
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivelaw.checkpoint_files import checkpoint_file

CAMERAS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
PLANS_FORMAT = "drivelaw.navsim_plans/1"
PLAN_FRAME = "current ego frame"
NAVSIM_HISTORY_FRAMES = 4
NAVSIM_INTERVAL_S = 0.5
NAVSIM_NUM_POSES = 8
OFFICIAL_PROMPT_SOURCE = "DriveLaW-Act/navsim/agents/videodrive/videodrive_agent.py, VideoDriveAgent.forward_test (its `prompt = (...)`)"
"""Where the official repository (xiaomi-research/drivelaw) writes the constant prompt of its NAVSIM agent."""


def _navsim_installed() -> bool:
    return "navsim" in sys.modules or importlib.util.find_spec("navsim") is not None


NAVSIM_AVAILABLE = _navsim_installed()

if NAVSIM_AVAILABLE:
    # Present but broken (e.g. nuplan missing) should fail loudly here, not fall back silently.
    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.common.dataclasses import AgentInput, SensorConfig, Trajectory
    from navsim.planning.training.abstract_feature_target_builder import (
        AbstractFeatureBuilder,
        AbstractTargetBuilder,
    )
else:
    AgentInput = Any
    SensorConfig = None

    class AbstractAgent(torch.nn.Module):
        """Stand-in for NAVSIM's ``AbstractAgent`` (v1.1 constructor) when navsim is not installed."""

        def __init__(self, requires_scene: bool = False) -> None:
            super().__init__()
            self.requires_scene = requires_scene

    class AbstractFeatureBuilder:
        """Stand-in for NAVSIM's feature builder base."""

    class AbstractTargetBuilder:
        """Stand-in for NAVSIM's target builder base."""

    @dataclasses.dataclass(frozen=True)
    class _TrajectorySampling:
        num_poses: int = NAVSIM_NUM_POSES
        time_horizon: float = NAVSIM_NUM_POSES * NAVSIM_INTERVAL_S
        interval_length: float = NAVSIM_INTERVAL_S

    @dataclasses.dataclass
    class Trajectory:
        """Stand-in for NAVSIM's ``Trajectory``: poses ``(8, 3)`` x, y (m), heading (rad), current ego frame."""

        poses: np.ndarray
        trajectory_sampling: _TrajectorySampling = dataclasses.field(default_factory=_TrajectorySampling)


def default_trajectory_sampling() -> Any:
    """NAVSIM's default sampling (4 s at 0.5 s: 8 poses), taken from ``Trajectory``'s field default
    so that nuplan's ``TrajectorySampling`` need not be imported here."""
    field = next(f for f in dataclasses.fields(Trajectory) if f.name == "trajectory_sampling")
    return field.default if field.default is not dataclasses.MISSING else field.default_factory()


# -- AgentInput -> planning batch -----------------------------------------------------------------


def _camera_image(cameras: Any, camera: str, frame: int) -> np.ndarray:
    image = getattr(cameras, camera).image
    if image is None:
        raise ValueError(
            f"AgentInput history frame {frame} has no {camera} image: the agent's sensor config must load "
            f"{camera} at every history frame (SensorConfig({camera}=[0, 1, 2, 3], ...))"
        )
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"{camera} image of frame {frame} is {image.dtype} {image.shape}; expected uint8 [H, W, 3] (RGB)")
    return image


def agent_input_features(
    agent_input: AgentInput,
    width: int,
    height: int,
    camera: str = "cam_f0",
    history_frames: int = NAVSIM_HISTORY_FRAMES,
    official_frames: bool = False,
) -> dict[str, torch.Tensor]:
    """One example's planning tensors, unbatched (what :class:`DriveLawFeatureBuilder` returns).

    ``history`` ``(3, T, height, width)`` in [-1, 1] (each frame scaled to cover ``width x height``
    and center-cropped, as ``PlanningView`` does); ``history_poses`` ``(T, 3)`` in the current ego
    frame; ``velocity`` ``(2,)`` m/s, ``acceleration`` ``(2,)`` m/s^2, ``command`` ``(4,)`` and
    ``ego_status`` ``(8,)`` of the current (last) frame; ``history_ego`` ``(T, 8)`` rows in
    ``ego.npy``'s layout, from which :func:`features_to_batch` writes the prompt. ``official_frames``:
    the official agent's frame preprocessing (:func:`drivelaw.data.frame_resize.official_frames`).
    """
    from drivelaw.data.frame_resize import official_frames as official_frame_tensor
    from drivelaw.data.frame_resize import resize_cover_torch
    from drivelaw.data.schema import EGO, EGO_FIELDS

    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {', '.join(CAMERAS)}, got {camera!r}")
    statuses, cameras = list(agent_input.ego_statuses), list(agent_input.cameras)
    if len(statuses) != history_frames or len(cameras) != history_frames:
        raise ValueError(
            f"AgentInput has {len(statuses)} ego statuses and {len(cameras)} camera sets; the planner takes "
            f"{history_frames} history frames (NAVSIM's SceneFilter num_history_frames)"
        )
    frames = np.stack([_camera_image(cams, camera, index) for index, cams in enumerate(cameras)])  # [T, h, w, 3]
    if official_frames:  # the official agent's stretch and uint8 round trip (official_sampling)
        history = official_frame_tensor(frames, width, height)  # (3, T, H, W)
    else:  # as PlanningView: scaled to cover, center-cropped, then uint8 -> [-1, 1] channels first
        history = resize_cover_torch(frames, width, height).permute(3, 0, 1, 2).float().mul_(1 / 127.5).sub_(1.0)  # (3, T, H, W)

    poses = np.stack([np.asarray(s.ego_pose, np.float32).reshape(3) for s in statuses])  # (T, 3)
    velocities = np.stack([np.asarray(s.ego_velocity, np.float32).reshape(2) for s in statuses])  # (T, 2)
    accelerations = np.stack([np.asarray(s.ego_acceleration, np.float32).reshape(2) for s in statuses])  # (T, 2)
    command = np.asarray(statuses[-1].driving_command, np.float32).reshape(-1)
    if command.shape != (4,):
        raise ValueError(f"driving_command has shape {command.shape}; expected a one-hot (4,) (left, straight, right, unknown)")

    # Poses relative to the current frame: the prompt only reads differences between frames, so
    # NAVSIM's local poses stand in for ego.npy's world poses. NAVSIM gives no yaw rate; the
    # prompt does not read it.
    history_ego = np.zeros((history_frames, len(EGO_FIELDS)), np.float32)  # (T, 8)
    history_ego[:, [EGO["x"], EGO["y"], EGO["yaw"]]] = poses
    history_ego[:, [EGO["vx"], EGO["vy"]]] = velocities
    history_ego[:, [EGO["ax"], EGO["ay"]]] = accelerations

    velocity, acceleration = velocities[-1], accelerations[-1]
    return {
        "history": history,
        "history_poses": torch.from_numpy(poses),
        "velocity": torch.from_numpy(velocity.copy()),
        "acceleration": torch.from_numpy(acceleration.copy()),
        "command": torch.from_numpy(command),
        "ego_status": torch.from_numpy(np.concatenate([velocity, acceleration, command])),  # (8,)
        "history_ego": torch.from_numpy(history_ego),
    }


def features_to_batch(features: Mapping[str, torch.Tensor], history_rate_hz: float = 1 / NAVSIM_INTERVAL_S) -> dict:
    """Batched features ``(B, ...)`` -> the batch ``ChainedPlanner.plan`` takes: the tensors plus
    ``prompt`` (B strings), the motion prompt of the history frames as ``PlanningView`` writes it."""
    from drivelaw.data.prompts import motion_prompt

    batch = dict(features)
    history_ego = features["history_ego"].detach().cpu().float().numpy()  # (B, T, 8)
    future_s = NAVSIM_NUM_POSES * NAVSIM_INTERVAL_S  # the planned horizon: 8 poses at 0.5 s
    batch["prompt"] = [motion_prompt(ego, history_rate_hz, len(ego), "past", future_s=future_s) for ego in history_ego]
    return batch


def agent_input_to_batch(
    agent_input: AgentInput,
    width: int,
    height: int,
    camera: str = "cam_f0",
    device: str | torch.device = "cpu",
    history_frames: int = NAVSIM_HISTORY_FRAMES,
    history_rate_hz: float = 1 / NAVSIM_INTERVAL_S,
    official_frames: bool = False,
) -> dict:
    """A NAVSIM ``AgentInput`` -> a planning batch of size 1 for ``ChainedPlanner.plan``.

    Shapes: ``history`` ``(1, 3, T, height, width)`` in [-1, 1], ``history_poses`` ``(1, T, 3)``,
    ``velocity`` / ``acceleration`` ``(1, 2)``, ``command`` ``(1, 4)``, ``ego_status`` ``(1, 8)``,
    ``prompt`` a list of one string. ``width``/``height`` must be those the planner was trained on.
    """
    features = agent_input_features(agent_input, width, height, camera, history_frames, official_frames)
    return features_to_batch({k: v.unsqueeze(0).to(device) for k, v in features.items()}, history_rate_hz)


# -- NAVSIM feature / target builders -----------------------------------------------------------


class DriveLawFeatureBuilder(AbstractFeatureBuilder):
    """NAVSIM feature builder: the tensors of :func:`agent_input_features` (no prompt string:
    NAVSIM caches tensors; :meth:`DriveLawAgent.forward` writes the prompt from ``history_ego``)."""

    def __init__(
        self, width: int, height: int, camera: str = "cam_f0", history_frames: int = NAVSIM_HISTORY_FRAMES, official_frames: bool = False
    ):
        super().__init__()
        self.width, self.height, self.camera, self.history_frames = width, height, camera, history_frames
        self.official_frames = official_frames

    def get_unique_name(self) -> str:
        return "drivelaw_planning_features"

    def compute_features(self, agent_input: AgentInput) -> dict[str, torch.Tensor]:
        return agent_input_features(agent_input, self.width, self.height, self.camera, self.history_frames, self.official_frames)


class DriveLawTargetBuilder(AbstractTargetBuilder):
    """NAVSIM target builder: the human trajectory ``(num_poses, 3)`` in the current ego frame."""

    def __init__(self, trajectory_sampling: Any):
        super().__init__()
        self.trajectory_sampling = trajectory_sampling

    def get_unique_name(self) -> str:
        return "drivelaw_trajectory_target"

    def compute_targets(self, scene: Any) -> dict[str, torch.Tensor]:
        future = scene.get_future_trajectory(num_trajectory_frames=self.trajectory_sampling.num_poses)
        return {"trajectory": torch.from_numpy(np.asarray(future.poses, np.float32))}


# -- the agent --------------------------------------------------------------------------------------


def _base_takes_trajectory_sampling() -> bool:
    """NAVSIM v2.x's ``AbstractAgent.__init__`` takes ``trajectory_sampling``; v1.1's does not."""
    return "trajectory_sampling" in inspect.signature(AbstractAgent.__init__).parameters


class DriveLawAgent(AbstractAgent):
    """A drivelaw ``ChainedPlanner`` checkpoint behind NAVSIM's agent interface.

    It plans from the front camera's history frames and the current ego status only
    (``requires_scene=False``: no scene, no ground truth). The checkpoint is loaded in
    :meth:`initialize`, which NAVSIM calls once before the first :meth:`compute_trajectory`.
    Training stays in drivelaw: the builders exist for NAVSIM's feature caching and data
    loading, and there is no ``compute_loss``.
    """

    def __init__(
        self,
        checkpoint_path: str,
        trajectory_sampling: Any = None,
        camera: str = "cam_f0",
        width: int | None = None,
        height: int | None = None,
        history_frames: int = NAVSIM_HISTORY_FRAMES,
        device: str | None = None,
        seed: int = 0,
        vae: str | None = None,
        official_sampling: bool = False,
        pretrained: str | None = None,
    ) -> None:
        """
        Args:
            checkpoint_path: drivelaw ``ChainedPlanner`` Lightning checkpoint (``.ckpt``).
            trajectory_sampling: NAVSIM ``TrajectorySampling``; null: 8 poses at 0.5 s.
            camera: The camera the planner sees (the paper: front, ``cam_f0``).
            width: History frame width (px); null: the planning view the checkpoint records (refused
                when it records none: pass the size the planner was trained on).
            height: History frame height (px); null: as ``width``.
            history_frames: AgentInput frames the planner takes (NAVSIM: 4 at 0.5 s). Needed
                before :meth:`initialize`, as NAVSIM asks for the sensor config first.
            device: Where the planner runs; null: ``cuda`` when available, else ``cpu``.
            seed: Seed of the planner's initial noise, the same for every token (reproducible plans).
            vae: VAE folder of the training run, when the checkpoint's own (``vae: synthetic``'s cache
                folder) is not on this machine; null: the one the checkpoint names.
            official_sampling: Plan as the official code does (``action_arch: official`` checkpoints,
                e.g. from ``drivelaw import-official``): its frame preprocessing (stretched, not
                cropped), its prompt encoding and random draws (``official_sample_policy``: the VAE
                posterior sampled, ``seed`` seeding both of its generators; the official agent uses 42).
            pretrained: The pretrained LTX-Video folder (VAE, T5, scheduler; for imported official weights
                DriveLaW-Video) when the one the checkpoint names is not on this machine; null: the
                checkpoint's.
        """
        sampling = trajectory_sampling if trajectory_sampling is not None else default_trajectory_sampling()
        if _base_takes_trajectory_sampling():
            super().__init__(sampling, requires_scene=False)
        else:
            super().__init__(requires_scene=False)
        if camera not in CAMERAS:
            raise ValueError(f"camera must be one of {', '.join(CAMERAS)}, got {camera!r}")
        self._trajectory_sampling = sampling
        self.checkpoint_path = checkpoint_file(checkpoint_path)  # a sharded (FSDP2) folder: its consolidated copy
        self.camera = camera
        self.width, self.height = width, height
        self.history_frames = history_frames
        self.history_rate_hz = 1 / NAVSIM_INTERVAL_S
        self.device_name = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.seed = seed
        self.vae = vae
        self.pretrained = pretrained
        self.official_sampling = official_sampling
        self.planner = None

    def name(self) -> str:
        return self.__class__.__name__

    def get_sensor_config(self) -> Any:
        """The chosen camera at every history frame; no other camera, no lidar."""
        if not NAVSIM_AVAILABLE:
            raise ModuleNotFoundError("get_sensor_config builds a navsim SensorConfig: install navsim")
        return dataclasses.replace(SensorConfig.build_no_sensors(), **{self.camera: list(range(self.history_frames))})

    def initialize(self) -> None:
        """Load the planner with :func:`~drivelaw.models.planning_policy.load_planning_policy` (torch,
        diffusers and transformers: no Lightning, WebDataset or OpenCV) and check that its data
        settings agree with NAVSIM's input and output sampling."""
        from drivelaw.models.official_action import OfficialActionExpert
        from drivelaw.models.planning_policy import load_planning_policy

        data = self._resolve_image_size()
        for key, navsim_value in (("history_frames", self.history_frames), ("history_rate_hz", self.history_rate_hz)):
            if key in data and not math.isclose(float(data[key]), navsim_value):
                raise ValueError(f"the planner was trained with {key}={data[key]}, the agent feeds it {navsim_value}")
        if "history_rate_hz" not in data:
            warnings.warn(
                f"{self.checkpoint_path} does not record the rate of its history frames (feature shards cached before "
                f"drivelaw recorded it); it is assumed to be NAVSIM's {self.history_rate_hz:g} Hz, unchecked",
                stacklevel=2,
            )
        planner = load_planning_policy(self.checkpoint_path, self.device_name, vae=self.vae, pretrained=self.pretrained)
        future_rate_hz = float(data.get("future_rate_hz", 1 / NAVSIM_INTERVAL_S))
        num_poses = int(self._trajectory_sampling.num_poses)
        interval_s = float(self._trajectory_sampling.interval_length)
        if planner.action_dit.config.horizon != num_poses or not math.isclose(interval_s * future_rate_hz, 1.0):
            raise ValueError(
                f"the planner predicts {planner.action_dit.config.horizon} poses at {1 / future_rate_hz:g} s; "
                f"NAVSIM asks for {num_poses} at {interval_s:g} s"
            )
        official = planner.representation == "video" and isinstance(planner.action_dit, OfficialActionExpert)
        if self.official_sampling and not official:
            raise ValueError(f"official_sampling needs an action_arch: official video planner; {self.checkpoint_path} is not one")
        if self.official_sampling and planner.features.constant_prompt is None:
            warn_no_constant_prompt(self.checkpoint_path)
        self.planner = planner

    def _resolve_image_size(self) -> dict:
        """Fill ``width``/``height`` left null from the planning view the checkpoint records
        (:func:`planning_view`); returns that view. Refused when the size is neither given nor recorded."""
        data = planning_view(self.checkpoint_path)
        self.width = self.width or data.get("width")
        self.height = self.height or data.get("height")
        if self.width is None or self.height is None:
            raise ValueError(
                f"{self.checkpoint_path} records no planning frame size (a planner trained from feature or planning-latent "
                "shards before drivelaw recorded its planning view): pass the width and height it was trained on "
                "(DriveLawAgent width=... height=..., drivelaw navsim plan --width --height), or resave the checkpoint "
                "with a current drivelaw"
            )
        self.width, self.height = int(self.width), int(self.height)
        return data

    def get_feature_builders(self) -> list:
        if self.width is None or self.height is None:
            self._resolve_image_size()
        return [DriveLawFeatureBuilder(self.width, self.height, self.camera, self.history_frames, self.official_sampling)]

    def get_target_builders(self) -> list:
        return [DriveLawTargetBuilder(self._trajectory_sampling)]

    def forward(self, features: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Batched features of :class:`DriveLawFeatureBuilder` -> ``{"trajectory": (B, 8, 3)}``."""
        if self.planner is None:
            raise RuntimeError("DriveLawAgent.initialize() must run before planning (it loads the checkpoint)")
        batch = features_to_batch({k: v.to(self.device_name) for k, v in features.items()}, self.history_rate_hz)
        if self.official_sampling:
            from drivelaw.models.planning_policy import official_sample_policy

            normalized = official_sample_policy(self.planner, batch, seed=self.seed, noise_seed=self.seed)
            return {"trajectory": self.planner.normalizer.denormalize(normalized).float()}
        generator = torch.Generator(self.device_name).manual_seed(self.seed)
        return {"trajectory": self.planner.plan(batch, generator=generator).float()}

    def compute_trajectory(self, agent_input: AgentInput) -> Trajectory:
        """Plan from the AgentInput alone: poses ``(8, 3)`` x, y (m), heading (rad), current ego frame."""
        self.eval()
        if self.planner is None:
            raise RuntimeError("DriveLawAgent.initialize() must run before compute_trajectory (it loads the checkpoint)")
        features = agent_input_features(agent_input, self.width, self.height, self.camera, self.history_frames, self.official_sampling)
        with torch.no_grad():
            poses = self.forward({k: v.unsqueeze(0) for k, v in features.items()})["trajectory"][0]  # (8, 3)
        return Trajectory(poses.cpu().numpy().astype(np.float32), self._trajectory_sampling)


DriveLaWAgent = DriveLawAgent  # the paper's spelling


def warn_no_constant_prompt(checkpoint_path: str) -> None:
    """Official sampling of a planner without ``constant_prompt``: T5 reads drivelaw's motion prompts,
    where the official agent conditions on one constant prompt (its text is not part of drivelaw)."""
    warnings.warn(
        f"official_sampling: {checkpoint_path} has no constant_prompt, so T5 reads drivelaw's per-sample motion prompts, "
        "not the constant prompt the official NAVSIM agent uses; plans will differ from the official ones. Fix: rerun "
        f"`drivelaw import-official ... --constant-prompt TEXT` (or --constant-prompt-file) with the prompt of {OFFICIAL_PROMPT_SOURCE}",
        stacklevel=3,
    )


PLANNING_VIEW_KEYS = ("width", "height", "history_frames", "history_rate_hz", "future_poses", "future_rate_hz")
"""``drivelaw.data.planning_view.PLANNING_VIEW_FIELDS`` (not imported: that module needs OpenCV)."""


def planning_view(checkpoint_path: str) -> dict:
    """The planning view a planner checkpoint was trained on (``PLANNING_VIEW_KEYS``, those known):
    the one ``ChainedPlanner`` records (``drivelaw.planning_view``; for feature and planning-latent
    shards, their record), else its ``PlanningDataModule``'s hyperparameters (older checkpoints,
    ``drivelaw import-official``). Memory-mapped: weights are not read; ``weights_only=True``: a
    checkpoint cannot run code."""
    # mmap needs torch >= 2.1; NAVSIM v1.1 pins 2.0.1, which reads the whole file.
    mmap = {"mmap": True} if "mmap" in inspect.signature(torch.load).parameters else {}
    checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=True, **mmap)
    recorded = (checkpoint.get("drivelaw") or {}).get("planning_view")
    data = recorded if recorded else checkpoint.get("datamodule_hyper_parameters") or {}
    return {key: data[key] for key in PLANNING_VIEW_KEYS if key in data}


# -- plans and submissions ------------------------------------------------------------------------


def _poses_array(poses: Any, token: str) -> np.ndarray:
    poses = getattr(poses, "poses", poses)  # a Trajectory or its poses
    if isinstance(poses, torch.Tensor):
        poses = poses.detach().cpu().numpy()
    array = np.asarray(poses, np.float64)
    if array.shape != (NAVSIM_NUM_POSES, 3) or not np.isfinite(array).all():
        raise ValueError(f"plan of token {token!r} is {array.shape} (finite: {np.isfinite(array).all()}); expected finite ({NAVSIM_NUM_POSES}, 3)")
    return array


def export_plans_json(plans: Mapping[str, Any], path: str | Path, run: Mapping[str, Any] | None = None) -> Path:
    """Write ``{token: (8, 3) poses}`` (arrays, tensors or Trajectories) as plain JSON.

    The file: ``{"format", "frame": "current ego frame", "dt_s": 0.5, "num_poses": 8,
    "pose": ["x", "y", "heading"], "units": ..., "plans": {token: [[x, y, heading] x 8]}}``; x
    forward and y left in metres, heading in radians. ``scripts/navsim_submission.py`` reads it.
    ``run``: what made the plans (``drivelaw navsim plan``: the checkpoint and sampling settings),
    stored as ``"run"`` and read back by :func:`load_plans_run`.
    """
    path = Path(path)
    document = {
        **({"run": dict(run)} if run is not None else {}),
        "format": PLANS_FORMAT,
        "frame": PLAN_FRAME,
        "dt_s": NAVSIM_INTERVAL_S,
        "num_poses": NAVSIM_NUM_POSES,
        "pose": ["x", "y", "heading"],
        "units": "x, y in metres (x forward, y left), heading in radians",
        "plans": {str(token): _poses_array(poses, token).tolist() for token, poses in plans.items()},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    partial.write_text(json.dumps(document, allow_nan=False))
    partial.replace(path)  # atomic: a killed run leaves the previous file whole
    return path


def load_plans_json(path: str | Path) -> dict[str, np.ndarray]:
    """Read :func:`export_plans_json`'s file back: ``{token: float32 (8, 3)}``."""
    document = json.loads(Path(path).read_text())
    expected = {"format": PLANS_FORMAT, "frame": PLAN_FRAME, "dt_s": NAVSIM_INTERVAL_S, "num_poses": NAVSIM_NUM_POSES}
    wrong = {key: document.get(key) for key, value in expected.items() if document.get(key) != value}
    if wrong:
        raise ValueError(f"{path} is not a drivelaw NAVSIM plans file: {wrong} (expected {expected})")
    return {token: _poses_array(poses, token).astype(np.float32) for token, poses in document["plans"].items()}


def load_plans_run(path: str | Path) -> dict | None:
    """The ``run`` record of :func:`export_plans_json`'s file (None: written without one)."""
    run = json.loads(Path(path).read_text()).get("run")
    return dict(run) if isinstance(run, dict) else None


def _to_trajectories(predictions: Mapping[str, Any], sampling: Any) -> dict:
    out = {}
    for token, value in predictions.items():
        out[token] = value if isinstance(value, Trajectory) else Trajectory(_poses_array(value, token).astype(np.float32), sampling)
    return out


def write_submission_pickle(
    predictions: Mapping[str, Any],
    path: str | Path,
    team_name: str,
    authors: str,
    email: str,
    institution: str,
    country: str,
    second_stage_predictions: Mapping[str, Any] | None = None,
    trajectory_sampling: Any = None,
) -> Path:
    """Write NAVSIM's leaderboard pickle (needs navsim: the pickle holds its ``Trajectory`` objects).

    ``predictions``: ``{token: Trajectory or (8, 3) poses}``. Without ``second_stage_predictions``
    it is NAVSIM v1.1's format (``predictions = [{token: Trajectory}]``, the navtest PDMS
    leaderboard); with them, v2.x's two-stage format (``first_stage_predictions``,
    ``second_stage_predictions``).
    """
    if not NAVSIM_AVAILABLE:
        raise ModuleNotFoundError(
            "write_submission_pickle needs navsim; without it, use export_plans_json and run "
            "scripts/navsim_submission.py in NAVSIM's environment"
        )
    sampling = trajectory_sampling if trajectory_sampling is not None else default_trajectory_sampling()
    submission: dict[str, Any] = {
        "team_name": team_name,
        "authors": authors,
        "email": email,
        "institution": institution,
        "country / region": country,
    }
    if second_stage_predictions is None:
        submission["predictions"] = [_to_trajectories(predictions, sampling)]
    else:
        submission["first_stage_predictions"] = [_to_trajectories(predictions, sampling)]
        submission["second_stage_predictions"] = [_to_trajectories(second_stage_predictions, sampling)]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as file:
        pickle.dump(submission, file)
    return path
