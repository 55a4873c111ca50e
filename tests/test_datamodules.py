import pytest
import torch

from drivelaw.data import PlanningDataModule, VideoClipDataModule

from helpers import write_clip_shards


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return write_clip_shards(tmp_path_factory.mktemp("dm"), shards=2, per_shard=3, num_frames=49, width=96, height=48)


def test_video_datamodule_yields_model_ready_batches(shards):
    dm = VideoClipDataModule(
        num_frames=17, width=64, height=32, history_frames=9, train_shards=shards, val_shards=shards[:1],
        batch_size=2, num_workers=0,
    )
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["video"].shape == (2, 3, 17, 32, 64) and batch["video"].dtype == torch.float32
    assert -1.0 <= batch["video"].min() and batch["video"].max() <= 1.0
    assert batch["ego"].shape == (2, 17, 8)
    assert len(batch["prompt"]) == 2 and "Technical" in batch["prompt"][0]
    assert len(batch["key"]) == 2
    val = [k for b in dm.val_dataloader() for k in b["key"]]
    assert val == sorted(val) and len(val) == 3


def test_video_datamodule_resamples_to_the_target_rate(shards):
    dm = VideoClipDataModule(num_frames=9, width=64, height=32, fps=4.0, history_frames=4, val_shards=shards, num_workers=0)
    dm.setup("validate")
    batch = next(iter(dm.val_dataloader()))
    # 8 Hz clips at 4 Hz: every second frame, so the ego moves 2 m per sample at 8 m/s
    step = (batch["ego"][0, 1, :2] - batch["ego"][0, 0, :2]).norm()
    assert abs(step.item() - 2.0) < 1e-3


def test_train_crops_are_random_per_epoch_val_crops_fixed(shards):
    dm = VideoClipDataModule(num_frames=9, width=64, height=32, history_frames=4, train_shards=shards, num_workers=0)
    view = dm.make_view("train")
    import numpy as np

    times = np.arange(49) * 125_000
    starts = {int(view.frame_indices(times, "k", epoch)[0]) for epoch in range(10)}
    assert len(starts) > 1
    assert int(dm.make_view("val").frame_indices(times, "k", 3)[0]) == 0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_frames": 24}, "8k\\+1.*use 17 or 25"),
        ({"width": 740}, "width=740.*use 736"),
        ({"height": 100}, "height=100.*use 96"),
        ({"memory_cache_gb": -1.0}, "memory_cache_gb=-1.0 must be >= 0"),
    ],
)
def test_bad_video_sizes_are_refused_with_the_fix(kwargs, message):
    with pytest.raises(ValueError, match=message):
        VideoClipDataModule(**{"num_frames": 17, "width": 64, "height": 32, "train_shards": ["x"], **kwargs})


def test_missing_shards_fail_at_setup_with_the_pattern(tmp_path):
    dm = VideoClipDataModule(num_frames=9, width=64, height=32, history_frames=4, train_shards=[str(tmp_path / "none-*.tar")])
    with pytest.raises(FileNotFoundError, match="none-"):
        dm.setup("fit")


def test_planning_datamodule_batches(shards):
    dm = PlanningDataModule(width=64, height=32, train_shards=shards, batch_size=3, num_workers=0)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["history"].shape == (3, 3, 4, 32, 64)
    assert batch["trajectory"].shape == (3, 8, 3)
    assert batch["ego_status"].shape == (3, 8) and batch["command"].shape == (3, 4)
    assert batch["agents"].shape[:2] == (3, 9)
    assert len(batch["map"]) == 3


def test_uint8_frames_travel_small_and_become_the_same_floats_after_transfer(shards):
    kwargs = dict(num_frames=9, width=64, height=32, history_frames=4, val_shards=shards[:1], num_workers=0, batch_size=2)
    floats = VideoClipDataModule(**kwargs)
    small = VideoClipDataModule(uint8_frames=True, **kwargs)
    for dm in (floats, small):
        dm.setup("validate")
    reference = next(iter(floats.val_dataloader()))["video"]
    raw = next(iter(small.val_dataloader()))
    assert raw["video"].dtype == torch.uint8
    assert torch.equal(small.on_after_batch_transfer(raw, 0)["video"], reference)


def test_synthetic_test_split_has_scenes_of_its_own(tmp_path):
    from drivelaw.data import SyntheticData

    synthetic = SyntheticData(train_scenes=2, val_scenes=2, test_scenes=3, frames=49, width=64, height=32, scenes_per_shard=2)
    dm = PlanningDataModule(width=64, height=32, source="synthetic", synthetic=synthetic, cache_dir=str(tmp_path),
                            batch_size=2, num_workers=0)  # fmt: skip
    dm.setup("validate")
    dm.setup("test")
    val = {k for b in dm.val_dataloader() for k in b["key"]}
    test = {k for b in dm.test_dataloader() for k in b["key"]}
    assert len(test) == 3 and not val & test
    assert all(key.startswith("test-") for key in test)


def test_synthetic_source_says_it_ignores_given_shards(tmp_path, caplog, shards):
    VideoClipDataModule(num_frames=17, width=64, height=32, source="synthetic", train_shards=shards, cache_dir=str(tmp_path))
    assert "source: synthetic generates its own shards and ignores train_shards" in caplog.text


