"""Test reports and media loggers on tiny runs: printed tables, JSON, W&B media (offline)."""

import json

import lightning
import numpy as np
import pytest
import torch
import wandb
from lightning.pytorch.loggers import WandbLogger

from drivelaw.callbacks import FVDLogger, PlanningMetricsReport, TrajectoryPlotLogger, VideoMetricsReport
from drivelaw.data import PlanningDataModule, VideoClipDataModule
from drivelaw.data.schema import NAVSIM_EGO, NUSCENES_EGO
from drivelaw.lit.baselines import BaselinePlanner
from drivelaw.lit.video import VideoWorldModel
from drivelaw.metrics.eval_sampler import describe, evaluation_windows, window_key
from drivelaw.metrics.planning.reliance import per_sample_values

from helpers import write_clip_shards

# Small detector inputs keep the real architectures fast on a CPU (defaults: 224 and 299).
RANDOM_DETECTORS = {"allow_random_weights": True, "fvd_frame_size": 16, "fid_image_size": 75}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return write_clip_shards(tmp_path_factory.mktemp("clips"), shards=1, per_shard=4, num_frames=49, width=64, height=32)


@pytest.fixture(scope="module")
def one_clip(tmp_path_factory):
    """Detectors on a CPU cost seconds per clip: the scoring tests use one scene."""
    return write_clip_shards(tmp_path_factory.mktemp("one"), shards=1, per_shard=1, num_frames=49, width=64, height=32)


def trainer(tmp_path, callbacks, logger=False, **kwargs):
    return lightning.Trainer(
        logger=logger, default_root_dir=tmp_path, callbacks=callbacks, accelerator="cpu", devices=1,
        enable_progress_bar=False, enable_model_summary=False, enable_checkpointing=False, **kwargs,
    )


def video_data(shards, batch_size=2, **kwargs):
    return VideoClipDataModule(
        num_frames=17, width=64, height=32, history_frames=9, val_shards=shards, num_workers=0, batch_size=batch_size, **kwargs
    )


def video_model():
    return VideoWorldModel(preset="tiny", pretrained=None, history_frames=9, sampling_steps=2)


def planning_data(shards, **kwargs):
    return PlanningDataModule(width=64, height=32, num_workers=0, val_shards=shards, batch_size=2, **kwargs)


# ---------------------------------------------------------------------------------------------
# Planning report
# ---------------------------------------------------------------------------------------------


def test_planning_report_prints_both_tables_and_writes_json(shards, tmp_path, capsys):
    output = tmp_path / "report" / "planning.json"
    results = trainer(tmp_path, [PlanningMetricsReport(output=str(output))]).test(
        BaselinePlanner(kind="constant_velocity"), datamodule=planning_data(shards), verbose=False
    )
    printed = capsys.readouterr().out
    assert "Planning (open loop): 4 scenes" in printed
    assert "L2 (m)" in printed and "Collision (%)" in printed
    assert "ST-P3 (mean up to t)" in printed and "UniAD (value at t)" in printed
    assert "PDMS-style (local, not NAVSIM): 4 scenes scored" in printed
    assert all(column in printed for column in ("NC", "DAC", "TTC", "C", "EP", "PDMS"))

    report = json.loads(output.read_text())["planning"]
    open_loop = report["open_loop"]
    assert open_loop["scenes"] == 4
    for protocol in ("stp3", "uniad"):
        assert set(open_loop[protocol]["l2_m"]) == {"1s", "2s", "3s", "avg"}
        # Constant velocity on the handmade straight, constant-speed clips is the ground truth.
        assert all(value < 1e-3 for value in open_loop[protocol]["l2_m"].values())
        assert all(value == 0.0 for value in open_loop[protocol]["collision"].values())
    assert {"NC", "DAC", "TTC", "C", "EP", "PDMS", "scenes", "skipped_scenes"} <= set(report["pdms_local"])
    assert report["pdms_local"]["NC"] == 1.0 and report["pdms_local"]["scenes"] == 4
    assert results[0]["test/l2_uniad_3s"] < 1e-3 and "test/pdms_local/score" in results[0]


