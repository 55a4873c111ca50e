"""The video evaluation's clip sampler: its rules, and enough FVD clips on nuScenes val with the
default configs (synthetic scene lengths, the sampler settings read from the YAML files)."""

import json
import math
from importlib import resources
from pathlib import Path

import pytest

from drivelaw.callbacks import VideoMetricsReport
from drivelaw.commands.lightning import DriveLawCLI
from drivelaw.data.convert.nuscenes import NuScenesConverter
from drivelaw.metrics.eval_sampler import describe, evaluation_windows
from drivelaw.metrics.fid import FID_FEATURES
from drivelaw.metrics.fvd_detectors import I3D_FEATURES

CONFIGS = Path(__file__).parents[1] / "configs"


class ParseOnly(DriveLawCLI):
    def instantiate_classes(self) -> None:  # parse and type-check, build nothing
        pass


def parse(*files):
    return ParseOnly(args=[arg for f in files for arg in ("--config", str(f))], run=False).config


def video_report_configs() -> list[tuple[Path, ...]]:
    """The stage configs with a VideoMetricsReport, alone and under each ablation that changes
    their callbacks (the report must come through it)."""
    stages = [p for p in sorted(CONFIGS.glob("stage*.yaml")) if "VideoMetricsReport" in p.read_text()]
    runs = [(stage,) for stage in stages]
    for ablation in sorted((CONFIGS / "ablations").glob("*.yaml")):
        if "callbacks" in ablation.read_text():
            overlays = ablation.read_text().splitlines()[0].split(":", 1)[1].split()
            runs += [(CONFIGS / f"{stage}.yaml", ablation) for stage in overlays]
    return runs


def nuscenes_val_index(scene_s: float, source_fps: float) -> list[tuple[str, int, float]]:
    """150 val scenes (nuscenes-devkit's val list) of ``scene_s`` seconds at ``source_fps``, as the
    converter resamples them (a frame every ``1 / fps`` from the first: ``floor(span * fps) + 1``)."""
    splits = json.loads(resources.files("drivelaw.data.convert").joinpath("nuscenes_splits.json").read_text())
    frames = math.floor(scene_s * source_fps + 1e-6) + 1
    return [(f"nuscenes-{name}", frames, source_fps) for name in splits["val"]]


def test_the_configs_that_report_video_metrics_are_found():
    names = {tuple(p.name for p in run) for run in video_report_configs()}
    assert {("stage1.yaml",), ("stage2.yaml",), ("stage1.yaml", "reinjection_off.yaml")} <= names


@pytest.mark.parametrize("files", video_report_configs(), ids=lambda run: "+".join(p.stem for p in run))
@pytest.mark.parametrize("source_fps", [NuScenesConverter.default_fps, 12.0], ids=["8Hz", "12Hz"])
@pytest.mark.parametrize("scene_s", [19.0, 19.5, 20.0])
def test_default_configs_sample_enough_clips_for_fvd_on_nuscenes_val(files, source_fps, scene_s):
    """nuScenes scenes are ~20 s (40 keyframes at 2 Hz span 19.5 s; the shortest about 19 s),
    converted at 8 Hz by default or at the camera's 12 Hz with ``--fps 12``."""
    config = parse(*files)
    (report,) = [c for c in config["trainer"]["callbacks"] if c["class_path"].endswith("VideoMetricsReport")]
    settings = report["init_args"].as_dict()
    assert settings["min_samples"] is None, "the default configs use the real minimum (feature dims + 1)"
    callback = VideoMetricsReport(**settings)
    data, history = config["data"]["init_args"], config["model"]["init_args"]["history_frames"]
    index = nuscenes_val_index(scene_s, source_fps)
    assert len(index) == 150
    windows = callback.windows(index, data["num_frames"], data["fps"])
    text = describe(callback.sampler, windows, data["num_frames"], data["fps"], callback.per_scene, clip_index=index)
    assert len(windows) >= I3D_FEATURES + 1, f"{'+'.join(p.name for p in files)}: {text}"
    assert len(windows) * (data["num_frames"] - history) >= FID_FEATURES + 1, text
    assert len(set(windows)) == len(windows)


def test_the_stage_defaults_give_450_clips_and_say_where_windows_overlap():
    index = nuscenes_val_index(19.5, 8.0)  # 157 frames a scene
    stage2 = evaluation_windows(index, "spread", 25, 8.0, per_scene=3)
    assert len(stage2) == 450 and {start for _, start in stage2} == {0, 25, 50}
    assert stage2 == evaluation_windows(index, "epona", 25, 8.0, per_scene=3)
    assert "no window overlaps another" in describe("spread", stage2, 25, 8.0, 3, clip_index=index)
    # 15 s windows: one fits a scene without overlap (epona), three 2.25 s apart with it (spread)
    assert len(evaluation_windows(index, "epona", 121, 8.0)) == len(evaluation_windows(index, "vista", 121, 8.0)) == 150
    stage1 = evaluation_windows(index, "spread", 121, 8.0, per_scene=3)
    assert len(stage1) == 450 and {start for _, start in stage1} == {0, 18, 36}
    text = describe("spread", stage1, 121, 8.0, 3, clip_index=index)
    assert "sampler spread: 3 windows per val scene" in text and "n = 450 windows from 150 scenes" in text
    assert "windows overlap in 150 scenes (starts 2.25 s apart; a window spans 15 s)" in text


def test_spread_windows_follow_the_documented_rule():
    index = [("long", 100, 8.0), ("short", 20, 8.0), ("one", 17, 8.0), ("too_short", 10, 8.0), ("slow", 100, 2.0)]
    windows = evaluation_windows(index, "spread", 17, 8.0, per_scene=3)
    # long: room 83 >= 2 strides of 17: epona's starts; short: room 3, starts 1 frame apart; one: room 0
    assert windows == [("long", 0), ("long", 17), ("long", 34), ("short", 0), ("short", 1), ("short", 2), ("one", 0)]
    assert evaluation_windows(index, "spread", 17, 8.0, per_scene=1) == [("long", 0), ("short", 0), ("one", 0)]
    assert "2 of 5 scenes too short or too slow" in describe("spread", windows, 17, 8.0, 3, clip_index=index)
    with pytest.raises(ValueError, match="per_scene"):
        evaluation_windows(index, "spread", 17, 8.0)
    with pytest.raises(ValueError, match="per_scene"):
        VideoMetricsReport(sampler="spread", per_scene=None)
