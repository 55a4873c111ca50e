"""Shard indexes: every writer records each shard's sample count and checksum, and a reader of a
damaged shard counts every sample it lost, once, so ``max_skip_fraction`` sees the real loss."""

import json
import shutil
import tarfile

import pytest

from drivelaw.commands.main import main
from drivelaw.data.clip import parse_clip
from drivelaw.data.collate import collate_clips
from drivelaw.data.pipeline import ClipStream, EpochLoader
from drivelaw.data.shard_index import SUFFIX, file_sha256, index_path, read_index, split_samples
from drivelaw.data.skips import TooManyBadSamples
from drivelaw.data.writer import ShardSink

from helpers import make_clip_sample

SHARDS, PER_SHARD = 10, 20


@pytest.fixture(scope="module")
def shard_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("shards")
    with ShardSink(folder, "train", "handmade", max_count=PER_SHARD) as sink:
        for index in range(SHARDS * PER_SHARD):
            sink.write(make_clip_sample(f"clip-{index:04d}", num_frames=9, width=32, height=16, with_agents=False))
    return folder


def copy_with_truncations(source, target, fraction_by_shard: dict[int, float], keep_index: bool = True) -> list:
    target.mkdir()
    shards = sorted(source.glob("*.tar"))
    for number, shard in enumerate(shards):
        data = shard.read_bytes()
        (target / shard.name).write_bytes(data[: int(len(data) * fraction_by_shard.get(number, 1.0))])
        if keep_index:
            shutil.copy(index_path(shard), index_path(target / shard.name))
    return sorted(target.glob("*.tar"))


def stream(folder, max_skip_fraction=1.0) -> ClipStream:
    return ClipStream(str(folder / "*.tar"), lambda sample, epoch: parse_clip(sample, with_scene=False), max_skip_fraction=max_skip_fraction)


def test_every_shard_is_written_with_its_count_and_checksum(shard_folder):
    shards = sorted(shard_folder.glob("*.tar"))
    assert len(shards) == SHARDS
    for shard in shards:
        record = read_index(shard)
        assert record["samples"] == PER_SHARD and record["sha256"] == file_sha256(shard)
    assert not list(shard_folder.glob("*.tmp*"))


def test_truncated_shards_count_every_sample_they_lost_and_stop_the_run(shard_folder, tmp_path):
    shards = copy_with_truncations(shard_folder, tmp_path / "cut", {3: 0.12, 7: 0.12})
    clips = stream(tmp_path / "cut")
    keys = [clip.key for clip in clips]
    assert len(keys) == len(set(keys))  # every good sample arrives once
    skips = clips.skips
    assert skips.seen == SHARDS * PER_SHARD  # the lost samples are counted, not forgotten
    assert skips.skipped == SHARDS * PER_SHARD - len(keys)
    assert 0.16 <= skips.fraction <= 0.2  # ~18 % of the data is gone, and the counter says so
    assert set(skips.per_shard) == {str(shards[3]), str(shards[7])}
    with pytest.raises(TooManyBadSamples, match=r"worst shard: .*train-handmade-00000[37]\.tar \(1[6-9] bad\)"):
        list(stream(tmp_path / "cut", max_skip_fraction=0.1))  # the default limit trips


def test_a_shard_without_an_index_still_reads_but_only_what_is_visible_is_counted(shard_folder, tmp_path):
    copy_with_truncations(shard_folder, tmp_path / "foreign", {3: 0.12}, keep_index=False)
    clips = stream(tmp_path / "foreign")
    good = sum(1 for _ in clips)
    lost = SHARDS * PER_SHARD - good
    assert lost > 10 and 1 <= clips.skips.skipped < lost  # the cut sample only: `drivelaw data index` fixes that


def test_a_shard_cut_between_its_samples_is_counted_against_its_index(shard_folder, tmp_path):
    # A copy cut exactly where a sample's first member begins reads cleanly, without the tar's
    # end-of-archive blocks: only its index says that samples are missing.
    folder = tmp_path / "short"
    folder.mkdir()
    shard = sorted(shard_folder.glob("*.tar"))[0]
    with tarfile.open(shard) as tar:
        members = tar.getmembers()
    keys = sorted({m.name.split(".")[0] for m in members})
    cut = min(m.offset for m in members if m.name.split(".")[0] == keys[PER_SHARD - 5])
    (folder / shard.name).write_bytes(shard.read_bytes()[:cut])
    shutil.copy(index_path(shard), index_path(folder / shard.name))
    clips = stream(folder)
    assert sum(1 for _ in clips) == PER_SHARD - 5
    assert clips.skips.skipped == 5 and clips.skips.reasons["shard ends early"] == 5


