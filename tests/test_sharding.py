"""Shards split across ranks and workers give disjoint samples; shuffling is a function of (seed, epoch)."""

import threading
from pathlib import Path

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.utils.data import DataLoader

from drivelaw.data import pipeline
from drivelaw.data.collate import collate_clips
from drivelaw.data.datamodules import training_epoch
from drivelaw.data.pipeline import ClipStream, EpochLoader
from drivelaw.errors import ConfigError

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


def test_a_memory_cache_gives_the_same_passes_and_reads_each_shard_once(shards, monkeypatch):
    reads = []
    real = pipeline.read_shard
    monkeypatch.setattr(pipeline, "read_shard", lambda url: reads.append(url) or real(url))

    def passes(memory_cache_bytes: int) -> list[list[str]]:
        stream = ClipStream(shards, key_only, shuffle=True, shuffle_buffer=8, memory_cache_bytes=memory_cache_bytes)
        orders = []
        for epoch in range(3):
            stream.set_epoch(epoch)
            orders.append(keys_of(stream, workers=0))
        return orders

    plain = passes(0)
    assert len(reads) == 3 * len(shards)
    reads.clear()
    assert passes(2**30) == plain and sorted(reads) == sorted(shards)  # each tar parsed once
    reads.clear()
    assert passes(1) == plain and len(reads) == 3 * len(shards)  # over its budget: read from disk again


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


def rank_batches(shards, rank, world_size, batch_size, workers, epoch=0, rank_split="shard"):
    stream = ClipStream(shards, key_only, shuffle=True, seed=3)
    stream.set_distributed(rank, world_size, batch_size, rank_split)
    stream.set_epoch(epoch)
    loader = DataLoader(stream, batch_size=batch_size, num_workers=workers, collate_fn=collate_clips)
    return [list(batch["key"]) for batch in loader]


@pytest.mark.parametrize("workers", [0, 2])
def test_every_rank_gets_the_same_number_of_full_batches_from_uneven_shards(tmp_path, workers):
    # 3 shards of 5, 2 and 4 samples on 2 ranks: shard-wise the ranks would hold 9 and 2 samples.
    shards = []
    for index, count in enumerate((5, 2, 4)):
        shards += write_clip_shards(tmp_path / f"s{index}", shards=1, per_shard=count, num_frames=9)
    batches = [rank_batches(shards, rank, 2, batch_size=2, workers=workers) for rank in range(2)]
    assert [len(b) for b in batches] == [2, 2]  # floor(11 / (2 ranks x 2)) full batches each
    assert all(len(batch) == 2 for rank in batches for batch in rank)


def test_fewer_shards_than_readers_split_by_sample(shards):
    one_shard = shards[:1]  # 3 samples, 2 ranks x 2 workers
    stream_keys = []
    for rank in range(2):
        stream = ClipStream(one_shard, key_only)
        stream.set_distributed(rank, 2)
        stream_keys.append(keys_of(stream, workers=2))
    assert sorted(stream_keys[0] + stream_keys[1]) == sorted(keys_of(ClipStream(one_shard, key_only), workers=0))
    assert not set(stream_keys[0]) & set(stream_keys[1])


def test_a_split_too_small_for_one_batch_per_rank_is_refused(shards):
    with pytest.raises(ValueError, match="no batch of 16 on each of 2 ranks"):
        ClipStream(shards[:1], key_only).set_distributed(0, 2, batch_size=16)


def test_a_scored_split_on_several_ranks_reads_once_and_only_rank_split_batch_warns(shards, caplog):
    with caplog.at_level("WARNING", logger="drivelaw.data"):
        stream = ClipStream(shards, key_only)
        stream.set_distributed(0, 2, batch_size=5, scored=True)  # each reader its shards once: exact, no warning
        assert stream.uneven_ranks and stream.batches_per_rank is None
        assert not caplog.records
        ClipStream(shards, key_only).set_distributed(1, 2, batch_size=5, rank_split="batch", scored=True)  # rank 0 says it
        assert not caplog.records
        ClipStream(shards, key_only).set_distributed(0, 2, batch_size=5, rank_split="batch", scored=True)
    (record,) = caplog.records
    assert "drops the last incomplete global batch (up to 9 examples)" in record.message and "rank_split: shard" in record.message


class Collective:
    """``any_rank`` of ranks simulated by threads: a max all-reduce of one flag per rank."""

    def __init__(self, world_size: int) -> None:
        self.flags = [False] * world_size
        self.barrier = threading.Barrier(world_size, timeout=30)

    def for_rank(self, rank: int):
        def any_rank(flag: bool) -> bool:
            self.flags[rank] = flag
            self.barrier.wait()
            result = any(self.flags)
            self.barrier.wait()  # every rank has read the flags before the next call writes them
            return result

        return any_rank


