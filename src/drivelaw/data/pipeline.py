"""Streaming clip shards: shard lists, rank/worker splitting, deterministic shuffling, skip-and-count.

:class:`ClipStream` is a ``torch.utils.data.IterableDataset`` built on webdataset's tar reader
(``webdataset.tariterators.tarfile_samples``). Per epoch it

1. shuffles the shard list with ``Random((seed, epoch))`` (the same order on every rank),
2. gives shard ``i`` to global reader ``i % (world_size * num_workers)``, so the samples of
   different ranks and workers are disjoint (with fewer shards than readers, every reader reads
   every shard and keeps every ``readers``-th sample),
3. reads the shards and shuffles their raw samples through a buffer seeded by ``(seed, epoch, reader)``,
4. applies ``transform`` (decoding happens here, inside the DataLoader worker).

On several ranks every rank must run the same number of steps, or the ranks reach the end of a
pass at different steps and the next collective (an FSDP all-gather, a DDP all-reduce, a metric
sync) waits forever. There are two ways to get there:

- Training (and the validation inside a fit): :meth:`ClipStream.set_distributed` with a
  ``batch_size`` fixes the batches per rank and pass at ``floor(samples / (world_size *
  batch_size))`` (samples from the shard indexes): a reader whose shards run out first reads them
  again, reshuffled, and the rest of a pass is dropped, as ``DistributedSampler`` pads and trims.
- A scored split (``scored``: ``test``, ``validate``, ``predict``, ``cache-features``): every
  reader reads its shards exactly once, as one process does, so the ranks together read every
  sample once; the :class:`EpochLoader` evens the step counts (``any_rank``): while any rank still
  has a batch, a rank that is out yields a copy of its last real batch, and every batch carries
  ``batch["padding"]`` (True on the copies' rows) for the consumers to drop
  (:mod:`drivelaw.data.padding`). Metrics and outputs are then exactly the split's.

One rank alone reads every sample once.

``rank_split="batch"`` splits the other way, for checks against one process: every rank reads the
stream one process would read and keeps its slice of each global batch (rank ``r`` of ``N`` at
batch ``b``: the ``r``-th ``b`` examples of every ``N x b``; an incomplete last global batch is
dropped, so a scored split on several ranks leaves up to ``N x b - 1`` examples out, with a warning). N
ranks then train on exactly the batches of one process at batch ``N x b``, at N times the reading.

Positions for exact resume (``track_positions``, the train split): every example carries
``stream_position`` ``(reader, raw, sub, ordinal, skipped)``: its reader (DataLoader worker), the raw
sample of the reader's pass it came from, its index among that sample's examples, its index among
the reader's examples, and how many samples the reader's transform rejected so far. A resumed pass
(``resume_positions``: each reader's last example trained on) reads the raw samples before that
point without decoding them, counts them as the interrupted pass did, and continues after it.

A sample whose reading or transform raises a data error (see :data:`~drivelaw.data.skips.DATA_ERRORS`)
is skipped and counted by a :class:`~drivelaw.data.skips.SkipCounter`.
"""

from __future__ import annotations

import glob
import logging
import multiprocessing
import os
import random
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from braceexpand import braceexpand
from torch.utils.data import DataLoader, IterableDataset, get_worker_info
from webdataset.tariterators import tarfile_samples

from drivelaw.data.padding import copied, marked
from drivelaw.data.shard_index import read_index, split_samples
from drivelaw.data.skips import DATA_ERRORS, RESUMED_REASON, SkipCounter, SkipLedger
from drivelaw.errors import ConfigError

log = logging.getLogger("drivelaw.data")

RankSplit = Literal["shard", "batch"]
RANK_SPLITS = ("shard", "batch")

Transform = Callable[[dict, int], dict]
"""``transform(raw_sample, epoch) -> example``; raises a data error for a bad sample."""


