"""The NAVSIM adapter against a stand-in of navsim's dataclasses (navsim is not installed here; the
stand-in has v1.1's fields and NAVSIM's 1080 x 1920 camera images): both AbstractAgent constructor
styles, AgentInput -> planning batch, a tiny planner checkpoint behind compute_trajectory, the
plans JSON and the submission pickle, ``drivelaw navsim plan`` on an OpenScene tree, and the
import guard."""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import pickle
import subprocess
import sys
import types
from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np
import pytest
import torch

import drivelaw.integrations.navsim as adapter
from drivelaw.data.prompts import motion_prompt
from test_convert_navsim import SPEED as LOG_SPEED
from test_convert_navsim import TEST_LOG, write_log
from test_convert_navsim import token as log_token

from helpers import arc_ego, save_tiny_planner_checkpoint

CAMERAS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
SCRIPT = Path(__file__).parents[1] / "scripts" / "navsim_submission.py"
SPEED = 8.0  # m/s, straight ahead


# -- a stand-in navsim package ------------------------------------------------------------------


def fake_navsim(version: str) -> dict[str, types.ModuleType]:
    """The parts of navsim the adapter touches, with v1.1's or v2.x's AbstractAgent constructor."""

    @dataclasses.dataclass(frozen=True)
    class TrajectorySampling:  # nuplan's: any two of the three fields give the third
        num_poses: int | None = None
        time_horizon: float | None = None
        interval_length: float | None = None

        def __post_init__(self):
            if self.num_poses is None:
                object.__setattr__(self, "num_poses", int(round(self.time_horizon / self.interval_length)))

    @dataclasses.dataclass
    class Camera:
        image: np.ndarray | None = None
        sensor2lidar_rotation: np.ndarray | None = None
        sensor2lidar_translation: np.ndarray | None = None
        intrinsics: np.ndarray | None = None
        distortion: np.ndarray | None = None

    Cameras = dataclasses.make_dataclass("Cameras", [(name, Camera) for name in CAMERAS])

    @dataclasses.dataclass
    class Lidar:
        lidar_pc: np.ndarray | None = None

    @dataclasses.dataclass
    class EgoStatus:
        ego_pose: np.ndarray
        ego_velocity: np.ndarray
        ego_acceleration: np.ndarray
        driving_command: np.ndarray
        in_global_frame: bool = False

    @dataclasses.dataclass
    class AgentInput:
        ego_statuses: list
        cameras: list
        lidars: list

    @dataclasses.dataclass
    class Trajectory:
        poses: np.ndarray
        trajectory_sampling: TrajectorySampling = TrajectorySampling(time_horizon=4, interval_length=0.5)

        def __post_init__(self):
            assert self.poses.ndim == 2 and self.poses.shape == (self.trajectory_sampling.num_poses, 3)

    @dataclasses.dataclass
    class SensorConfig:
        cam_f0: bool | list
        cam_l0: bool | list
        cam_l1: bool | list
        cam_l2: bool | list
        cam_r0: bool | list
        cam_r1: bool | list
        cam_r2: bool | list
        cam_b0: bool | list
        lidar_pc: bool | list

        @classmethod
        def build_no_sensors(cls):
            return cls(**{f.name: False for f in dataclasses.fields(cls)})

    class AbstractAgentBase(torch.nn.Module, ABC):
        @abstractmethod
        def name(self) -> str: ...

        @abstractmethod
        def get_sensor_config(self): ...

        @abstractmethod
        def initialize(self) -> None: ...

    if version == "v1.1":

        class AbstractAgent(AbstractAgentBase):
            def __init__(self, requires_scene: bool = False):
                super().__init__()
                self.requires_scene = requires_scene
    else:

        class AbstractAgent(AbstractAgentBase):
            def __init__(self, trajectory_sampling: TrajectorySampling, requires_scene: bool = False):
                super().__init__()
                self.requires_scene = requires_scene
                self._trajectory_sampling = trajectory_sampling

    class AbstractFeatureBuilder:
        pass

    class AbstractTargetBuilder:
        pass

    contents = {
        "navsim.common.dataclasses": [TrajectorySampling, Camera, Cameras, Lidar, EgoStatus, AgentInput, Trajectory, SensorConfig],
        "navsim.agents.abstract_agent": [AbstractAgent],
        "navsim.planning.training.abstract_feature_target_builder": [AbstractFeatureBuilder, AbstractTargetBuilder],
    }
    modules = {name: types.ModuleType(name) for name in ("navsim", "navsim.agents", "navsim.common", "navsim.planning", "navsim.planning.training")}
    for module_name, classes in contents.items():
        module = modules[module_name] = types.ModuleType(module_name)
        for cls in classes:
            cls.__module__, cls.__qualname__ = module_name, cls.__name__  # so that pickle finds them
            setattr(module, cls.__name__, cls)
    return modules