def test_a_planner_of_8_poses_is_scored_on_the_first_6_at_every_keyframe_anchor(shards, tmp_path):
    """configs/nuscenes_eval.yaml's setting: 6 ground-truth poses (3 s) at every 2 Hz anchor. The 8-pose
    constant-velocity plan is scored by its first 6 (any other 6 would be metres off on these straight
    clips) at 1 / 2 / 3 s = poses 1, 3, 5; a planner shorter than the ground truth is refused."""
    data = {"future_poses": 6, "eval_anchors": "all", "anchor_rate_hz": 2.0}
    output = tmp_path / "planning.json"
    results = trainer(tmp_path, [PlanningMetricsReport(output=str(output))]).test(
        BaselinePlanner(kind="constant_velocity"), datamodule=planning_data(shards, **data), verbose=False
    )
    report = json.loads(output.read_text())["planning"]
    assert report["open_loop"]["scenes"] == 4 * 4  # 4 clips x 4 anchors (1.5, 2, 2.5, 3 s)
    assert all(value < 1e-3 for value in report["open_loop"]["uniad"]["l2_m"].values())
    assert results[0]["test/l2_uniad_3s"] < 1e-3 and results[0]["test/l2_3s"] < 1e-3
    with pytest.raises(ValueError, match="plans 4 poses but the data has 6 ground-truth poses"):
        trainer(tmp_path, [PlanningMetricsReport(output=str(output))]).test(
            BaselinePlanner(kind="constant_velocity", horizon=4), datamodule=planning_data(shards, **data), verbose=False
        )


def test_planning_report_refuses_a_step_that_is_not_the_datas_pose_period():
    from types import SimpleNamespace

    run = SimpleNamespace(datamodule=SimpleNamespace(planning_view={"future_rate_hz": 4.0}))
    with pytest.raises(ValueError, match=r"step_s=0.5 s but the data's poses come every 0.25 s"):
        PlanningMetricsReport().on_test_start(run, None)


def test_planning_report_defaults_to_the_root_dir(shards, tmp_path):
    trainer(tmp_path, [PlanningMetricsReport(pdms_local=False)]).test(
        BaselinePlanner(kind="constant_velocity"), datamodule=planning_data(shards), verbose=False
    )
    report = json.loads((tmp_path / "test_metrics.json").read_text())["planning"]
    assert "pdms_local" not in report and report["open_loop"]["scenes"] == 4


def stopped_scenes_with_an_agent_ahead(ego_shape: torch.Tensor | None) -> dict:
    """Two scenes of a car standing still, an agent whose rear is 3.6 m ahead of the pose (x in [3.6, 7.6]);
    the expert stood 10 m further back, clear of it (collisions of the GT box would not count)."""
    agents = torch.zeros(2, 9, 1, 8)
    agents[..., 0, :] = torch.tensor([1.0, 5.6, 0.0, 0.0, 4.0, 2.0, 0.0, 0.0])
    road = {"drivable_area": [np.array([[-20, -5], [20, -5], [20, 5], [-20, 5]], np.float32)], "lane_centerlines": []}
    expert = torch.zeros(2, 8, 3)
    expert[..., 0] = -10.0
    batch = {"key": ["navsim", "nuscenes"], "trajectory": expert, "agents": agents, "map": [road, road],
             "velocity": torch.zeros(2, 2), "ego_status": torch.zeros(2, 8)}  # fmt: skip
    return batch if ego_shape is None else {**batch, "ego_shape": ego_shape}


