"""`drivelaw data synth`: deterministic shards that pass inspect; the synthetic source of the DataModules."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from webdataset.tariterators import tarfile_samples

from drivelaw.commands.main import main
from drivelaw.data import PlanningDataModule, SyntheticData, VideoClipDataModule
from drivelaw.data.clip import parse_clip
from drivelaw.data.schema import SYNTHETIC_EGO, ego_shape_of
from drivelaw.data.synth.world import WorldParams
from drivelaw.data.synthetic import MANIFEST, SynthSpec, cache_lock, synthetic_shards, write_synthetic_shards
from drivelaw.errors import ConfigError

SMALL = dict(scenes=3, seed=7, split="train", frames=17, fps=8.0, width=64, height=32, scenes_per_shard=2)


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    first = write_synthetic_shards(SynthSpec(**SMALL), tmp_path / "a", progress=False)
    again = write_synthetic_shards(SynthSpec(**SMALL), tmp_path / "b", progress=False)
    other = write_synthetic_shards(SynthSpec(**{**SMALL, "seed": 8}), tmp_path / "c", progress=False)
    assert [p.name for p in first] == ["train-synthetic-000000.tar", "train-synthetic-000001.tar"]
    assert [p.read_bytes() for p in first] == [p.read_bytes() for p in again]
    assert first[0].read_bytes() != other[0].read_bytes()


def test_commands_in_the_json_match_the_ego_path(tmp_path):
    from drivelaw.data.ego import driving_commands

    shards = write_synthetic_shards(SynthSpec(**SMALL), tmp_path, progress=False)
    for sample in tarfile_samples([{"url": str(shards[0])}]):
        clip = parse_clip(sample)
        assert clip.meta["command"] == driving_commands(clip.ego, clip.timestamps_us).tolist()
        assert clip.agents is not None and clip.map["lane_centerlines"]
        assert clip.meta["ego_shape"] == SYNTHETIC_EGO.to_json() == {"length": 4.6, "width": 1.9, "pose_to_center": 0.0}


def test_the_synthetic_ego_box_is_the_car_the_world_drives():
    # Shards cached before json["ego_shape"] existed read SYNTHETIC_EGO by their source: it must stay
    # the world's ego car (a different car is a new world: WORLD_VERSION moves, the cache with it).
    params = WorldParams()
    assert (SYNTHETIC_EGO.length, SYNTHETIC_EGO.width, SYNTHETIC_EGO.pose_to_center) == (params.ego_length_m, params.ego_width_m, 0.0)
    assert ego_shape_of({"source": "synthetic"}) == SYNTHETIC_EGO


def test_cli_synth_then_inspect_and_preview(tmp_path, capsys):
    out = tmp_path / "synth"
    assert main(["data", "synth", "--out", str(out), "--scenes", "2", "--frames", "9", "--width", "64", "--height", "32",
                 "--split", "val", "--preview", str(tmp_path / "preview.png")]) == 0
    assert (tmp_path / "preview.png").stat().st_size > 0
    assert main(["data", "inspect", str(out)]) == 0
    assert "synthetic   val: 2 clips, 18 frames" in capsys.readouterr().out


def test_bad_synth_arguments_exit_with_a_message(tmp_path, capsys):
    assert main(["data", "synth", "--out", str(tmp_path), "--scenes", "0"]) == 2
    assert "scenes must be positive" in capsys.readouterr().err


def test_synthetic_source_generates_once_into_a_cache_keyed_by_parameters(tmp_path):
    spec = SynthSpec(**SMALL)
    shards = synthetic_shards(spec, tmp_path)
    stamp = Path(shards[0]).stat().st_mtime_ns
    assert synthetic_shards(spec, tmp_path) == shards  # reused, not regenerated
    assert Path(shards[0]).stat().st_mtime_ns == stamp
    assert synthetic_shards(SynthSpec(**{**SMALL, "width": 96}), tmp_path) != shards


def test_a_second_process_waits_for_the_one_rendering_and_reuses_its_shards(tmp_path):
    """Two jobs on one cache (sweep agents on a node): the second waits on the folder's lock
    instead of rendering into the same files, then reads what the first wrote."""
    import multiprocessing

    spec = SynthSpec(**SMALL)
    folder = tmp_path / "synthetic" / f"{spec.split}-{spec.digest()}"
    with cache_lock(folder):  # this test is the job that is rendering
        waiting = multiprocessing.get_context("spawn").Process(target=synthetic_shards, args=(spec, tmp_path))
        waiting.start()
        waiting.join(timeout=4)  # long enough to import and reach the lock
        assert waiting.is_alive() and not folder.exists()  # it waits, and writes nothing meanwhile
        shards = write_synthetic_shards(spec, folder, progress=False)
        stamp = shards[0].stat().st_mtime_ns
        (folder / MANIFEST).write_text(json.dumps({"shards": [p.name for p in shards]}))
    waiting.join(timeout=60)
    assert waiting.exitcode == 0 and shards[0].stat().st_mtime_ns == stamp  # reused, not rendered again


def test_video_datamodule_on_the_synthetic_source(tmp_path):
    dm = VideoClipDataModule(
        num_frames=9, width=64, height=32, history_frames=1, source="synthetic", cache_dir=str(tmp_path),
        synthetic=SyntheticData(train_scenes=2, val_scenes=1, frames=17, width=64, height=32, scenes_per_shard=1),
        batch_size=2, num_workers=0,
    )
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["video"].shape == (2, 3, 9, 32, 64)
    video = batch["video"].numpy()
    assert video[:, :, :, :8].mean() != video[:, :, :, -8:].mean()  # sky differs from road: not noise
    assert np.isfinite(video).all()


def test_a_planning_view_without_future_frames_draws_only_the_history(tmp_path):
    """draw_future_frames: false renders the frames up to the last anchor's history, pixel for pixel
    as a full render, and the planning examples are the same; views that read the rest refuse it."""
    spec = dict(train_scenes=2, val_scenes=1, frames=12, fps=2.0, width=64, height=32, scenes_per_shard=2)
    planning = dict(width=64, height=32, source="synthetic", cache_dir=str(tmp_path), batch_size=2, num_workers=0)
    full = PlanningDataModule(**planning, synthetic=SyntheticData(**spec))
    history = PlanningDataModule(**planning, synthetic=SyntheticData(**spec, draw_future_frames=False))
    assert history.drawn_frames == 4  # 4 history frames at 2 Hz end at the only anchor, frame 3
    (full_shard,), (history_shard,) = full.split_shards("train"), history.split_shards("train")
    assert full_shard != history_shard  # a cache folder of its own
    full_clip, history_clip = (parse_clip(next(tarfile_samples([{"url": shard}]))) for shard in (full_shard, history_shard))
    assert np.array_equal(full_clip.frames()[:4], history_clip.frames()[:4]) and history_clip.frames()[4:].max() == 0
    assert full_clip.frames()[4:].max() > 0 and np.array_equal(full_clip.ego, history_clip.ego)
    assert history_clip.meta["drawn_frames"] == 4 and "drawn_frames" not in full_clip.meta
    for module in (full, history):
        module.setup("fit")
    full_batch, history_batch = next(iter(full.train_dataloader())), next(iter(history.train_dataloader()))
    assert torch.equal(full_batch["history"], history_batch["history"])
    assert torch.equal(full_batch["trajectory"], history_batch["trajectory"])

    with pytest.raises(ConfigError, match="with_future_frames: true"):
        PlanningDataModule(**planning, with_future_frames=True, synthetic=SyntheticData(**spec, draw_future_frames=False))
    with pytest.raises(ConfigError, match="VideoClipDataModule reads every frame"):
        VideoClipDataModule(num_frames=9, width=64, height=32, history_frames=1, source="synthetic",
                            synthetic=SyntheticData(draw_future_frames=False))
    with pytest.raises(ValueError, match="drawn_frames=13 must be between 1 and frames=12"):
        SynthSpec(frames=12, drawn_frames=13)