@pytest.fixture(params=["v1.1", "v2.2"])
def navsim(request, monkeypatch):
    """The stand-in navsim in ``sys.modules`` with the adapter reloaded against it; afterwards the
    adapter is reloaded without it."""
    modules = fake_navsim(request.param)
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    module = importlib.reload(adapter)
    yield types.SimpleNamespace(version=request.param, adapter=module, **vars(modules["navsim.common.dataclasses"]),
                                AbstractAgent=modules["navsim.agents.abstract_agent"].AbstractAgent)
    monkeypatch.undo()
    importlib.reload(adapter)


def agent_input(navsim, drop_image_at: int | None = None):
    """4 frames at 0.5 s of a straight drive at SPEED, front camera 1920 x 1080, oldest first."""
    rng = np.random.default_rng(0)
    statuses, cameras = [], []
    for index, t in enumerate((-1.5, -1.0, -0.5, 0.0)):
        statuses.append(navsim.EgoStatus(
            ego_pose=np.array([SPEED * t, 0.0, 0.0], np.float32),
            ego_velocity=np.array([SPEED, 0.0], np.float32),
            ego_acceleration=np.zeros(2, np.float32),
            driving_command=np.array([0, 1, 0, 0]),
        ))
        # NAVSIM's cameras: np.array(PIL.Image.open(jpg)), RGB uint8 [1080, 1920, 3].
        image = None if index == drop_image_at else rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8)
        cameras.append(navsim.Cameras(**{name: navsim.Camera(image=image if name == "cam_f0" else None) for name in CAMERAS}))
    return navsim.AgentInput(statuses, cameras, [navsim.Lidar() for _ in statuses])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A tiny planner checkpoint (``helpers.save_tiny_planner_checkpoint``)."""
    return save_tiny_planner_checkpoint(tmp_path_factory.mktemp("navsim") / "planner.ckpt")


# -- tests ----------------------------------------------------------------------------------------


def test_agent_subclasses_navsim_abstract_agent_in_both_constructor_styles(navsim, checkpoint):
    agent = navsim.adapter.DriveLawAgent(checkpoint_path=str(checkpoint))
    assert isinstance(agent, navsim.AbstractAgent) and agent.requires_scene is False
    assert agent.name() == "DriveLawAgent" and navsim.adapter.DriveLaWAgent is navsim.adapter.DriveLawAgent
    assert agent._trajectory_sampling.num_poses == 8 and agent._trajectory_sampling.interval_length == 0.5
    config = agent.get_sensor_config()
    assert isinstance(config, navsim.SensorConfig) and config.cam_f0 == [0, 1, 2, 3]
    assert not any(getattr(config, name) for name in (*CAMERAS[1:], "lidar_pc"))
    [features] = agent.get_feature_builders()
    assert (features.width, features.height) == (64, 32)  # from the checkpoint's data module
    sampling = navsim.TrajectorySampling(time_horizon=4, interval_length=0.5)
    assert navsim.adapter.DriveLawAgent(str(checkpoint), trajectory_sampling=sampling)._trajectory_sampling is sampling


def test_compute_trajectory_plans_eight_finite_poses_without_a_scene(navsim, checkpoint):
    agent = navsim.adapter.DriveLawAgent(str(checkpoint), device="cpu")
    with pytest.raises(RuntimeError, match="initialize"):
        agent.compute_trajectory(agent_input(navsim))
    agent.initialize()
    saved = torch.load(checkpoint, weights_only=False)["state_dict"]
    torch.testing.assert_close(agent.planner.normalizer.mean, saved["normalizer.mean"])  # the checkpoint's planner
    trajectory = agent.compute_trajectory(agent_input(navsim))
    assert isinstance(trajectory, navsim.Trajectory)
    assert trajectory.poses.shape == (8, 3) and trajectory.poses.dtype == np.float32 and np.isfinite(trajectory.poses).all()
    np.testing.assert_array_equal(agent.compute_trajectory(agent_input(navsim)).poses, trajectory.poses)  # seeded noise


def test_agent_input_becomes_the_planning_batch(navsim):
    batch = navsim.adapter.agent_input_to_batch(agent_input(navsim), width=64, height=32)
    assert batch["history"].shape == (1, 3, 4, 32, 64) and batch["history"].dtype == torch.float32
    assert -1.0 <= batch["history"].min() and batch["history"].max() <= 1.0
    assert batch["history_poses"].shape == (1, 4, 3)
    torch.testing.assert_close(batch["history_poses"][0, :, 0], torch.tensor([-12.0, -8.0, -4.0, 0.0]))
    torch.testing.assert_close(batch["ego_status"], torch.tensor([[SPEED, 0, 0, 0, 0, 1, 0, 0]]))
    assert batch["velocity"].shape == batch["acceleration"].shape == (1, 2) and batch["command"].shape == (1, 4)
    # The prompt PlanningView writes for the same drive in world coordinates.
    world = arc_ego(4, fps=2.0, speed=SPEED, start=(30.0, -7.0, 0.4))
    assert batch["prompt"] == [motion_prompt(world, 2.0, 4, "past", future_s=4.0)]
    assert "generate the next 4.0 seconds" in batch["prompt"][0]


def test_a_missing_camera_image_names_the_camera(navsim):
    with pytest.raises(ValueError, match="frame 2 has no cam_f0 image"):
        navsim.adapter.agent_input_to_batch(agent_input(navsim, drop_image_at=2), width=64, height=32)


def test_a_checkpoint_trained_on_other_history_is_refused(navsim, checkpoint, tmp_path):
    state = torch.load(checkpoint, weights_only=False)
    state["datamodule_hyper_parameters"]["history_frames"] = 6
    torch.save(state, tmp_path / "six.ckpt")
    with pytest.raises(ValueError, match="history_frames=6"):
        navsim.adapter.DriveLawAgent(str(tmp_path / "six.ckpt"), device="cpu").initialize()


def test_a_checkpoint_without_a_planning_view_is_refused_unless_given_the_frame_size(navsim, checkpoint, tmp_path):
    state = torch.load(checkpoint, weights_only=False)
    state["datamodule_hyper_parameters"] = {"train_shards": ["features/"]}  # FeatureDataModule's: no frame size
    state.pop("drivelaw", None)
    torch.save(state, tmp_path / "unknown.ckpt")
    with pytest.raises(ValueError, match="records no planning frame size.*width"):
        navsim.adapter.DriveLawAgent(str(tmp_path / "unknown.ckpt"), device="cpu").initialize()
    with pytest.raises(ValueError, match="records no planning frame size"):
        navsim.adapter.DriveLawAgent(str(tmp_path / "unknown.ckpt")).get_feature_builders()
    agent = navsim.adapter.DriveLawAgent(str(tmp_path / "unknown.ckpt"), device="cpu", width=64, height=32)
    with pytest.warns(UserWarning, match="does not record the rate of its history frames"):
        agent.initialize()
    assert agent.compute_trajectory(agent_input(navsim)).poses.shape == (8, 3)

    # The view ChainedPlanner records (feature shards' 128 x 64 here) wins over the data module's hyperparameters.
    state["drivelaw"] = {"planning_view": {"width": 128, "height": 64, "history_frames": 4, "history_rate_hz": 1.0}}
    torch.save(state, tmp_path / "recorded.ckpt")
    [features] = navsim.adapter.DriveLawAgent(str(tmp_path / "recorded.ckpt")).get_feature_builders()
    assert (features.width, features.height) == (128, 64)
    with pytest.raises(ValueError, match="history_rate_hz=1.0"):
        navsim.adapter.DriveLawAgent(str(tmp_path / "recorded.ckpt"), device="cpu").initialize()


def test_plans_json_round_trips_and_becomes_the_submission_pickle(navsim, tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    plans = {"token_a": rng.normal(size=(8, 3)).astype(np.float32), "token_b": torch.randn(8, 3)}
    path = navsim.adapter.export_plans_json(plans, tmp_path / "plans.json")
    loaded = navsim.adapter.load_plans_json(path)
    assert set(loaded) == set(plans)
    np.testing.assert_array_equal(loaded["token_a"], plans["token_a"])
    np.testing.assert_array_equal(loaded["token_b"], plans["token_b"].numpy())
    with pytest.raises(ValueError, match="token_c"):
        navsim.adapter.export_plans_json({"token_c": np.zeros((6, 3))}, tmp_path / "bad.json")

    spec = importlib.util.spec_from_file_location("navsim_submission", SCRIPT)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    people = ["--team-name", "t", "--authors", "a", "--email", "e", "--institution", "i", "--country", "c"]
    out = script.main([str(path), "--output", str(tmp_path / "submission.pkl"), *people])
    submission = pickle.loads(out.read_bytes())
    assert {k: submission[k] for k in ("team_name", "authors", "email", "institution", "country / region")} == dict(
        team_name="t", authors="a", email="e", institution="i", **{"country / region": "c"}
    )
    [predictions] = submission["predictions"]
    assert isinstance(predictions["token_a"], navsim.Trajectory)
    np.testing.assert_array_equal(predictions["token_a"].poses, plans["token_a"])

    # The in-process writer gives the same file; with a second stage, v2.x's two-stage keys.
    direct = navsim.adapter.write_submission_pickle(loaded, tmp_path / "direct.pkl", "t", "a", "e", "i", "c")
    assert pickle.loads(direct.read_bytes()).keys() == submission.keys()
    two_stage = script.main([str(path), "--second-stage", str(path), "--output", str(tmp_path / "two.pkl"), *people])
    assert {"first_stage_predictions", "second_stage_predictions"} <= pickle.loads(two_stage.read_bytes()).keys()


def test_adapter_imports_without_navsim_lightning_or_webdataset():
    module = importlib.reload(adapter)
    assert not module.NAVSIM_AVAILABLE and issubclass(module.DriveLawAgent, torch.nn.Module)
    assert callable(module.agent_input_to_batch) and callable(module.export_plans_json)
    code = (
        "import sys; import drivelaw.integrations.navsim as m; assert not m.NAVSIM_AVAILABLE; "
        "print([name for name in ('webdataset', 'lightning', 'pytorch_lightning') if name in sys.modules])"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def write_navtest(path, tokens) -> None:
    """A scene filter in the layout of NAVSIM's scene_filter/navtest.yaml."""
    lines = ["_target_: navsim.common.dataclasses.SceneFilter", "_convert_: 'all'", "num_history_frames: 4",
             "num_future_frames: 10", "frame_interval: 1", "has_route: true", "max_scenes: null", "log_names: null", "tokens:"]
    path.write_text("\n".join(lines + [f"  - '{t}'" for t in tokens]) + "\n")