def expand_shards(patterns: str | Sequence[str]) -> list[str]:
    """Expand brace patterns (``train-{000000..000009}.tar``) and globs to a sorted list of files.

    Fails at once, naming the pattern, when a pattern matches nothing: a typo in a path must not
    become an empty epoch three hours into a job.
    """
    if isinstance(patterns, str):
        patterns = [patterns]
    if not patterns:
        raise FileNotFoundError("no shard pattern given: set the data module's `shards` (e.g. data/train-*.tar)")
    urls: list[str] = []
    for pattern in patterns:
        found = []
        for expanded in braceexpand(os.path.expanduser(str(pattern))):
            if os.path.isdir(expanded):
                found.extend(sorted(glob.glob(os.path.join(expanded, "*.tar"))))
            elif any(ch in expanded for ch in "*?["):
                found.extend(sorted(glob.glob(expanded)))
            elif os.path.isfile(expanded):
                found.append(expanded)
        if not found:
            raise FileNotFoundError(
                f"shard pattern {pattern!r} matches no file; check the path, or write shards first "
                "(`drivelaw data synth --out DIR` for synthetic ones)"
            )
        urls.extend(found)
    return sorted(dict.fromkeys(urls))


def reader_index() -> tuple[int, int]:
    """(worker id, number of workers) of the current DataLoader worker; (0, 1) in the main process."""
    info = get_worker_info()
    return (info.id, info.num_workers) if info is not None else (0, 1)