def evened_passes(shards: list[str], world_size: int, batch_size: int, workers: int, transform=key_only) -> list:
    """Each simulated rank's batches of one scored pass (or the error it raised), the ranks in threads."""
    collective, iterators = Collective(world_size), []
    for rank in range(world_size):
        stream = ClipStream(shards, transform)
        stream.set_distributed(rank, world_size, batch_size, scored=True)
        loader = EpochLoader(stream, batch_size=batch_size, num_workers=workers, collate_fn=collate_clips,
                             any_rank=collective.for_rank(rank))  # fmt: skip
        iterators.append(iter(loader))  # the workers start here, before any thread does
    results: list = [None] * world_size

    def run(rank: int) -> None:
        try:
            results[rank] = list(iterators[rank])
        except Exception as error:  # noqa: BLE001 - handed to the test (a rank that fails alone leaves the other to time out)
            results[rank] = error

    threads = [threading.Thread(target=run, args=(rank,)) for rank in range(world_size)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    return results


@pytest.mark.parametrize("workers", [0, 2])
def test_a_scored_pass_on_two_ranks_reads_every_sample_once_and_pads_the_short_rank(tmp_path, workers):
    # 3 shards of 5, 2 and 4 samples on 2 ranks: shard-wise the ranks hold 9 (5 + 4) and 2 samples.
    shards = []
    for index, count in enumerate((5, 2, 4)):
        shards += write_clip_shards(tmp_path / f"s{index}", shards=1, per_shard=count, num_frames=9)
    ranks = evened_passes(shards, world_size=2, batch_size=2, workers=workers)
    assert len(ranks[0]) == len(ranks[1])  # the same steps on both (workers 0: 5 and 1 real batches; 2: by sample, 4 and 3)
    real = [key for batches in ranks for batch in batches for key, pad in zip(batch["key"], batch["padding"].tolist()) if not pad]
    assert sorted(real) == sorted(keys_of(ClipStream(shards, key_only), workers=0))  # every sample exactly once
    short = min(ranks, key=lambda batches: sum(not batch["padding"].any() for batch in batches))
    last_real = [batch for batch in short if not batch["padding"].any()][-1]
    padding = [batch for batch in short if batch["padding"].any()]
    assert padding and all(batch["padding"].all() and batch["key"] == last_real["key"] for batch in padding)
    assert all(batch["padding"].dtype == torch.bool and batch["padding"].shape == (len(batch["key"]),) for b in ranks for batch in b)


def test_a_scored_pass_refuses_a_rank_without_any_example(tmp_path):
    one_sample = write_clip_shards(tmp_path, shards=1, per_shard=1, num_frames=9)  # the second rank reads nothing
    results = evened_passes(one_sample, world_size=2, batch_size=2, workers=0)
    assert all(isinstance(result, ConfigError) for result in results)  # the drivelaw command prints one line, exit 2
    assert "rank 1 of 2 has no example" in str(results[1]) and "another rank of 2" in str(results[0])
    assert "fewer ranks" in str(results[1]) and "more shards" in str(results[1])


def test_an_uneven_stream_needs_a_loader_that_evens_the_ranks(shards):
    stream = ClipStream(shards, key_only)
    stream.set_distributed(0, 2, batch_size=2, scored=True)
    with pytest.raises(ValueError, match="any_rank"):
        EpochLoader(stream, batch_size=2, collate_fn=collate_clips)
    one = ClipStream(shards, key_only)
    one.set_distributed(0, 1, batch_size=2, scored=True)
    assert not any("padding" in batch for batch in EpochLoader(one, batch_size=2, collate_fn=collate_clips))  # one rank: as it was


def test_one_rank_reads_every_sample_once_whatever_the_batch_size(shards):
    stream = ClipStream(shards, key_only)
    stream.set_distributed(0, 1, batch_size=5)
    assert stream.batches_per_rank is None and len(keys_of(stream, workers=0)) == 24


@pytest.mark.parametrize("workers", [0, 2])
def test_rank_split_batch_gives_the_ranks_slices_of_one_process_batches(shards, workers):
    """2 ranks at batch 2 under rank_split: batch see exactly one process's batches of 4, in order."""
    whole = rank_batches(shards, 0, 1, batch_size=4, workers=workers, epoch=1)
    ranks = [rank_batches(shards, rank, 2, batch_size=2, workers=workers, epoch=1, rank_split="batch") for rank in range(2)]
    complete = [batch for batch in whole if len(batch) == 4]  # 24 samples: 6 (no workers) or 3 + 3 whole batches
    assert len(ranks[0]) == len(ranks[1]) == len(complete) >= 4
    assert [a + b for a, b in zip(*ranks)] == complete


def test_rank_split_must_be_shard_or_batch(shards):
    with pytest.raises(ValueError, match="rank_split='sample'"):
        ClipStream(shards, key_only).set_distributed(0, 2, 2, "sample")


class CountingKeys:
    """``key_only`` that counts its calls: the samples a pass decodes."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, sample, epoch):
        self.calls += 1
        return key_only(sample, epoch)


def stateful_loader(shards, transform, workers, trained: list[int]):
    """``trained``: the run's count of trained batches (``[n]``, changed by the test as Lightning's grows)."""
    stream = ClipStream(shards, transform, shuffle=True, seed=3)
    return EpochLoader(stream, batch_size=2, num_workers=workers, collate_fn=collate_clips,
                       persistent_workers=workers > 0, progress_source=lambda: trained[0])  # fmt: skip


@pytest.mark.parametrize("workers", [0, 2])
def test_a_resumed_pass_starts_each_reader_after_its_position_without_decoding_what_came_before(shards, workers):
    whole = stateful_loader(shards, key_only, workers, [0])
    reference, next_pass = ([list(batch["key"]) for batch in whole] for _ in range(2))
    whole.shutdown_workers()
    trained, count = 5, [0]
    interrupted = stateful_loader(shards, key_only, workers, count)
    batches = iter(interrupted)
    for _ in range(trained + 1):  # Lightning has fetched one batch more than it trained on
        next(batches)
    count[0] = trained
    state = interrupted.state_dict()
    interrupted.shutdown_workers()
    assert sorted(state["positions"][0]) == list(range(max(workers, 1)))  # every reader's position

    counting = CountingKeys()
    resumed = stateful_loader(shards, counting, workers, count)
    resumed.load_state_dict(state)
    assert [list(batch["key"]) for batch in resumed] == reference[trained:]
    assert [list(batch["key"]) for batch in resumed] == next_pass  # and the next pass as it was
    resumed.shutdown_workers()
    if workers == 0:  # in this process: only the samples after the position were decoded (then a pass)
        assert counting.calls == 24 - 2 * trained + 24


def test_a_pass_resumed_after_its_readers_reread_their_shards_still_gives_every_rank_its_batches(tmp_path):
    """Equal batches per rank make a short reader read its shards again; resuming in that second
    reading skips the whole first one without stopping early."""
    shards = []
    for index, count in enumerate((5, 2, 4)):
        shards += write_clip_shards(tmp_path / f"s{index}", shards=1, per_shard=count, num_frames=9)
    for rank in range(2):
        def loader(trained, rank=rank):
            stream = ClipStream(shards, key_only, shuffle=True, seed=3)
            stream.set_distributed(rank, 2, 1)  # 5 batches of 1 per rank; one rank holds 2 samples
            return EpochLoader(stream, batch_size=1, num_workers=0, collate_fn=collate_clips, progress_source=lambda: trained[0])

        reference = [list(batch["key"]) for batch in loader([0])]
        count = [0]
        interrupted = loader(count)
        batches = iter(interrupted)
        for _ in range(5):
            next(batches)
        count[0] = 4
        resumed = loader(count)
        resumed.load_state_dict(interrupted.state_dict())
        assert [list(batch["key"]) for batch in resumed] == reference[4:] and len(reference) == 5


def folder_and_key(sample, epoch):
    return {"key": f"{Path(sample['__url__']).parent.name}/{sample['__key__']}"}


def test_a_pass_resumed_after_one_reader_ran_out_keeps_the_order_of_the_turns(tmp_path):
    """The loader passes over a worker that is done; the resumed pass must continue with the reader
    after the last one trained on, not the one a count of batches modulo the workers names."""
    shards = []
    for index, count in enumerate((6, 2, 6)):  # reader 1 runs out after its second batch
        shards += write_clip_shards(tmp_path / f"s{index}", shards=1, per_shard=count, num_frames=9)

    def loader(trained):
        return EpochLoader(ClipStream(shards, folder_and_key), batch_size=1, num_workers=3, collate_fn=collate_clips,
                           persistent_workers=True, progress_source=lambda: trained[0])  # fmt: skip

    whole = loader([0])
    reference = [batch["key"][0] for batch in whole]
    whole.shutdown_workers()
    trained, count = 8, [0]  # past reader 1's end: the batches then alternate between readers 0 and 2
    interrupted = loader(count)
    batches = iter(interrupted)
    for _ in range(trained + 1):
        next(batches)
    count[0] = trained
    state = interrupted.state_dict()
    interrupted.shutdown_workers()
    resumed = loader(count)
    resumed.load_state_dict(state)
    assert [batch["key"][0] for batch in resumed] == reference[trained:]
    resumed.shutdown_workers()


def test_a_pass_resumed_with_other_workers_warns_and_keeps_the_count_of_batches(shards, caplog):
    count = [0]
    interrupted = stateful_loader(shards, key_only, 2, count)
    batches = iter(interrupted)
    for _ in range(6):
        next(batches)
    count[0] = 5
    state = interrupted.state_dict()
    interrupted.shutdown_workers()
    assert state["readers"] == [1, 2]
    resumed = stateful_loader(shards, key_only, 0, count)  # the same run restarted without DataLoader workers
    resumed.load_state_dict(state)
    with caplog.at_level("WARNING", logger="drivelaw.data"):
        rest = [list(batch["key"]) for batch in resumed]
    assert "saved on 1 x 2" in caplog.text and "reads and drops its first 5 batches" in caplog.text
    assert len(rest) == 12 - 5


class KeyLog(L.LightningModule):
    """Records ``(global step, epoch, keys)`` of every training step."""

    def __init__(self, log: list) -> None:
        super().__init__()
        self.weight, self.log_ = torch.nn.Parameter(torch.zeros(1)), log

    def training_step(self, batch, batch_idx):
        self.log_.append((self.global_step + 1, self.current_epoch, tuple(batch["key"])))
        return (self.weight - 1).pow(2).sum()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


class EpochData(L.LightningDataModule):
    """The training loader as ``ClipDataModule`` wires it: the epoch the fit loop trains, Lightning's total of trained batches."""

    def __init__(self, shards: list[str]) -> None:
        super().__init__()
        self.shards = shards

    def train_dataloader(self):
        stream = ClipStream(self.shards, key_only, shuffle=True, seed=3)
        return EpochLoader(stream, batch_size=2, collate_fn=collate_clips, epoch_source=lambda: training_epoch(self.trainer),
                           progress_source=lambda: self.trainer.fit_loop.epoch_loop.batch_progress.total.processed)  # fmt: skip