def test_planning_report_scores_each_sample_with_its_batch_ego_box_else_its_own():
    plan = torch.zeros(2, 8, 3)
    shapes = torch.from_numpy(np.stack([NAVSIM_EGO.as_array(), NUSCENES_EGO.as_array()]))  # (B, 3)
    per_sample = PlanningMetricsReport()
    per_sample.on_test_batch_end(None, None, {"plan": plan}, stopped_scenes_with_an_agent_ahead(shapes), 0)
    values = per_sample.compute()  # the Pacifica at its rear axle reaches 4.049 m ahead, nuScenes' box 3.502 m
    assert values["collision_any_1s"] == 0.5 and values["pdms_local/nc"] == 0.5
    reliance = per_sample_values(plan, stopped_scenes_with_an_agent_ahead(shapes), ego=NUSCENES_EGO)
    assert reliance["collision_any_3s"].tolist() == [1.0, 0.0]

    pacifica = {"ego_length": 5.176, "ego_width": 2.297, "ego_pose_to_center": 1.461}
    fallback = PlanningMetricsReport(**pacifica)  # batches without ego_shape: the configured box
    fallback.on_test_batch_end(None, None, {"plan": plan}, stopped_scenes_with_an_agent_ahead(None), 0)
    assert fallback.compute()["collision_any_1s"] == 1.0
    default = PlanningMetricsReport()
    default.on_test_batch_end(None, None, {"plan": plan}, stopped_scenes_with_an_agent_ahead(None), 0)
    assert default.compute()["collision_any_1s"] == 0.0


def test_planning_report_scores_the_real_rows_of_a_padded_batch_only():
    """Several ranks: padding rows (drivelaw.data.padding) run the forwards and count for nothing."""
    plan = torch.zeros(2, 8, 3)
    shapes = torch.from_numpy(np.stack([NAVSIM_EGO.as_array(), NUSCENES_EGO.as_array()]))  # row 0 collides, row 1 not
    back = plan.clone()
    back[..., 0] = -10.0
    outputs = {"plan": plan, "variants": {"deranged_features": back}}
    report = PlanningMetricsReport()
    report.on_test_batch_end(None, None, outputs, {**stopped_scenes_with_an_agent_ahead(shapes), "padding": torch.tensor([False, True])}, 0)
    report.on_test_batch_end(None, None, outputs, {**stopped_scenes_with_an_agent_ahead(shapes), "padding": torch.tensor([True, True])}, 1)
    values = report.compute()
    assert values["scenes"] == 1 and values["collision_any_1s"] == 1.0 and values["pdms_local/scenes"] == 1
    assert report.compute_reliance()["deranged_features"]["collision_any_3s"]["n"] == 1


def test_reliance_counts_collisions_as_the_collision_table_does():
    # The expert stood where the plan stands, its Pacifica inside the agent: a ground-truth collision,
    # which the table leaves out (exclude_gt_collisions). A variant plan 10 m back is clear of it.
    plan = torch.zeros(2, 8, 3)
    batch = {**stopped_scenes_with_an_agent_ahead(torch.from_numpy(np.stack([NAVSIM_EGO.as_array()] * 2))),
             "trajectory": plan.clone()}  # fmt: skip
    back = plan.clone()
    back[..., 0] = -10.0
    outputs = {"plan": plan, "variants": {"deranged_features": back}}
    for exclude, table, change in ((True, 0.0, 0.0), (False, 1.0, -1.0)):
        report = PlanningMetricsReport(exclude_gt_collisions=exclude)
        report.on_test_batch_end(None, None, outputs, batch, 0)
        assert report.compute()["collision_any_3s"] == table
        assert report.compute_reliance()["deranged_features"]["collision_any_3s"]["mean"] == change


class ShiftedVariants(BaselinePlanner):
    """Constant velocity (exact on the handmade clips) with variants of known error."""

    def test_step(self, batch, batch_idx):
        plan = self.plan(batch)
        lateral = plan.clone()
        lateral[..., 1] += torch.arange(1, plan.shape[1] + 1, dtype=plan.dtype)  # 1 m more per step
        return {"plan": plan, "variants": {"deranged_features": lateral, "zero_features": plan.clone()}}