def default_rank() -> tuple[int, int]:
    """(rank, world size) from torch.distributed, or (0, 1) when it is not initialized."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _error_text(exn: BaseException) -> str:
    message = str(exn.args[0]) if exn.args else type(exn).__name__
    return f"{type(exn).__name__}: {message}"


@dataclass(frozen=True)
class ShardFailure:
    """Why a shard could not be read to its end, and how many of its samples that lost: the
    indexed count minus the samples read (:mod:`~drivelaw.data.shard_index`; 0 when the damage
    lies past the last sample), or 1 for a shard without an index. Formats as its reason."""

    reason: str
    lost: int = 1

    def __str__(self) -> str:
        return self.reason


def read_shard(url: str) -> Iterator[tuple[dict | None, ShardFailure | None]]:
    """Raw samples of one tar as ``(sample, None)``, then at most one ``(None, failure)``.

    A truncated tar yields the samples before the cut (the last one may be incomplete, which
    parsing then reports as a missing key) followed by the failure. A tar that reads cleanly but
    holds fewer samples than its index says ends early: that is a failure too.
    """
    failures: list[BaseException] = []
    read = 0
    try:
        for sample in tarfile_samples([{"url": url}], handler=lambda exn: failures.append(exn) or True):
            read += 1
            yield sample, None
    except DATA_ERRORS as exn:
        failures.append(exn)
    index = read_index(url)
    expected = index["samples"] if index is not None else None
    if failures:
        reason = f"unreadable tar: {_error_text(failures[0])}"
        lost = max(expected - read, 0) if expected is not None else 1  # 0: the damage is past the last sample
        yield None, ShardFailure(reason if expected is None else f"{reason} ({read} of {expected} samples read)", lost)
    elif expected is not None and read < expected:
        yield None, ShardFailure(f"shard ends early: {read} of {expected} samples (its index says {expected})", expected - read)


class ShardMemo:
    """The raw samples of the shards one reader has read to their end, kept in memory up to
    ``budget_bytes`` (their members' bytes), so later passes replay them instead of parsing the
    tars again: a feature split re-read for many epochs spends most of its reading on tar headers
    (11 members a sample). A shard read only in part, or one over what is left of the budget, is
    read from disk again next time. Replays are exactly what :func:`read_shard` gave, failures
    included, so skips are counted as before, and each sample is a fresh dict."""

    def __init__(self, budget_bytes: int) -> None:
        self.budget_bytes = budget_bytes
        self.used_bytes = 0
        self.shards: dict[str, list[tuple[dict | None, ShardFailure | None]]] = {}

    def read(self, url: str) -> Iterator[tuple[dict | None, ShardFailure | None]]:
        """:func:`read_shard` of ``url``, from memory once it has been read to its end."""
        if url in self.shards:
            for sample, failure in self.shards[url]:
                yield (None if sample is None else dict(sample)), failure
            return
        keep = self.used_bytes < self.budget_bytes
        entries, size = [], 0
        for sample, failure in read_shard(url):
            if keep and sample is not None:
                size += sum(len(value) for value in sample.values() if isinstance(value, bytes))
                keep = self.used_bytes + size <= self.budget_bytes
            if keep:
                entries.append((sample, failure))
            yield (None if sample is None else dict(sample)), failure
        if keep:  # read to its end and within the budget
            self.shards[url] = entries
            self.used_bytes += size

    def __getstate__(self) -> dict:
        # A stream pickled to a spawned DataLoader worker starts with an empty memo of its own.
        return {**self.__dict__, "used_bytes": 0, "shards": {}}


class ClipStream(IterableDataset):
    """An epoch-aware, rank- and worker-split stream of transformed clip samples."""

    def __init__(
        self,
        shards: str | Sequence[str],
        transform: Transform,
        *,
        shuffle: bool = False,
        shuffle_buffer: int = 64,
        seed: int = 0,
        max_skip_fraction: float = 0.1,
        min_samples_before_check: int = 50,
        expand_examples: bool = False,
        memory_cache_bytes: int = 0,
    ) -> None:
        self.urls = expand_shards(shards)
        self.memo = ShardMemo(memory_cache_bytes) if memory_cache_bytes > 0 else None
        """Raw samples kept after their first read (``memory_cache_bytes``; per reader process)."""
        self.transform = transform
        self.expand_examples = expand_examples
        """A transform's ``{"examples": [...]}`` (a multi-anchor view) is yielded example by example."""
        self.shuffle = shuffle
        self.shuffle_buffer = shuffle_buffer
        self.seed = seed
        self.max_skip_fraction = max_skip_fraction
        self.min_samples_before_check = min_samples_before_check
        self._epoch = 0
        self._shared_epoch = None
        self._rotation = 0
        self._shared_rotation = None
        self.rank, self.world_size = default_rank()
        self.batch_size: int | None = None
        self.batches_per_rank: int | None = None
        """Batches of ``batch_size`` every rank yields per pass on several ranks (None: every sample once)."""
        self.uneven_ranks = False
        """Several ranks each read their share once (a scored split), so their batch counts differ:
        the :class:`EpochLoader` must even them (``any_rank``)."""
        self.rank_split: RankSplit = "shard"
        self.track_positions = False
        """Tag each example with its ``stream_position`` (set by the stateful :class:`EpochLoader`)."""
        self.resume_positions: dict[int, tuple[int, ...]] | None = None
        """Per reader, ``(raw, sub, ordinal, skipped)`` of the last example a resumed pass must not
        yield again; each reader takes its entry on its next pass (set by :class:`EpochLoader`)."""
        self._position: list[int] = [0, 0, 0]  # this reader's (raw samples, examples, transform skips) so far in the pass
        self._resume_at: tuple[int, ...] | None = None
        self.skips = SkipCounter(max_skip_fraction, min_samples_before_check, SkipLedger(self.urls))

    # -- configuration from the outside (DataModule.setup, the epoch-aware loader) -------------

    @property
    def epoch(self) -> int:
        return self._epoch if self._shared_epoch is None else int(self._shared_epoch.value)

    def set_epoch(self, epoch: int) -> None:
        self._epoch = int(epoch)
        if self._shared_epoch is not None:
            self._shared_epoch.value = self._epoch

    def share_epoch(self) -> None:
        """Keep the epoch (and the reader rotation) in shared memory, so persistent DataLoader
        workers (which hold their own copy of this stream for the whole run) see each new epoch.
        Call before the workers start."""
        if self._shared_epoch is None:
            self._shared_epoch = multiprocessing.Value("q", self._epoch, lock=False)
            self._shared_rotation = multiprocessing.Value("q", self._rotation, lock=False)

    @property
    def rotation(self) -> int:
        return self._rotation if self._shared_rotation is None else int(self._shared_rotation.value)

    def set_rotation(self, rotation: int) -> None:
        """DataLoader worker ``w`` reads as reader ``(w + rotation) % workers`` in the next pass.
        The loader takes batches from its workers in turn, starting with worker 0; a resumed pass
        whose next batch is reader ``r``'s sets ``r`` here, so the turns continue as they were."""
        self._rotation = int(rotation)
        if self._shared_rotation is not None:
            self._shared_rotation.value = self._rotation

    def share_skips(self) -> None:
        """Count the skips of all DataLoader workers in one shared ledger (reset by the loader at
        each pass, not by each worker). Call before the workers start."""
        self.skips.ledger.share()

    def set_distributed(
        self, rank: int, world_size: int, batch_size: int | None = None, rank_split: RankSplit = "shard", scored: bool = False
    ) -> None:
        """This stream's rank; with ``batch_size`` on several ranks, also how the ranks come to
        equal step counts (module docstring). ``rank_split="batch"``: each rank keeps its slice of
        the global batches of one process's stream. ``scored``: the split of a ``test``,
        ``validate`` or ``predict`` run, whose numbers and outputs must be the whole split's: each
        reader reads its shards once and the loader evens the ranks (:attr:`uneven_ranks`).
        Otherwise the batches per rank are fixed, and a split with fewer samples than one batch
        on every rank is refused."""
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is outside world size {world_size}")
        if rank_split not in RANK_SPLITS:
            raise ValueError(f"rank_split={rank_split!r}; choose shard (each rank its own shards) or batch (slices of one stream)")
        if rank_split == "batch" and batch_size is None:
            raise ValueError("rank_split: batch slices global batches, so it needs the batch size")
        self.rank, self.world_size, self.rank_split = rank, world_size, rank_split
        self.batch_size, self.batches_per_rank, self.uneven_ranks = batch_size, None, False
        if batch_size is None or world_size == 1:
            return
        if rank_split == "batch":
            if scored and rank == 0:
                log.warning(
                    "rank_split: batch on %d ranks at batch %d drops the last incomplete global batch (up to %d examples), "
                    "so metrics and written outputs may miss the split's last examples; rank_split: shard scores every one",
                    world_size, batch_size, world_size * batch_size - 1,
                )  # fmt: skip
            return
        if scored:
            self.uneven_ranks = True  # each reader its shards once; EpochLoader(any_rank=...) evens the steps
            return
        samples, unindexed = split_samples(self.urls)
        if unindexed:
            log.warning("%d of %d shards have no index, so their samples were counted by reading them; "
                        "`drivelaw data index DIR` writes the indexes once", unindexed, len(self.urls))  # fmt: skip
        self.batches_per_rank = samples // (world_size * batch_size)
        if self.batches_per_rank == 0:
            raise ValueError(
                f"{samples} samples in {len(self.urls)} shards ({self.urls[0]} ...) give no batch of {batch_size} "
                f"on each of {world_size} ranks; lower data.init_args.batch_size or add samples"
            )

    # -- iteration ------------------------------------------------------------------------------

    @property
    def reader_rank(self) -> tuple[int, int]:
        """``(rank, world size)`` whose share of the shards this stream reads: its own, or under
        ``rank_split="batch"`` a single process's (every rank reads that stream)."""
        return (0, 1) if self.rank_split == "batch" else (self.rank, self.world_size)

    def sample_share(self, worker: int, num_workers: int) -> tuple[int, int] | None:
        """``(reader, readers)`` when there are fewer shards than readers, so that every reader
        reads every shard and keeps every ``readers``-th sample; None when shards are split."""
        rank, world_size = self.reader_rank
        readers = world_size * num_workers
        return (rank * num_workers + worker, readers) if len(self.urls) < readers else None

    def shards_for_reader(self, worker: int, num_workers: int, cycle: int = 0) -> list[str]:
        """The shards this (rank, worker) reads in the current epoch (its ``cycle``-th time through
        them, when equal batches per rank make it read them again); every shard under a
        :meth:`sample_share`."""
        urls = list(self.urls)
        if self.shuffle:
            random.Random(f"{self.seed}-{self.epoch}" + (f"-{cycle}" if cycle else "")).shuffle(urls)
        if self.sample_share(worker, num_workers) is not None:
            return urls
        rank, world_size = self.reader_rank
        return urls[rank * num_workers + worker :: world_size * num_workers]

    def _raw_samples(self, urls: list[str], share: tuple[int, int] | None = None) -> Iterator[tuple[str, dict]]:
        """``(url, raw sample)`` of ``urls`` in order; unreadable tar parts are skipped and counted.
        ``share = (reader, readers)`` keeps every ``readers``-th sample only, from the ``reader``-th."""
        position = 0
        read = read_shard if self.memo is None else self.memo.read
        for url in urls:
            for sample, failure in read(url):
                if failure is None:
                    position += 1
                    if share is None or (position - 1) % share[1] == share[0]:
                        yield url, sample
                elif failure.lost:
                    lost = failure.lost if share is None else _share_of(position, failure.lost, share)
                    if lost:
                        self.skips.skip(url, None, failure.reason, count=lost)
                else:
                    log.warning("shard %s: %s; every indexed sample was read", url, failure.reason)

    def _transformed(self, raw: Iterator[tuple[str, dict]], worker: int = 0) -> Iterator[dict]:
        """The examples of ``raw``; a resumed pass does not decode the raw samples before its
        position (``_resume_at``) and drops the examples up to it."""
        resume = self._resume_at
        for url, sample in raw:
            position = self._position[0]
            self._position[0] += 1
            if resume is not None and (position < resume[0] or (position == resume[0] and not self.expand_examples)):
                self.skips.ok()  # trained on before the interruption: read and counted, not decoded
                continue  # (its transform's rejections there were counted once, when the pass resumed)
            try:
                item = self.transform(sample, self.epoch)
            except DATA_ERRORS as exn:
                self._position[2] += 1
                self.skips.skip(url, sample.get("__key__"), _error_text(exn))
                continue
            self.skips.ok()
            many = self.expand_examples and isinstance(item, dict) and "examples" in item
            for sub, example in enumerate(item["examples"] if many else [item]):
                if resume is not None and position == resume[0] and sub <= resume[1]:
                    continue
                if self.track_positions:
                    example["stream_position"] = torch.tensor([worker, position, sub, self._position[1], self._position[2]])
                self._position[1] += 1
                yield example

    def _reader_pass(self, worker: int, num_workers: int, cycle: int = 0) -> Iterator[dict]:
        """The examples of one pass of this reader over its shards."""
        raw = self._raw_samples(self.shards_for_reader(worker, num_workers, cycle), self.sample_share(worker, num_workers))
        if self.shuffle and self.shuffle_buffer > 1:
            # Shuffle the samples as they are stored, before the transform decodes them: a buffer
            # of mp4 bytes is some 50x smaller than one of decoded clips (64 clips of 121 uint8 frames
            # at 1280x704 would hold 21 GB per worker), and each clip is batched while its frames
            # are still in the cache.
            name = f"{self.seed}-{self.epoch}-{self.reader_rank[0]}-{worker}" + (f"-{cycle}" if cycle else "")
            raw = _buffer_shuffle(raw, self.shuffle_buffer, random.Random(name))
        yield from self._transformed(raw, worker)

    def _equal_pass(self, worker: int, num_workers: int) -> Iterator[dict]:
        """Exactly this worker's share of ``batches_per_rank`` full batches: its shards read again
        (reshuffled) while short, the rest dropped. The DataLoader batches each worker's examples
        on their own, so a share of whole batches per worker gives the rank its exact count."""
        batches = self.batches_per_rank // num_workers + (worker < self.batches_per_rank % num_workers)
        wanted, given, cycle = batches * self.batch_size, self._position[1], 0  # a resumed pass: already given
        resumed_after = self._resume_at[0] if self._resume_at is not None else -1  # raw samples trained on
        while given < wanted:
            before, read_before = given, self._position[0]
            for example in self._reader_pass(worker, num_workers, cycle):
                yield example
                given += 1
                if given == wanted:
                    return
            only_skipped = read_before < self._position[0] <= resumed_after + 1  # a cycle trained on before resuming
            if given == before and not only_skipped:  # nothing readable at all: the skip check says why
                return
            cycle += 1

    def _batch_slices(self, worker: int, num_workers: int) -> Iterator[dict]:
        """This rank's slice of every complete global batch of one process's stream (``rank_split="batch"``)."""
        size, block, mine = self.batch_size, self.batch_size * self.world_size, []
        for example in self._reader_pass(worker, num_workers):
            position = self._position[1] - 1  # the example's index in the shared stream
            if (position % block) // size == self.rank:
                mine.append(example)
            if position % block == block - 1:
                yield from mine
                mine = []

    def __iter__(self) -> Iterator[dict]:
        worker, num_workers = reader_index()
        worker = (worker + self.rotation) % num_workers  # the reader this worker plays in this pass
        if not self.skips.ledger.shared:
            self.skips.ledger.reset()  # a pass of its own; a shared ledger is reset by its loader
        # Each reader takes its resume position once: a persistent worker keeps this object (its own
        # copy) and may play another reader in the next pass.
        self._resume_at = (self.resume_positions or {}).get(worker)
        self.resume_positions = None
        self._position = [0, 0, 0]
        if self._resume_at is not None:
            rejected = self._resume_at[3] if len(self._resume_at) > 3 else 0  # checkpoints before the count: 0
            self._position = [0, self._resume_at[2] + 1, rejected]
            if rejected:  # the samples the interrupted pass's transform rejected: only their count is known
                self.skips.ledger.add(0, rejected, reason=RESUMED_REASON)
        if self.rank_split == "batch" and self.world_size > 1:
            yield from self._batch_slices(worker, num_workers)
        elif self.batches_per_rank is None:
            yield from self._reader_pass(worker, num_workers)
        else:
            yield from self._equal_pass(worker, num_workers)
        if not self.skips.ledger.shared:  # a shared ledger is judged by its loader once every worker is done
            self.skips.check()


def _share_of(start: int, count: int, share: tuple[int, int]) -> int:
    """How many of the raw samples ``start .. start + count - 1`` reader ``share[0]`` of
    ``share[1]`` keeps: under a sample share every reader meets a damaged shard, and each counts
    only the lost samples that would have been its own, so the ranks' sum is the real loss."""
    reader, readers = share
    return len(range(start + (reader - start) % readers, start + count, readers))


def gathered(value) -> list:
    """``value`` of every rank, indexed by rank (``[value]`` on one process): a checkpoint is
    written by rank 0, and each rank resumes with its own entry."""
    if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return [value]
    values: list = [None] * torch.distributed.get_world_size()
    torch.distributed.all_gather_object(values, value)  # every rank saves a checkpoint at the same step
    return values


def random_states() -> list[dict]:
    """torch's global random state (CPU, and the CUDA devices when there are any) of every rank,
    indexed by rank: a checkpoint is written by rank 0, and each rank resumes with its own."""
    state = {"cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return gathered(state)


def set_random_state(states: list[dict]) -> None:
    """This rank's entry of :func:`random_states`; left as it is (with a warning) when the run
    resumes on another number of ranks than it was saved on."""
    rank, world_size = default_rank()
    if len(states) != world_size:
        log.warning("the checkpoint holds the random states of %d ranks and this run has %d: the noise after resuming differs", len(states), world_size)
        return
    torch.set_rng_state(states[rank]["cpu"])
    if "cuda" in states[rank] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states[rank]["cuda"])


def _buffer_shuffle(stream: Iterator, size: int, rng: random.Random) -> Iterator:
    buffer: list = []
    for item in stream:
        if len(buffer) < size:
            buffer.append(item)
            continue
        index = rng.randrange(size)
        buffer[index], item = item, buffer[index]
        yield item
    rng.shuffle(buffer)
    yield from buffer


class EpochLoader(DataLoader):
    """A DataLoader that tells its :class:`ClipStream` the epoch before each pass.

    Lightning calls ``set_epoch`` only on samplers, which an IterableDataset does not have; the
    epoch comes from ``epoch_source`` (the trainer's current epoch) or counts passes. With
    ``persistent_workers`` the stream keeps its epoch in shared memory, so the workers, started
    once per run, see it change.

    Exact resume: with ``progress_source`` (the run's count of trained batches, restored on resume:
    Lightning's total; the loader notes it when a pass begins), the loader is stateful. Lightning
    stores :meth:`state_dict` in each checkpoint and hands it to :meth:`load_state_dict` when a run
    resumes. It holds the epoch, the batches of the pass trained on, and on every rank torch's
    random state and each reader's position (the ``stream_position`` of the last example trained
    on, see :class:`ClipStream`). The resumed pass starts each reader after its position, reading
    the samples before it without decoding them, and the first new batch meets the random state the
    interrupted run had there, so the noise the steps draw is the same too. A checkpoint after a
    pass's last batch resumes with the next epoch's pass from its start (``pass_done``), whether
    Lightning asks for that pass at once or finishes the saved one first.

    Even steps over ranks (a stream with :attr:`ClipStream.uneven_ranks`): with ``any_rank``
    (``any_rank(flag)``: whether ``flag`` holds on any rank, a collective every rank calls at the
    same step) the loader asks before each batch whether any rank still has one, and while one
    has, a rank that is out yields a copy of its last real batch. Every batch then carries
    ``batch["padding"]`` bool ``(B,)`` (:mod:`drivelaw.data.padding`).
    """

    def __init__(
        self,
        dataset: ClipStream,
        *args,
        epoch_source: Callable[[], int] | None = None,
        progress_source: Callable[[], int] | None = None,
        any_rank: Callable[[bool], bool] | None = None,
        **kwargs,
    ) -> None:
        super().__init__(dataset, *args, **kwargs)
        if getattr(dataset, "uneven_ranks", False) and any_rank is None:
            raise ValueError(
                "this stream's ranks each read their share once (a scored split on several ranks), so their batch counts "
                "differ: give EpochLoader any_rank (a max all-reduce of a flag) to even them, or the ranks wait on each other"
            )
        self._any_rank = any_rank
        if self.persistent_workers:
            dataset.share_epoch()
        if self.num_workers > 0:
            dataset.share_skips()
        self._epoch_source = epoch_source
        self._progress_source = progress_source
        dataset.track_positions = progress_source is not None
        self._resume: dict | None = None
        self._passes = 0
        self._positions: list[torch.Tensor] = []  # per batch of this pass: its last example's stream_position
        self._pass_done = False  # every batch of this pass fetched
        self._count_before_pass = 0  # progress_source's count less the batches of this pass trained before it began
        self._resumed_from: tuple[int, dict, int] = (0, {}, 0)  # before _positions[0]: batches trained, the readers' positions, the next reader

    def __iter__(self):
        epoch = self._epoch_source() if self._epoch_source is not None else self._passes
        self.dataset.set_epoch(epoch)
        self._passes += 1
        if self.dataset.skips.ledger.shared:
            self.dataset.skips.ledger.reset()
        resume, self._resume = self._resume, None
        if resume is not None and resume.get("pass_done") and epoch == resume["epoch"] - 1:
            # Saved after its pass's last batch, resumed where Lightning finishes that pass first (a
            # checkpoint of on_train_epoch_end): nothing is left of it; the next pass takes the resume.
            self._resume, self._pass_done = resume, True
            return iter(())
        if resume is not None and resume["epoch"] != epoch:
            resume = None  # the checkpoint ended its pass: this one starts from the beginning
        if resume is not None and "positions" in resume and resume.get("readers", self._readers()) != self._readers():
            log.warning(
                "resuming on %d rank(s) x %d DataLoader worker(s), saved on %d x %d: the readers' positions do not apply, so "
                "this pass reads and drops its first %d batches instead (the same count, not the same samples)",
                *self._readers(), *resume["readers"], resume["batches"],
            )  # fmt: skip
            resume = {key: value for key, value in resume.items() if key != "positions"}
        self._positions, self._resumed_from, self._pass_done = [], (0, {}, 0), False
        self.dataset.set_rotation(0)
        if resume is not None and "positions" in resume:
            rank = default_rank()[0] if len(resume["positions"]) > 1 else 0
            # Whose turn it was: the loader takes batches from its workers in turn, passing over those
            # that are done, so the next batch is the next reader's after the last one trained on.
            # (Checkpoints before "next_readers" assumed that no reader was done yet.)
            workers = max(self.num_workers, 1)
            next_reader = resume["next_readers"][rank] if "next_readers" in resume else resume["batches"] % workers
            self.dataset.set_rotation(next_reader)
            self.dataset.resume_positions = dict(resume["positions"][rank])  # the readers start after these
            self._resumed_from = (resume["batches"], dict(resume["positions"][rank]), next_reader)
        if self._progress_source is not None:
            self._count_before_pass = int(self._progress_source()) - self._resumed_from[0]
        batches = super().__iter__()
        if self.num_workers > 0:  # the workers hold their copies now; workers started later must not resume
            self.dataset.resume_positions = None
        if self._any_rank is not None:
            batches = self._evened(batches)
        return self._checked(batches, resume)

    def _evened(self, batches: Iterator[dict]) -> Iterator[dict]:
        """``batches`` marked real, then padding copies of the last one while another rank still
        has real batches: every rank yields as many. Every rank calls ``any_rank`` once per batch
        and once at the end (twice at the first batch), so the collectives pair up."""
        batches, last = iter(batches), None
        while True:
            batch = next(batches, None)
            if not self._any_rank(batch is not None):
                return  # every rank is out: the pass ends on all of them at this step
            if last is None and self._any_rank(batch is None):
                raise ConfigError(self._no_batch_text(batch is None))
            if batch is not None:
                last = dict(marked(batch, padding=False))  # its entries as yielded: a step may add some (features)
                yield batch
            else:
                yield marked(copied(last), padding=True)  # a copy each time: steps may change the batch dict

    def _no_batch_text(self, here: bool) -> str:
        rank, world_size = self.dataset.rank, self.dataset.world_size
        who = f"rank {rank}" if here else "another rank"
        return (
            f"{who} of {world_size} has no example of this split ({len(self.dataset.urls)} shard(s), {self.dataset.urls[0]} "
            f"...), so it has no batch to run the other ranks' steps with: run on fewer ranks (--trainer.devices) or "
            "split the data into more shards"
        )

    def _checked(self, batches: Iterator, resume: dict | None = None):
        """The pass's batches (after those a resumed run trained on), then the stop decision on the
        whole pass's counts (all workers)."""
        # A checkpoint without reader positions (older drivelaw): read and drop the trained batches.
        skip = resume["batches"] if resume is not None and "positions" not in resume else 0
        resumed_at = dict(self._resumed_from[1])
        for index, batch in enumerate(batches):
            if isinstance(batch, dict) and "stream_position" in batch:
                self._positions.append(batch["stream_position"][-1].clone())
                reader, _, _, ordinal = self._positions[-1].tolist()[:4]
                if ordinal <= resumed_at.pop(reader, (0, 0, -1))[2]:
                    raise RuntimeError(
                        f"resuming: reader {reader} yielded its example {ordinal} again, so its position did not "
                        "reach the DataLoader worker (were the workers started before the checkpoint was loaded?)"
                    )
            if index < skip:
                continue
            if index == skip and resume is not None:
                set_random_state(resume["random_states"])
            yield batch
        self._pass_done = True
        self.dataset.skips.check()

    # -- exact resume (Lightning's stateful-loader protocol) ---------------------------------

    def _readers(self) -> list[int]:
        """``[world size, DataLoader workers]``: the layout the readers' positions belong to."""
        return [default_rank()[1], max(self.num_workers, 1)]

    def state_dict(self) -> dict:
        if self._progress_source is None:
            return {}
        trained = int(self._progress_source()) - self._count_before_pass  # batches of this pass trained
        before, positions, next_reader = self._resumed_from[0], dict(self._resumed_from[1]), self._resumed_from[2]
        if self._pass_done and trained - before == len(self._positions):
            # All of the pass trained: a resume starts the next epoch's pass, from its beginning.
            return {"epoch": self.dataset.epoch + 1, "pass_done": True, "batches": 0, "readers": self._readers(),
                    "random_states": random_states()}  # fmt: skip
        # Only the batches trained on: Lightning has fetched one more than it trained.
        for reader, *position in (p.tolist() for p in self._positions[: trained - before]):
            positions[reader] = tuple(position)  # a reader's batches come in order: the last one counts
            next_reader = (reader + 1) % max(self.num_workers, 1)
        return {"epoch": self.dataset.epoch, "batches": trained, "positions": gathered(positions),
                "next_readers": gathered(next_reader), "readers": self._readers(), "random_states": random_states()}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self._resume = dict(state) if state else None

    def shutdown_workers(self) -> None:
        """Stop the persistent workers now; the next pass starts new ones. Lightning does this at
        the end of each loop. Outside it (a notebook, a script) call it when done with the loader:
        a loader left to the cyclic garbage collector keeps each worker ~5 s (torch's worker status
        interval) before it exits, because its index queues are closed before the stop signal."""
        iterator = getattr(self, "_iterator", None)
        if iterator is not None and hasattr(iterator, "_shutdown_workers"):
            iterator._shutdown_workers()
        self._iterator = None
