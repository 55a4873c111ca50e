"""Batches that DataLoader workers write into reused slots arrive intact, however the consumer holds them."""

import gc

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, IterableDataset

from drivelaw.data import VideoClipDataModule
from drivelaw.data.collate import collate_clips
from drivelaw.data.worker_batches import INLINE_BYTES, WorkerCollate

from helpers import write_clip_shards

SAMPLES = 22  # 2 workers x 11: each worker's last batch of 4 is short (3)


class Numbered(IterableDataset):
    """Examples whose every value is a function of their number, split across workers."""

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        for number in range(info.id, SAMPLES, info.num_workers):
            yield {
                "key": f"s{number}",
                "video": torch.full((3, 5, 8, 8), number, dtype=torch.uint8),
                "ego": torch.full((5, 8), float(number)),
                "big": torch.full((INLINE_BYTES // 4 + 1,), float(number)),  # over the inline limit
            }


def loader(workers=2, slots=4):
    collate = WorkerCollate(collate_clips, ["video"], num_workers=workers, slots=slots)
    return DataLoader(Numbered(), batch_size=4, num_workers=workers, collate_fn=collate, persistent_workers=True), collate


def check(batch):
    numbers = [int(key[1:]) for key in batch["key"]]
    assert isinstance(batch["video"], torch.Tensor) and batch["video"].shape == (len(numbers), 3, 5, 8, 8)
    for row, number in enumerate(numbers):
        assert (batch["video"][row] == number).all(), f"row {row} of a batch was overwritten"
        assert (batch["ego"][row] == number).all() and (batch["big"][row] == number).all()
    return numbers


def test_batches_dropped_as_they_are_used_reuse_the_slots_every_time():
    data, collate = loader()
    for _ in range(3):  # epochs, with the same persistent workers
        seen = [number for batch in data for number in check(batch)]
        assert sorted(seen) == list(range(SAMPLES))
    gc.collect()
    assert collate.stats() == {"reused": 3 * 6, "fresh": 0}
    assert all(collate._free), "a slot stayed busy after its batch was dropped"


def test_batches_kept_by_the_consumer_are_never_overwritten():
    data, collate = loader(slots=2)
    kept = list(data)  # all 6 batches held at once: 4 slots in all, so some come in fresh memory
    assert sorted(number for batch in kept for number in check(batch)) == list(range(SAMPLES))
    assert collate.stats()["fresh"] >= 2
    again = list(data)  # once they are released, the slots serve a new epoch
    assert sorted(number for batch in again for number in check(batch)) == list(range(SAMPLES))


def test_a_view_of_a_batch_keeps_its_slot_busy():
    data, collate = loader(workers=1, slots=3)
    iterator = iter(data)
    row = next(iterator)["video"][1]  # the batch is gone, a view of one row remains
    rest = list(iterator)
    assert (row == 1).all()
    assert sorted(number for batch in rest for number in check(batch)) == list(range(4, SAMPLES))
    del row, rest
    gc.collect()
    assert all(collate._free)


def test_an_epoch_abandoned_midway_does_not_lose_slots():
    data, collate = loader()
    for batch in data:
        check(batch)
        break  # the next epoch's reset drops the batches in flight, unread
    del batch
    for _ in range(2):
        assert sorted(number for batch in data for number in check(batch)) == list(range(SAMPLES))
    gc.collect()
    assert all(collate._free)


def test_in_the_main_process_it_is_the_plain_collate():
    collate = WorkerCollate(collate_clips, ["video"], num_workers=1, slots=1)
    examples = [{"key": "a", "video": torch.zeros(3, 5, 8, 8, dtype=torch.uint8)}] * 2
    batch = collate(examples)
    assert batch["video"].shape == (2, 3, 5, 8, 8) and collate.stats() == {"reused": 0, "fresh": 0}


def test_bad_sizes_are_refused():
    with pytest.raises(ValueError, match="num_workers >= 1 and slots >= 1"):
        WorkerCollate(collate_clips, ["video"], num_workers=0, slots=2)


def test_video_datamodule_batches_are_the_same_with_workers(tmp_path):
    shards = write_clip_shards(tmp_path / "shards", shards=4, per_shard=3, num_frames=17)

    def batches(workers):
        dm = VideoClipDataModule(
            num_frames=9, width=64, height=32, history_frames=3, train_shards=shards, batch_size=2, num_workers=workers, uint8_frames=True
        )
        dm.setup("fit")
        return {key: (batch["video"][row].clone(), batch["ego"][row].clone()) for batch in dm.train_dataloader()
                for row, key in enumerate(batch["key"])}

    alone, with_workers = batches(0), batches(2)
    assert alone.keys() == with_workers.keys() and len(alone) == 12
    for key, (video, ego) in alone.items():
        assert torch.equal(video, with_workers[key][0]) and torch.equal(ego, with_workers[key][1])
        assert video.dtype == torch.uint8 and np.ptp(video.numpy()) > 0