def test_planning_report_gives_feature_reliance_as_paired_differences(shards, tmp_path, capsys):
    trainer(tmp_path, [PlanningMetricsReport(pdms_local=False)]).test(
        ShiftedVariants(kind="constant_velocity"), datamodule=planning_data(shards), verbose=False
    )
    printed = capsys.readouterr().out
    assert "Feature reliance: variant - plan per sample" in printed and "features of another sample" in printed
    reliance = json.loads((tmp_path / "test_metrics.json").read_text())["planning"]["feature_reliance"]
    assert set(reliance) == {"name", "units", "deranged_features", "zero_features"}
    deranged = reliance["deranged_features"]
    assert deranged["l2_uniad_1s"]["mean"] == pytest.approx(2.0, abs=1e-3)  # pose 2 is 2 m off
    assert deranged["l2_uniad_3s"]["mean"] == pytest.approx(6.0, abs=1e-3) and deranged["l2_uniad_3s"]["n"] == 4
    assert deranged["l2_uniad_3s"]["se"] == pytest.approx(0.0, abs=1e-3)
    assert reliance["zero_features"]["l2_uniad_3s"]["mean"] == pytest.approx(0.0, abs=1e-6)


def test_paired_difference_standard_error():
    from drivelaw.metrics.planning.reliance import PairedDifference

    metric = PairedDifference(["d"])
    values = torch.tensor([1.0, 2.0, 3.0, float("nan"), 6.0])
    metric.update({"d": values[:2]})
    metric.update({"d": values[2:]})
    result = metric.compute()["d"]
    finite = values[~values.isnan()]
    assert result["n"] == 4 and result["mean"] == pytest.approx(3.0)
    assert result["se"] == pytest.approx(float(finite.std() / 2.0))


# ---------------------------------------------------------------------------------------------
# Video report
# ---------------------------------------------------------------------------------------------


def test_video_report_without_weights_prints_the_skip_line_and_the_loss(shards, tmp_path, capsys):
    callback = VideoMetricsReport(sampler="vista")
    trainer(tmp_path, [callback]).test(video_model(), datamodule=video_data(shards), verbose=False)
    printed = capsys.readouterr().out
    assert "FVD skipped: no i3d_weights given" in printed and "FID skipped: no inception_weights given" in printed
    assert "Video:" in printed and "FID" in printed and "FVD" in printed and "4 clips, sampler vista" in printed
    assert "sampler vista: one window per val scene" in printed and "n = 4 windows from 4 scenes" in printed
    report = json.loads((tmp_path / "test_metrics.json").read_text())["video"]
    assert report["fvd"] is None and report["fid"] is None and report["n_clips"] == 4
    assert (report["sampler_mode"], report["per_scene"], report["n_windows"]) == ("vista", None, 4)
    assert report["test_loss"] is not None and report["test_loss"] > 0


def test_video_report_says_when_n_is_too_small_for_the_gaussians(one_clip, tmp_path, capsys):
    run = trainer(tmp_path, [VideoMetricsReport(**RANDOM_DETECTORS)])
    run.test(video_model(), datamodule=video_data(one_clip), verbose=False)
    printed = capsys.readouterr().out
    # the default sampler, spread with 3 per scene: a 49-frame scene holds 3 17-frame windows 16 frames apart
    assert "3 clips, sampler spread (24 frames after the 9 conditioning frames)" in printed
    assert "sampler spread: 3 windows per val scene" in printed and "n = 3 windows from 1 scenes" in printed
    assert "windows overlap in 1 scenes (starts 2.00 s apart; a window spans 2 s)" in printed
    # said before generating, and again in the table: the count, the minimum and the setting to change
    assert "sampler spread gives 3 clips, FVD needs 401: it will be n/a" in printed
    hint = "for more clips raise VideoMetricsReport per_scene (now 3)"
    assert f"n too small for a 400-d Gaussian (need > 400 clips, have 3); {hint}" in printed
    assert f"n too small for a 2048-d Gaussian (need > 2048 frames, have 24); {hint}" in printed
    # each detector's preprocessing is printed beside its number
    assert "resized to 16x16" in printed and "resized to 75x75" in printed and "RANDOM WEIGHTS" in printed
    report = json.loads((tmp_path / "test_metrics.json").read_text())["video"]
    assert report["fvd"] is None and report["n_clips"] == report["n_windows"] == 3 and hint in report["fvd_note"]
    assert (report["sampler_mode"], report["per_scene"], report["fvd_min_clips"], report["fid_min_frames"]) == (
        "spread", 3, 401, 2049,
    )
    assert report["sampler"].startswith("sampler spread: 3 windows per val scene")


