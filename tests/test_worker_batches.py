"""Batches that DataLoader workers write into reused slots arrive intact, however the consumer holds them."""

import gc

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, IterableDataset

from drivelaw.data import PlanningDataModule, VideoClipDataModule
from drivelaw.data.collate import collate_clips
from drivelaw.data.worker_batches import INLINE_BYTES, WorkerCollate, frame_destination

from helpers import write_clip_shards

SAMPLES = 22  # 2 workers x 11: each worker's last batch of 4 is short (3)
SHAPE = (3, 5, 8, 8)


class Numbered(IterableDataset):
    """Examples whose every value is a function of their number, split across workers. Like a
    view, it writes its frames where :func:`frame_destination` says, if anywhere; ``skip`` numbers
    take a row and are then dropped, as a sample that fails to decode is."""

    def __init__(self, in_place=True, skip=()):
        self.in_place, self.skip = in_place, set(skip)

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        for number in range(info.id, SAMPLES, info.num_workers):
            video = frame_destination("video", SHAPE) if self.in_place else None
            video = torch.empty(SHAPE, dtype=torch.uint8) if video is None else video
            video.fill_(number)
            if number in self.skip:
                continue
            yield {
                "key": f"s{number}",
                "video": video,
                "ego": torch.full((5, 8), float(number)),
                "big": torch.full((INLINE_BYTES // 4 + 1,), float(number)),  # over the inline limit
            }


def loader(workers=2, slots=4, **dataset):
    collate = WorkerCollate(collate_clips, ["video"], num_workers=workers, slots=slots, batch_size=4)
    data = DataLoader(
        Numbered(**dataset), batch_size=4, num_workers=workers, collate_fn=collate, persistent_workers=True,
        worker_init_fn=collate.activate,
    )
    return data, collate


def check(batch):
    numbers = [int(key[1:]) for key in batch["key"]]
    assert isinstance(batch["video"], torch.Tensor) and batch["video"].shape == (len(numbers), *SHAPE)
    for row, number in enumerate(numbers):
        assert (batch["video"][row] == number).all(), f"row {row} of a batch was overwritten"
        assert (batch["ego"][row] == number).all() and (batch["big"][row] == number).all()
    return numbers


def epoch(data):
    return sorted(number for batch in data for number in check(batch))


def test_batches_dropped_as_they_are_used_are_decoded_in_place_every_time():
    data, collate = loader()
    for _ in range(3):  # epochs, with the same persistent workers
        assert epoch(data) == list(range(SAMPLES))
    gc.collect()
    assert collate.stats() == {"in place": 3 * 6, "copied": 0, "fresh": 0}
    assert all(collate._free), "a slot stayed busy after its batch was dropped"


def test_examples_made_elsewhere_are_copied_into_a_slot():
    data, collate = loader(in_place=False)
    assert epoch(data) == epoch(data) == list(range(SAMPLES))
    assert collate.stats() == {"in place": 0, "copied": 12, "fresh": 0}


def test_a_skipped_example_that_took_a_row_costs_a_copy_not_a_wrong_row():
    data, collate = loader(skip=[2, 9])
    assert epoch(data) == [n for n in range(SAMPLES) if n not in (2, 9)]
    assert collate.stats()["copied"] >= 2
    gc.collect()
    assert all(collate._free)


def test_batches_kept_by_the_consumer_are_never_overwritten():
    data, collate = loader(slots=2)
    kept = list(data)  # all 6 batches held at once: 4 slots in all, so some come in fresh memory
    assert sorted(number for batch in kept for number in check(batch)) == list(range(SAMPLES))
    assert collate.stats()["fresh"] >= 2
    assert epoch(data) == list(range(SAMPLES))  # the slots serve a new epoch once released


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
    assert epoch(data) == epoch(data) == list(range(SAMPLES))
    gc.collect()
    assert all(collate._free)


def test_in_the_main_process_it_is_the_plain_collate():
    collate = WorkerCollate(collate_clips, ["video"], num_workers=1, slots=1, batch_size=2)
    assert frame_destination("video", SHAPE) is None  # not a worker: views allocate as usual
    batch = collate([{"key": "a", "video": torch.zeros(SHAPE, dtype=torch.uint8)}] * 2)
    assert batch["video"].shape == (2, *SHAPE) and collate.stats() == {"in place": 0, "copied": 0, "fresh": 0}


def test_bad_sizes_are_refused():
    with pytest.raises(ValueError, match="num_workers, slots and batch_size >= 1"):
        WorkerCollate(collate_clips, ["video"], num_workers=0, slots=2, batch_size=4)


@pytest.mark.parametrize("size", [(64, 32), (32, 32)], ids=["stored size", "resized"])
def test_video_datamodule_batches_are_the_same_with_workers(tmp_path, size):
    shards = write_clip_shards(tmp_path / "shards", shards=4, per_shard=3, num_frames=17)

    def batches(workers):
        dm = VideoClipDataModule(
            num_frames=9, width=size[0], height=size[1], history_frames=3, train_shards=shards, batch_size=2,
            num_workers=workers, uint8_frames=True,
        )
        dm.setup("fit")
        loader = dm.train_dataloader()
        examples = {key: (batch["video"][row].clone(), batch["ego"][row].clone()) for batch in loader
                    for row, key in enumerate(batch["key"])}
        loader.shutdown_workers()
        return examples, loader.collate_fn.stats() if workers else None

    (alone, _), (with_workers, stats) = batches(0), batches(2)
    assert alone.keys() == with_workers.keys() and len(alone) == 12
    for key, (video, ego) in alone.items():
        assert torch.equal(video, with_workers[key][0]) and torch.equal(ego, with_workers[key][1])
        assert video.dtype == torch.uint8 and np.ptp(video.numpy()) > 0
    assert stats == {"in place": 6, "copied": 0, "fresh": 0}


def test_planning_datamodule_batches_are_the_same_with_workers(tmp_path):
    shards = write_clip_shards(tmp_path / "shards", shards=4, per_shard=3, num_frames=49)

    def batches(workers):
        dm = PlanningDataModule(
            width=32, height=32, with_future_frames=True, train_shards=shards, batch_size=2, num_workers=workers,
            uint8_frames=True,
        )
        dm.setup("fit")
        loader = dm.train_dataloader()
        examples = {key: (batch["history"][row].clone(), batch["future"][row].clone(), batch["trajectory"][row].clone())
                    for batch in loader for row, key in enumerate(batch["key"])}
        loader.shutdown_workers()
        return examples, loader.collate_fn.stats() if workers else None

    (alone, _), (with_workers, stats) = batches(0), batches(2)
    assert alone.keys() == with_workers.keys() and len(alone) == 12
    for key, values in alone.items():
        assert all(torch.equal(a, b) for a, b in zip(values, with_workers[key]))
    assert stats == {"in place": 12, "copied": 0, "fresh": 0}  # 6 batches x (history, future)