@pytest.mark.parametrize("navsim", ["v1.1"], indirect=True)  # the submission format is v1.1's (navtest)
def test_navsim_plan_writes_the_plans_of_a_scene_filter_and_resumes(navsim, checkpoint, tmp_path, capsys):
    from drivelaw.commands.main import main
    from drivelaw.integrations.navsim_logs import scene_agent_inputs

    write_log(tmp_path / "openscene", "test", TEST_LOG, 13)
    logs, sensors = tmp_path / "openscene" / "navsim_logs" / "test", tmp_path / "openscene" / "sensor_blobs" / "test"
    tokens = [log_token(TEST_LOG, frame) for frame in range(3, 9)]
    write_navtest(tmp_path / "navtest.yaml", [*tokens, log_token(TEST_LOG, 1), "0000missing"])
    common = ["navsim", "plan", "--ckpt", str(checkpoint), "--logs", str(logs), "--sensors", str(sensors),
              "--scene-filter", str(tmp_path / "navtest.yaml"), "--device", "cpu"]

    # NAVSIM's AgentInput from the log: poses relative to the token frame, the measured dynamic state.
    [(first, scene)] = list(scene_agent_inputs(logs, sensors, tokens[:1]))
    assert first == tokens[0] and len(scene.ego_statuses) == 4 and scene.cameras[0].cam_f0.image.shape == (32, 64, 3)
    np.testing.assert_allclose(scene.ego_statuses[-1].ego_pose, 0.0, atol=1e-6)
    assert scene.ego_statuses[0].ego_pose[0] < -10 and scene.ego_statuses[-1].ego_velocity[0] == LOG_SPEED

    assert main([*common, "--out", str(tmp_path / "x.json")]) == 2  # no --trust-pickle: refused before reading
    assert not (tmp_path / "x.json").exists()
    assert main([*common, "--trust-pickle", "--batch-size", "4", "--out", str(tmp_path / "plans.json")]) == 1  # 2 skipped
    plans = navsim.adapter.load_plans_json(tmp_path / "plans.json")
    assert sorted(plans) == sorted(tokens)

    # Batch-size independent (noise per token), and resumable: a missing token is planned again, the rest kept.
    assert main([*common, "--trust-pickle", "--batch-size", "1", "--out", str(tmp_path / "single.json")]) == 1
    single = navsim.adapter.load_plans_json(tmp_path / "single.json")
    for token in tokens:
        np.testing.assert_allclose(single[token], plans[token], atol=1e-5)
    run = navsim.adapter.load_plans_run(tmp_path / "single.json")
    assert run["checkpoint"] == str(checkpoint.resolve()) and run["official_sampling"] is False and run["seed"] == 0
    del single[tokens[2]]
    single[tokens[0]] = np.zeros((8, 3), np.float32)  # a kept plan is not recomputed
    navsim.adapter.export_plans_json(single, tmp_path / "single.json", run)
    assert main([*common, "--trust-pickle", "--out", str(tmp_path / "single.json")]) == 1
    resumed = navsim.adapter.load_plans_json(tmp_path / "single.json")
    np.testing.assert_allclose(resumed[tokens[2]], plans[tokens[2]], atol=1e-5)
    assert (resumed[tokens[0]] == 0).all()

    # Plans of another checkpoint, or of unknown origin, are not kept silently: refused, or replaced under --overwrite.
    other = torch.load(checkpoint, weights_only=False)
    other["state_dict"]["normalizer.mean"] += 1.0
    torch.save(other, tmp_path / "other.ckpt")
    rerun = [*common, "--trust-pickle", "--out", str(tmp_path / "single.json")]
    rerun[rerun.index("--ckpt") + 1] = str(tmp_path / "other.ckpt")
    capsys.readouterr()
    assert main(rerun) == 2
    assert "checkpoint_fingerprint" in (error := capsys.readouterr().err) and "--overwrite" in error
    assert main([*rerun, "--overwrite"]) == 1
    replaced = navsim.adapter.load_plans_json(tmp_path / "single.json")
    assert sorted(replaced) == sorted(tokens) and not (replaced[tokens[0]] == 0).all()
    assert navsim.adapter.load_plans_run(tmp_path / "single.json")["checkpoint"] == str((tmp_path / "other.ckpt").resolve())
    navsim.adapter.export_plans_json(plans, tmp_path / "unknown.json")  # no run record
    assert main([*common, "--trust-pickle", "--out", str(tmp_path / "unknown.json")]) == 2
    assert "no record of the checkpoint" in capsys.readouterr().err

    # The plans become NAVSIM's submission pickle.
    spec = importlib.util.spec_from_file_location("navsim_submission", SCRIPT)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    people = ["--team-name", "t", "--authors", "a", "--email", "e", "--institution", "i", "--country", "c"]
    [predictions] = pickle.loads(script.main([str(tmp_path / "plans.json"), "--output", str(tmp_path / "s.pkl"), *people]).read_bytes())["predictions"]
    assert sorted(predictions) == sorted(tokens) and isinstance(predictions[tokens[0]], navsim.Trajectory)


def test_the_navsim_agent_config_names_the_agents_arguments(navsim, checkpoint):
    import inspect

    import yaml

    config = yaml.safe_load((Path(__file__).parents[1] / "scripts" / "navsim" / "drivelaw_agent.yaml").read_text())
    module, _, name = config.pop("_target_").rpartition(".")
    agent_class = getattr(importlib.import_module(module), name)
    assert agent_class is navsim.adapter.DriveLawAgent
    assert config.pop("_convert_") == "all" and config.pop("checkpoint_path") == "???"  # Hydra's mandatory value
    assert set(config) <= set(inspect.signature(agent_class).parameters)
    sampling = config.pop("trajectory_sampling")
    assert sampling.pop("_target_").endswith("trajectory_sampling.TrajectorySampling")
    sampling.pop("_convert_")
    agent = agent_class(str(checkpoint), trajectory_sampling=navsim.TrajectorySampling(**sampling), **config)
    assert agent._trajectory_sampling.num_poses == 8