@pytest.mark.parametrize("saved_at", ["train_batch_end", "train_epoch_end"])
def test_a_fit_resumed_from_the_last_batch_of_an_epoch_trains_the_next_epochs_batches(tmp_path, saved_at):
    """A checkpoint saved after an epoch's last batch, at on_train_batch_end (``every_n_train_steps``;
    stage3.yaml's 2000 with an even number of batches per epoch) or at epoch end. At batch end
    Lightning (2.6) makes the next pass's iterator before it moves ``current_epoch`` on: the loader
    resumed the finished pass (nothing left), Lightning spent an epoch on it and the run went on two
    epochs later (other batches). A checkpoint of the resumed run resumes right too: Lightning's
    count of the epoch's batches is not reset in that pass, so the loader counts from its total."""
    def fit(log: list, folder: Path, ckpt: Path | None = None) -> None:
        every = {"every_n_train_steps": 2} if saved_at == "train_batch_end" else {"every_n_epochs": 1, "save_on_train_epoch_end": True}
        checkpoints = ModelCheckpoint(folder, save_top_k=-1, **every)
        trainer = L.Trainer(max_steps=7, callbacks=[checkpoints], logger=False, enable_progress_bar=False,
                            enable_model_summary=False, limit_val_batches=0, accelerator="cpu")  # fmt: skip
        trainer.fit(KeyLog(log), datamodule=EpochData(shards), ckpt_path=ckpt)

    shards = write_clip_shards(tmp_path / "shards", shards=4, per_shard=2, num_frames=9)  # 4 batches of 2 an epoch
    whole, resumed = [], []
    fit(whole, tmp_path / "whole")
    fit(resumed, tmp_path / "resumed", ckpt=tmp_path / "whole" / "epoch=0-step=4.ckpt")
    assert resumed == [step for step in whole if step[0] > 4]
    if saved_at == "train_batch_end":  # mid-pass in the resumed epoch
        again = []
        fit(again, tmp_path / "again", ckpt=tmp_path / "resumed" / "epoch=1-step=6.ckpt")
        assert again == [step for step in whole if step[0] > 6]


def test_padding_helpers_take_the_real_rows_and_refuse_a_mean_over_a_mixed_batch():
    from drivelaw.data.padding import batch_weight, real_count, real_part

    batch = {"key": ["a", "b", "c"], "x": torch.arange(3), "fps": 8.0, "map": [1, 2, 3], "padding": torch.tensor([False, True, False])}
    real = real_part(batch)
    assert real["key"] == ["a", "c"] and real["x"].tolist() == [0, 2] and real["map"] == [1, 3] and real["fps"] == 8.0
    assert real_count(batch) == 2 and real_part({"key": ["a"]}) == {"key": ["a"]}
    assert batch_weight({"key": ["a", "b"]}) == 2 and batch_weight({**batch, "padding": torch.ones(3, dtype=torch.bool)}) == 0
    with pytest.raises(ValueError, match="2 real and 1 padding rows"):
        batch_weight(batch)
