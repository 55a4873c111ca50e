"""Shard indexes: every writer records each shard's sample count and checksum, and a reader of a
damaged shard counts every sample it lost, once, so ``max_skip_fraction`` sees the real loss."""

import json
import shutil

import pytest

from drivelaw.commands.main import main
from drivelaw.data.clip import parse_clip
from drivelaw.data.pipeline import ClipStream
from drivelaw.data.shard_index import SUFFIX, file_sha256, index_path, read_index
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


def test_a_shard_that_ends_early_against_its_index_is_counted(shard_folder, tmp_path):
    folder = tmp_path / "short"
    folder.mkdir()
    shard = sorted(shard_folder.glob("*.tar"))[0]
    with ShardSink(folder, "train", "handmade", max_count=PER_SHARD) as sink:
        for index in range(PER_SHARD - 5):
            sink.write(make_clip_sample(f"clip-{index:04d}", num_frames=9, width=32, height=16, with_agents=False))
    written = sorted(folder.glob("*.tar"))[0]
    record = json.loads(index_path(shard).read_text())
    index_path(written).write_text(json.dumps({**record, "samples": PER_SHARD}))  # the index of the full shard
    clips = stream(folder)
    assert sum(1 for _ in clips) == PER_SHARD - 5
    assert clips.skips.skipped == 5 and clips.skips.reasons["shard ends early"] == 5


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