def test_a_shard_written_again_after_its_index_is_read_in_full_and_reindexed(shard_folder, tmp_path, caplog, capsys):
    # A whole tar (end-of-archive blocks and all) whose size is not its index's was written again,
    # e.g. re-converted with other settings; its stale index must neither lose samples nor invent skips.
    folder = tmp_path / "rewritten"
    folder.mkdir()
    with ShardSink(folder, "train", "handmade", max_count=PER_SHARD + 5) as sink:
        for index in range(PER_SHARD + 5):
            sink.write(make_clip_sample(f"clip-{index:04d}", num_frames=9, width=32, height=16, with_agents=False))
    written = sorted(folder.glob("*.tar"))[0]
    stale = read_index(sorted(shard_folder.glob("*.tar"))[0])  # the index of a 20-sample shard
    index_path(written).write_text(json.dumps(stale))
    with caplog.at_level("WARNING", logger="drivelaw.data"):
        assert read_index(written) is None
        assert split_samples([str(written)]) == (PER_SHARD + 5, 1)  # counted by reading it
    assert "written again after its index" in caplog.text and "drivelaw data index" in caplog.text
    clips = stream(folder)
    assert sum(1 for _ in clips) == PER_SHARD + 5 and clips.skips.skipped == 0
    assert main(["data", "index", str(folder)]) == 0  # the stale index is rewritten, without --overwrite
    assert "indexed 1 shard(s)" in capsys.readouterr().out
    assert read_index(written)["samples"] == PER_SHARD + 5


def test_data_index_writes_the_index_of_foreign_shards(shard_folder, tmp_path, capsys):
    copy_with_truncations(shard_folder, tmp_path / "foreign", {4: 0.5}, keep_index=False)
    assert not list((tmp_path / "foreign").glob(f"*{SUFFIX}"))
    assert main(["data", "index", str(tmp_path / "foreign")]) == 1  # one shard cannot be read to its end
    out = capsys.readouterr().out
    assert "indexed 9 shard(s)" in out and "not indexed" in out and "000004.tar" in out
    for shard in sorted((tmp_path / "foreign").glob("*.tar")):
        if not shard.name.endswith("000004.tar"):
            assert read_index(shard) == read_index(shard_folder / shard.name)


def test_inspect_names_a_shard_that_differs_from_its_index(shard_folder, tmp_path, capsys):
    shards = copy_with_truncations(shard_folder, tmp_path / "changed", {})
    data = bytearray(shards[2].read_bytes())
    data[-600] ^= 0xFF  # a flipped byte in the zero padding at the tar's end: every sample still reads
    shards[2].write_bytes(bytes(data))
    assert main(["data", "inspect", str(tmp_path / "changed")]) == 1
    out = capsys.readouterr().out
    assert "000002.tar" in out and "differs from its index" in out


def test_fewer_shards_than_readers_count_a_damaged_shard_once_over_all_readers(shard_folder, tmp_path):
    # Under a sample share every reader reads every shard; each counts only its own share of what a
    # damaged one lost, so the ranks' sum is the real loss.
    copy_with_truncations(shard_folder, tmp_path / "cut", {0: 0.5})
    folder = tmp_path / "two"
    folder.mkdir()
    for shard in sorted((tmp_path / "cut").glob("*.tar"))[:2]:
        shutil.copy(shard, folder / shard.name)
        shutil.copy(index_path(shard), index_path(folder / shard.name))
    yielded = seen = skipped = 0
    for rank in range(8):
        clips = stream(folder)
        clips.set_distributed(rank, 8)
        yielded += sum(1 for _ in clips)
        seen, skipped = seen + clips.skips.seen, skipped + clips.skips.skipped
    assert seen == 2 * PER_SHARD and skipped == 2 * PER_SHARD - yielded > 0


def test_a_resumed_pass_counts_what_the_whole_pass_counts(shard_folder, tmp_path):
    # One damaged shard and some samples the transform rejects: resuming late in the pass must give
    # the same totals, not judge the lost samples against the few read after the checkpoint.
    copy_with_truncations(shard_folder, tmp_path / "cut", {0: 0.5})

    def rejecting(sample, epoch):
        if sample["__key__"].endswith("7"):
            raise ValueError("rejected by the test")
        return {"key": sample["__key__"]}

    def loader(trained):
        clips = ClipStream(str(tmp_path / "cut" / "*.tar"), rejecting, max_skip_fraction=0.3)
        return EpochLoader(clips, batch_size=1, collate_fn=collate_clips, progress_source=lambda: trained[0])

    whole = loader([0])
    total = sum(1 for _ in whole)
    expected = whole.dataset.skips.summary()
    trained, count = total - 3, [0]
    interrupted = loader(count)
    batches = iter(interrupted)
    for _ in range(trained + 1):
        next(batches)
    count[0] = trained
    resumed = loader(count)
    resumed.load_state_dict(interrupted.state_dict())
    assert sum(1 for _ in resumed) == 3  # and no TooManyBadSamples
    found = resumed.dataset.skips.summary()
    assert (found["seen"], found["skipped"]) == (expected["seen"], expected["skipped"]) and found["seen"] == SHARDS * PER_SHARD
    # The rejections before the checkpoint are known by their count only, those after it by their reason.
    assert found["reasons"]["before resume"] + found["reasons"].get("ValueError", 0) == expected["reasons"]["ValueError"]
    assert found["reasons"]["unreadable tar"] == expected["reasons"]["unreadable tar"] > 0
