"""Fault injection: each kind of damage, in both DataModules, with 0 and 2 DataLoader workers.

Four indexed shards of 6 clips; shard 3 is damaged. Every good clip must arrive exactly once,
every bad one must be counted once with its reason, and the whole rank's fraction must trip
``max_skip_fraction`` when it is over it.
"""

import json

import numpy as np
import pytest

from drivelaw.data import PlanningDataModule, VideoClipDataModule
from drivelaw.data.schema import decode_json, decode_npy, encode_json, encode_npy
from drivelaw.data.skips import TooManyBadSamples
from drivelaw.data.writer import ShardSink

from helpers import make_clip_sample

PER_SHARD, DAMAGED = 6, 2  # shard 3's clip 2 is the damaged one (sample-level kinds)


def _meta(sample, change):
    meta = decode_json(sample["json"])
    change(meta)
    sample["json"] = encode_json(meta)
    return sample


def _array(sample, key, change):
    array = decode_npy(sample[key])
    change(array)
    sample[key] = encode_npy(array)
    return sample


SAMPLE_DAMAGE = {
    "bad mp4": (lambda s: {**s, "mp4": s["mp4"][: len(s["mp4"]) // 3]}, "VideoDecodeError"),
    "missing key": (lambda s: {k: v for k, v in s.items() if k != "ego.npy"}, "SchemaError"),
    "wrong shape": (lambda s: {**s, "ego.npy": encode_npy(np.zeros((49, 5), np.float32))}, "SchemaError"),
    "wrong schema": (lambda s: _meta(s, lambda m: m.update(schema="other/2")), "SchemaError"),
    "NaN in ego": (lambda s: _array(s, "ego.npy", lambda a: a.__setitem__((3, 0), np.nan)), "SchemaError"),
    "NaN in agents": (lambda s: _array(s, "agents.npy", lambda a: a.__setitem__((3, 0, 1), np.nan)), "SchemaError"),
    "reversed timestamps": (lambda s: _meta(s, lambda m: m.update(timestamps_us=m["timestamps_us"][::-1])), "SchemaError"),
    "frame-count mismatch": (lambda s: claim_57_frames(s), "VideoDecodeError"),
}


def claim_57_frames(sample):
    """A json (with ego and agents to match) claiming 57 frames for a 49-frame mp4."""
    sample = _meta(sample, lambda m: m.update(
        num_frames=57, timestamps_us=[i * 125000 for i in range(57)], command=m["command"] + m["command"][:8]))
    for key in ("ego.npy", "agents.npy"):
        array = decode_npy(sample[key])
        sample[key] = encode_npy(np.concatenate([array, array[-8:]]))
    return sample
SHARD_DAMAGE = {
    "truncated tar": lambda data: data[: len(data) // 2],
    "garbage tar": lambda data: bytes(np.random.default_rng(0).integers(0, 256, len(data), dtype=np.uint8)),
}


def write_damaged_shards(folder, kind) -> set[str]:
    """The four shards; returns the keys of the clips that are intact (for shard damage: before reading)."""
    keys = set()
    with ShardSink(folder, "train", "handmade", max_count=PER_SHARD) as sink:
        for shard in range(4):
            for i in range(PER_SHARD):
                sample = make_clip_sample(f"c{shard}-{i}", num_frames=49, width=64, height=32, seed=shard * 10 + i)
                if shard == 3 and i == DAMAGED and kind in SAMPLE_DAMAGE:
                    sample = SAMPLE_DAMAGE[kind][0](sample)
                else:
                    keys.add(sample["__key__"])
                sink.write(sample)
    if kind in SHARD_DAMAGE:
        path = folder / "train-handmade-000003.tar"
        path.write_bytes(SHARD_DAMAGE[kind](path.read_bytes()))
    return keys


def datamodule(kind: str, folder, workers: int, max_skip_fraction: float):
    shards = [str(folder / "*.tar")]
    common = dict(train_shards=shards, batch_size=2, num_workers=workers, max_skip_fraction=max_skip_fraction, shuffle_buffer=4)
    if kind == "video":
        return VideoClipDataModule(num_frames=17, width=64, height=32, history_frames=9, **common)
    return PlanningDataModule(width=64, height=32, **common)


@pytest.mark.parametrize("workers", [0, 2])
@pytest.mark.parametrize("module", ["video", "planning"])
@pytest.mark.parametrize("damage", [*SAMPLE_DAMAGE, *SHARD_DAMAGE])
def test_every_good_clip_arrives_once_and_every_bad_one_is_counted_once(tmp_path, damage, module, workers):
    if damage == "NaN in agents" and module == "video":
        pytest.skip("the video view never reads agents.npy or map.json (data inspect and the planning view do)")
    intact = write_damaged_shards(tmp_path, damage)
    dm = datamodule(module, tmp_path, workers, max_skip_fraction=0.5)
    dm.setup("fit")
    keys = [key.split("-a")[0] for batch in dm.train_dataloader() for key in batch["key"]]
    assert len(keys) == len(set(keys))  # nothing twice
    skips = dm.datasets["train"].skips
    assert skips.seen == 4 * PER_SHARD  # every sample is accounted for, read or lost
    assert skips.skipped == 4 * PER_SHARD - len(keys)
    if damage in SAMPLE_DAMAGE:
        assert set(keys) == intact and skips.skipped == 1
        assert skips.reasons == {SAMPLE_DAMAGE[damage][1]: 1}
    else:
        assert set(keys) <= intact and skips.skipped >= PER_SHARD // 2
        assert set(skips.per_shard) == {str(tmp_path / "train-handmade-000003.tar")}


@pytest.mark.parametrize("workers", [0, 2])
def test_the_ranks_fraction_trips_max_skip_fraction_when_it_is_over_it(tmp_path, workers):
    write_damaged_shards(tmp_path, "garbage tar")  # 6 of 24 lost: 25 %
    over = datamodule("video", tmp_path, workers, max_skip_fraction=0.2)
    over.setup("fit")
    with pytest.raises(TooManyBadSamples, match=r"6 of 24 samples.*train-handmade-000003.tar \(6 bad\)"):
        list(over.train_dataloader())
    under = datamodule("video", tmp_path, workers, max_skip_fraction=0.3)
    under.setup("fit")
    assert sum(len(batch["key"]) for batch in under.train_dataloader()) == 18
    assert json.dumps(under.datasets["train"].skips.summary())  # the ledger is plain JSON