def test_video_report_epona_windows_give_an_fvd(one_clip, tmp_path, capsys):
    fvds = []
    for uint8_frames in (False, True):  # the stage configs' uint8 frames: the windows too become floats on the device
        torch.manual_seed(0)  # the same random I3D both times
        callback = VideoMetricsReport(metrics=["fvd"], min_samples=2, sampler="epona", **RANDOM_DETECTORS)
        run = trainer(tmp_path / str(uint8_frames), [callback])
        run.test(video_model(), datamodule=video_data(one_clip, uint8_frames=uint8_frames), verbose=False)
        printed = capsys.readouterr().out
        # 49 frames at 8 Hz hold two non-overlapping 17-frame windows (starts 0 and 17): the val view's and one more
        assert "n = 2 windows from 1 scenes" in printed and "2 clips" in printed
        report = json.loads((tmp_path / str(uint8_frames) / "test_metrics.json").read_text())["video"]
        assert report["n_clips"] == 2 and report["fvd"] is not None and report["fvd"] >= 0
        assert report["fid"] is None and "not requested" in report["fid_note"]
        fvds.append(report["fvd"])
    assert fvds[1] == pytest.approx(fvds[0], rel=1e-4)  # the same pixels, the same noise per clip key


# ---------------------------------------------------------------------------------------------
# The evaluation sampler
# ---------------------------------------------------------------------------------------------


def test_evaluation_windows_follow_the_documented_rules():
    index = [("a", 49, 8.0), ("b", 240, 12.0), ("short", 10, 8.0), ("slow", 100, 2.0)]
    assert evaluation_windows(index, "vista", 17, 8.0) == [("a", 0), ("b", 0)]
    epona = evaluation_windows(index, "epona", 17, 8.0)
    # at 12 Hz a 17-frame, 8 Hz window spans 24 source frames and the next one starts 26 frames later
    assert [w for w in epona if w[0] == "a"] == [("a", 0), ("a", 17)]
    assert [w for w in epona if w[0] == "b"] == [("b", 26 * k) for k in range(9)]
    assert evaluation_windows(index, "epona", 17, 8.0, per_scene=2) == [("a", 0), ("a", 17), ("b", 0), ("b", 26)]
    text = describe("epona", epona, 17, 8.0, scenes=len(index))
    assert "n = 11 windows from 2 scenes" in text and "2 of 4 scenes" in text
    assert window_key("b", 0) == "b" and window_key("b", 26) == "b-w26"
    with pytest.raises(ValueError, match="epona"):
        evaluation_windows(index, "all", 17, 8.0)


