"""Bad input is skipped, counted and logged; too much of it stops the run naming the worst shard."""

import logging

import numpy as np
import pytest

from drivelaw.data.pipeline import ClipStream, expand_shards
from drivelaw.data.schema import encode_npy
from drivelaw.data.skips import TooManyBadSamples
from drivelaw.data.video_view import VideoView

from helpers import make_clip_sample, raw_tar_bytes, write_clip_shards, write_shard

VIEW = VideoView(num_frames=9, width=64, height=32, history_frames=4, train=False)


def good(i):
    return make_clip_sample(f"good-{i:03d}", num_frames=17, seed=i)


def corrupt_mp4(sample):
    sample["mp4"] = sample["mp4"][: len(sample["mp4"]) // 3]
    return sample


def missing_key(sample):
    del sample["ego.npy"]
    return sample


def wrong_ego_shape(sample):
    sample["ego.npy"] = encode_npy(np.zeros((17, 5), np.float32))
    return sample


@pytest.mark.parametrize(
    "damage, reason",
    [(corrupt_mp4, "VideoDecodeError"), (missing_key, "ego.npy"), (wrong_ego_shape, "ego.npy")],
)
def test_bad_sample_is_skipped_counted_and_logged(tmp_path, caplog, damage, reason):
    samples = [good(i) for i in range(5)]
    samples[2] = damage(make_clip_sample("bad-000", num_frames=17))
    shard = write_shard(tmp_path / "train-x-000000.tar", samples)
    stream = ClipStream([str(shard)], VIEW, max_skip_fraction=0.5)
    with caplog.at_level(logging.WARNING, logger="drivelaw.data"):
        keys = [item["key"] for item in stream]
    assert keys == ["good-000", "good-001", "good-003", "good-004"]
    assert stream.skips.skipped == 1 and stream.skips.seen == 5
    assert stream.skips.per_shard == {str(shard): 1}
    (line,) = [r.getMessage() for r in caplog.records if "skipped sample" in r.getMessage()]
    assert str(shard) in line and "bad-000" in line and reason in line


def test_truncated_tar_keeps_the_samples_before_the_cut(tmp_path):
    shard = write_shard(tmp_path / "train-x-000000.tar", [good(i) for i in range(4)])
    data = shard.read_bytes()
    shard.write_bytes(data[: int(len(data) * 0.7)])
    stream = ClipStream([str(shard)], VIEW, max_skip_fraction=0.9)
    keys = [item["key"] for item in stream]
    assert 1 <= len(keys) < 4 and keys == [f"good-{i:03d}" for i in range(len(keys))]
    assert stream.skips.skipped >= 1


def test_a_memory_cache_replays_a_truncated_tar_with_its_failure(tmp_path):
    shard = write_shard(tmp_path / "train-x-000000.tar", [good(i) for i in range(4)])
    shard.write_bytes(shard.read_bytes()[: int(shard.stat().st_size * 0.7)])
    stream = ClipStream([str(shard)], VIEW, max_skip_fraction=0.9, memory_cache_bytes=2**30)
    first = [item["key"] for item in stream]
    skipped = stream.skips.skipped
    assert str(shard) in stream.memo.shards  # read to its end, the cut included
    assert [item["key"] for item in stream] == first and stream.skips.skipped == skipped >= 1


def test_garbage_tar_is_skipped_and_the_next_shard_still_read(tmp_path):
    garbage = tmp_path / "train-x-000000.tar"
    garbage.write_bytes(b"this is not a tar file at all" * 100)
    fine = write_shard(tmp_path / "train-x-000001.tar", [good(i) for i in range(3)])
    stream = ClipStream([str(garbage), str(fine)], VIEW, max_skip_fraction=0.5)
    assert len(list(stream)) == 3
    assert stream.skips.per_shard[str(garbage)] == 1
    assert "unreadable tar" in "".join(stream.skips.reasons)


def test_sample_without_json_is_skipped(tmp_path):
    shard = tmp_path / "train-x-000000.tar"
    shard.write_bytes(raw_tar_bytes({"lonely.mp4": b"\x00" * 10}))
    stream = ClipStream([str(shard)], VIEW, max_skip_fraction=1.0)
    assert list(stream) == [] and stream.skips.skipped == 1


def test_too_many_bad_samples_stop_the_run_naming_the_worst_shard(tmp_path):
    fine = write_shard(tmp_path / "train-x-000000.tar", [good(i) for i in range(3)])
    bad = write_shard(tmp_path / "train-x-000001.tar", [corrupt_mp4(good(10 + i)) for i in range(3)])
    stream = ClipStream([str(fine), str(bad)], VIEW, max_skip_fraction=0.2)
    with pytest.raises(TooManyBadSamples, match="train-x-000001.tar") as error:
        list(stream)
    assert "max_skip_fraction=0.2" in str(error.value)


def test_missing_shard_pattern_fails_at_start_up_with_the_pattern(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing-here-"):
        expand_shards([str(tmp_path / "nothing-here-{000000..000003}.tar")])
    with pytest.raises(FileNotFoundError, match="no shard pattern"):
        expand_shards([])


def test_patterns_expand_braces_globs_and_folders(tmp_path):
    paths = write_clip_shards(tmp_path, shards=3, per_shard=1, num_frames=9)
    assert expand_shards(str(tmp_path / "train-handmade-{000000..000002}.tar")) == paths
    assert expand_shards(str(tmp_path / "*.tar")) == paths
    assert expand_shards(str(tmp_path)) == paths


def missing_mp4(sample):
    del sample["mp4"]
    return sample


def workers_stream(tmp_path, bad_per_shard: dict[int, int], max_skip_fraction: float) -> tuple[ClipStream, list]:
    """Four shards of 10 small samples, ``bad_per_shard[i]`` of shard ``i`` without their mp4;
    with 2 DataLoader workers, worker 0 reads shards 0 and 2, worker 1 shards 1 and 3."""
    from drivelaw.data.pipeline import EpochLoader

    shards = []
    for number in range(4):
        samples = [make_clip_sample(f"s{number}-{i:02d}", num_frames=9, width=32, height=16, with_agents=False) for i in range(10)]
        samples = [missing_mp4(s) if i < bad_per_shard.get(number, 0) else s for i, s in enumerate(samples)]
        shards.append(str(write_shard(tmp_path / f"train-x-{number:06d}.tar", samples)))
    view = VideoView(num_frames=9, width=32, height=32, history_frames=4, train=False)
    stream = ClipStream(shards, view, max_skip_fraction=max_skip_fraction, min_samples_before_check=10**6)
    return stream, EpochLoader(stream, batch_size=None, num_workers=2)


def test_workers_share_one_ledger_so_the_fraction_is_the_whole_ranks(tmp_path):
    # Worker 0 alone sees 5 bad of 20 (25 %); the rank sees 5 of 40 (12.5 %), under the limit.
    stream, loader = workers_stream(tmp_path, {0: 5}, max_skip_fraction=0.15)
    keys = [item["key"] for item in loader]
    assert len(keys) == 35 and stream.skips.seen == 40 and stream.skips.skipped == 5
    assert stream.skips.per_shard == {stream.urls[0]: 5} and stream.skips.reasons == {"SchemaError": 5}


def test_with_two_workers_the_error_names_the_truly_worst_shard(tmp_path):
    # Shard 0 (worker 0) has 3 bad, shard 3 (worker 1) has 6: the rank's worst is shard 3.
    stream, loader = workers_stream(tmp_path, {0: 3, 3: 6}, max_skip_fraction=0.1)
    with pytest.raises(TooManyBadSamples, match=r"9 of 40 samples.*worst shard: .*train-x-000003.tar \(6 bad\)"):
        list(loader)
    (tmp_path / "again").mkdir()
    stream, loader = workers_stream(tmp_path / "again", {0: 3, 3: 6}, max_skip_fraction=0.5)
    for _ in range(2):  # each pass counts afresh
        assert len(list(loader)) == 31 and stream.skips.skipped == 9


def test_on_several_ranks_a_rank_warns_and_skip_report_stops_them_all_at_the_same_batch(tmp_path, caplog):
    """A rank that raised alone would leave the others waiting in their next collective: with
    ``SkipReport`` on several ranks the streams only warn, and the callback decides on the sum."""
    from types import SimpleNamespace

    from drivelaw.callbacks import SkipReport

    stream, loader = workers_stream(tmp_path, {0: 5}, max_skip_fraction=0.1)
    trainer = SimpleNamespace(world_size=2, datamodule=SimpleNamespace(datasets={"train": stream}), log_dir=str(tmp_path),
                              default_root_dir=str(tmp_path), is_global_zero=True, logger=None, current_epoch=0,
                              global_step=3, strategy=SimpleNamespace(root_device="cpu", reduce=lambda t, reduce_op: 2 * t))  # fmt: skip
    report = SkipReport(check_every_n_batches=2)
    report.setup(trainer, None, "fit")
    assert stream.skips.collective
    with caplog.at_level("WARNING", logger="drivelaw.data"):
        keys = [item["key"] for item in loader]  # 5 bad of 40 on this rank: over the limit, no error
    assert len(keys) == 35 and "on this rank were bad" in caplog.text
    report.on_train_batch_end(trainer, None, None, None, 0)  # not a judging batch
    with pytest.raises(TooManyBadSamples, match=r"10 of 80 samples on all ranks"):  # the reduce doubles the counts
        report.on_train_batch_end(trainer, None, None, None, 1)
    assert report.state_dict()["records"][0]["skipped"] == 10  # kept in the checkpoint for a resumed run
    resumed = SkipReport()
    resumed.load_state_dict(report.state_dict())
    assert resumed.records == report.records