def test_trajectory_statistics_read_no_frames(shards, monkeypatch):
    dm = PlanningDataModule(width=64, height=32, train_shards=shards, batch_size=2, num_workers=0, shuffle_buffer=1)
    dm.setup("fit")
    batches = list(dm.train_dataloader())
    expected = {key: trajectory for batch in batches for key, trajectory in zip(batch["key"], batch["trajectory"])}
    expected_ego = [status for batch in batches for status in batch["ego_status"]]

    import drivelaw.data.clip as clip_module

    def no_decoding(*args, **kwargs):
        raise AssertionError("fit_trajectories decoded a frame")

    monkeypatch.setattr(clip_module, "decode_mp4", no_decoding)
    fitted = dm.fit_trajectories(4)
    trajectories = fitted["trajectory"]
    assert trajectories.shape == (4, 8, 3) and fitted["ego_status"].shape == (4, 8)
    assert any(torch.equal(trajectories[0], value) for value in expected.values())  # the training view's anchors
    assert any(torch.equal(fitted["ego_status"][0], value) for value in expected_ego)


def test_evaluation_at_every_keyframe_anchor_yields_one_example_per_anchor(shards):
    """nuScenes-style open loop (configs/nuscenes_eval.yaml): every anchor on the 2 Hz grid with 1.5 s
    of history and 3 s of future is its own example, keyed by its anchor; training still draws one."""
    settings = {"width": 64, "height": 32, "future_poses": 6, "batch_size": 4, "num_workers": 0, "eval_anchors": "all",
                "anchor_rate_hz": 2.0, "prompt_future_s": 4.0}  # fmt: skip
    dm = PlanningDataModule(train_shards=shards, test_shards=shards[:1], **settings)
    dm.setup("test")
    batches = list(dm.test_dataloader())
    keys = [key for batch in batches for key in batch["key"]]
    # 49 frames at 8 Hz (6 s): anchors at 1.5, 2.0, 2.5, 3.0 s, frames 12, 16, 20, 24, of each of the 3 clips
    assert keys == [f"clip-00-{clip:03d}-a{anchor}" for clip in range(3) for anchor in (12, 16, 20, 24)]
    assert all(batch["trajectory"].shape[1:] == (6, 3) for batch in batches)
    first = batches[0]["trajectory"]  # straight at 8 m/s: 4 m per pose whatever the anchor
    torch.testing.assert_close(first[:, :, 0], torch.arange(1, 7.0).expand(4, 6) * 4.0, atol=1e-3, rtol=0)
    assert all("next 4.0 seconds" in prompt for prompt in batches[0]["prompt"])  # the training horizon's prompt
    dm.setup("fit")
    assert sum(len(batch["key"]) for batch in dm.train_dataloader()) == 6  # one random anchor per clip
    one = PlanningDataModule(test_shards=shards[:1], **{**settings, "eval_anchors": "first"})
    one.setup("test")
    assert [key for batch in one.test_dataloader() for key in batch["key"]] == [f"clip-00-{clip:03d}" for clip in range(3)]


def test_evaluation_at_every_anchor_on_several_ranks_reads_each_rank_once_and_evens_the_steps(shards):
    from types import SimpleNamespace

    dm = PlanningDataModule(width=64, height=32, future_poses=6, eval_anchors="all", train_shards=shards, test_shards=shards,
                            batch_size=1, num_workers=0)  # fmt: skip
    dm.trainer = SimpleNamespace(global_rank=0, world_size=2)
    dm.setup("test")  # every anchor once: each reader reads its clips once, the loader evens the ranks
    stream = dm.datasets["test"]
    assert stream.expand_examples and stream.uneven_ranks and stream.batches_per_rank is None
    assert dm.test_dataloader()._any_rank is not None
    dm.setup("fit")
    assert not dm.datasets["train"].uneven_ranks and dm.datasets["train"].batches_per_rank is not None  # training: equal batches


def test_agent_categories_keep_vehicles_and_humans_valid_only():
    """configs/nuscenes_eval.yaml: ST-P3 / UniAD / VAD rasterise vehicle.* and human.* boxes for
    collision; a barrier (or cone, debris, animal) is marked invalid, its row otherwise kept."""
    from types import SimpleNamespace

    import numpy as np

    from drivelaw.data.planning_view import PlanningView
    from drivelaw.data.schema import AGENT, SchemaError

    agents = np.zeros((3, 4, 8), np.float32)
    agents[..., AGENT["valid"]] = 1.0
    agents[..., AGENT["x"]] = np.arange(4.0)
    names = ["vehicle.car", "movable_object.barrier", "human.pedestrian.adult", "animal"]
    clip = SimpleNamespace(key="nuscenes-scene-0001", agents=agents, meta={"agent_categories": names})
    frames, anchor = np.array([0, 1, 2]), np.zeros(3)
    kept = PlanningView._agents(clip, frames, anchor, ("vehicle.", "human."))
    assert kept[..., AGENT["valid"]].tolist() == [[1.0, 0.0, 1.0, 0.0]] * 3
    np.testing.assert_array_equal(kept[..., AGENT["x"]], agents[..., AGENT["x"]])
    assert PlanningView._agents(clip, frames, anchor)[..., AGENT["valid"]].all()  # null: every agent
    with pytest.raises(SchemaError, match="nuscenes-scene-0001: agent_categories=.*agent_categories: null"):
        PlanningView._agents(SimpleNamespace(key=clip.key, agents=agents, meta={}), frames, anchor, ("vehicle.",))