# ---------------------------------------------------------------------------------------------
# Media loggers with W&B offline
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def wandb_logger(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    logger = WandbLogger(offline=True, save_dir=str(tmp_path), project="drivelaw-tests")
    logged: list[dict] = []
    original = logger.experiment.log

    def record(data, *args, **kwargs):
        logged.append(dict(data))
        return original(data, *args, **kwargs)

    monkeypatch.setattr(logger.experiment, "log", record)
    yield logger, logged
    wandb.finish()


def test_video_report_fvd_frames_takes_the_first_predicted_frames_for_fvd_only():
    """fvd_frames: 16 is FVD-16 (StyleGAN-V / TATS): I3D sees the first 16 predicted frames; FID all of them."""
    from contextlib import nullcontext
    from types import SimpleNamespace

    class Recorder(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.seen = []

        def update(self, videos, real):
            self.seen.append((tuple(videos.shape), real))

    callback = VideoMetricsReport(metrics=[], fvd_frames=16)
    callback.frechet = {"fvd": Recorder(), "fid": Recorder()}
    truth = torch.zeros(2, 3, 9 + 20, 8, 8)  # 9 conditioning frames, 20 predicted
    module = SimpleNamespace(hparams=SimpleNamespace(history_frames=9), device=torch.device("cpu"),
                             generate=lambda batch, generator: {"video": truth.clone()})  # fmt: skip
    run = SimpleNamespace(precision_plugin=SimpleNamespace(forward_context=nullcontext))
    callback.score(run, module, {"video": truth, "key": ["a", "b"]})
    assert callback.frechet["fvd"].seen == [((2, 3, 16, 8, 8), True), ((2, 3, 16, 8, 8), False)]
    assert callback.frechet["fid"].seen == [((2, 3, 20, 8, 8), True), ((2, 3, 20, 8, 8), False)]
    padded = {"video": truth, "key": ["a", "b"], "padding": torch.tensor([False, True])}
    callback.score(run, module, padded)  # the whole batch generates; the padding row is not scored
    assert callback.frechet["fvd"].seen[2:] == [((1, 3, 16, 8, 8), True), ((1, 3, 16, 8, 8), False)]
    assert int(callback.metrics["clips"].compute()) == 3
    callback.fvd_frames = 24
    with pytest.raises(ValueError, match="fvd_frames=24 but the model predicts 20 frames after its 9 conditioning"):
        callback.score(run, module, {"video": truth, "key": ["a", "b"]})
    with pytest.raises(ValueError, match="fvd_frames=0 must be >= 1"):
        VideoMetricsReport(metrics=[], fvd_frames=0)


@pytest.mark.parametrize("uint8_frames", [False, True])  # True: the stage configs' (the clips it reads itself become floats too)
def test_fvd_logger_writes_mp4s_and_logs_a_video_table(shards, tmp_path, wandb_logger, uint8_frames):
    logger, logged = wandb_logger
    callback = FVDLogger(every_n_steps=1, num_clips=2, metrics=["fvd"], min_samples=2, **RANDOM_DETECTORS)
    data = video_data(shards, train_shards=shards, uint8_frames=uint8_frames)
    trainer(tmp_path, [callback], logger=logger, max_steps=1, limit_val_batches=0, log_every_n_steps=1).fit(video_model(), datamodule=data)
    videos = sorted((tmp_path / "media" / "generations").rglob("*.mp4"))
    assert len(videos) == 2 and all(path.stat().st_size > 0 for path in videos)
    tables = [entry["val/generations"] for entry in logged if "val/generations" in entry]
    assert len(tables) == 1 and len(tables[0].data) == 2
    assert all(isinstance(row[-1], wandb.Video) for row in tables[0].data)
    assert any("val/fvd" in entry for entry in logged)


def test_fvd_logger_without_wandb_writes_files_only(shards, tmp_path):
    data = video_data(shards, train_shards=shards)
    trainer(tmp_path, [FVDLogger(every_n_steps=1, num_clips=1)], max_steps=1, limit_val_batches=0).fit(video_model(), datamodule=data)
    assert len(list((tmp_path / "media" / "generations").rglob("*.mp4"))) == 1


def test_trajectory_plot_logger_writes_pngs_and_logs_images(shards, tmp_path, wandb_logger):
    logger, logged = wandb_logger
    callback = TrajectoryPlotLogger(num_samples=3)
    trainer(tmp_path, [callback], logger=logger).validate(BaselinePlanner(kind="constant_velocity"), datamodule=planning_data(shards), verbose=False)
    pngs = sorted((tmp_path / "media" / "trajectories").rglob("*.png"))
    assert len(pngs) == 3
    images = [entry["val/trajectories"] for entry in logged if "val/trajectories" in entry]
    assert len(images) == 1 and len(images[0]) == 3 and all(isinstance(image, wandb.Image) for image in images[0])
