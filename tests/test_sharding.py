"""Shards split across ranks and workers give disjoint samples; shuffling is a function of (seed, epoch)."""

import pytest
from torch.utils.data import DataLoader

from drivelaw.data.collate import collate_clips
from drivelaw.data.pipeline import ClipStream, EpochLoader

from helpers import write_clip_shards


def key_only(sample, epoch):
    return {"key": sample["__key__"]}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return write_clip_shards(tmp_path_factory.mktemp("shards"), shards=8, per_shard=3, num_frames=9)


def keys_of(stream, workers):
    loader = DataLoader(stream, batch_size=None, num_workers=workers)
    return [item["key"] for item in loader]


def test_two_ranks_times_two_workers_read_disjoint_samples_covering_all(shards):
    seen = []
    for rank in range(2):
        stream = ClipStream(shards, key_only, shuffle=True, seed=3)
        stream.set_distributed(rank, 2)
        stream.set_epoch(1)
        seen.append(keys_of(stream, workers=2))
    assert all(len(keys) == 12 for keys in seen)
    assert not set(seen[0]) & set(seen[1])
    assert len(set(seen[0]) | set(seen[1])) == 24


def test_shuffle_is_deterministic_per_seed_and_epoch_and_changes_across_epochs(shards):
    def order(seed, epoch):
        stream = ClipStream(shards, key_only, shuffle=True, shuffle_buffer=8, seed=seed)
        stream.set_epoch(epoch)
        return keys_of(stream, workers=0)

    assert order(0, 0) == order(0, 0)
    assert order(0, 0) != order(0, 1)
    assert order(0, 0) != order(1, 0)
    assert sorted(order(0, 0)) == sorted(order(0, 1))


def test_epoch_loader_passes_the_epoch_to_the_stream(shards):
    stream = ClipStream(shards, key_only, shuffle=True, seed=0)
    epochs = iter([5, 6])
    loader = EpochLoader(stream, batch_size=4, collate_fn=collate_clips, epoch_source=lambda: next(epochs))
    first = [k for batch in loader for k in batch["key"]]
    assert stream.epoch == 5
    second = [k for batch in loader for k in batch["key"]]
    assert stream.epoch == 6 and first != second


def test_rank_outside_world_is_refused(shards):
    with pytest.raises(ValueError, match="rank 2"):
        ClipStream(shards, key_only).set_distributed(2, 2)


def test_persistent_workers_see_each_new_epoch(shards):
    # (The shared epoch also reaches spawned workers; that variant takes ~30 s here, so it is not run.)
    def epoch_keys(persistent: bool, epochs: list[int]) -> list[list[str]]:
        stream = ClipStream(shards, key_only, shuffle=True, shuffle_buffer=4, seed=0)
        source = iter(epochs)
        loader = EpochLoader(
            stream, batch_size=4, num_workers=2, collate_fn=collate_clips, epoch_source=lambda: next(source),
            persistent_workers=persistent,
        )  # fmt: skip
        return [[k for batch in loader for k in batch["key"]] for _ in epochs]

    persistent = epoch_keys(True, [0, 1, 2])
    assert persistent == epoch_keys(False, [0, 1, 2])  # the same order as workers started per epoch
    assert persistent[0] != persistent[1] != persistent[2]
