"""Streaming clip shards: shard lists, rank/worker splitting, deterministic shuffling, skip-and-count.

:class:`ClipStream` is a ``torch.utils.data.IterableDataset`` built on webdataset's tar reader
(``webdataset.tariterators.tarfile_samples``). Per epoch it

1. shuffles the shard list with ``Random((seed, epoch))`` (the same order on every rank),
2. gives shard ``i`` to global reader ``i % (world_size * num_workers)``, so the samples of
   different ranks and workers are disjoint,
3. reads the shards and shuffles their raw samples through a buffer seeded by ``(seed, epoch, reader)``,
4. applies ``transform`` (decoding happens here, inside the DataLoader worker).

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

import torch
from braceexpand import braceexpand
from torch.utils.data import DataLoader, IterableDataset, get_worker_info
from webdataset.tariterators import tarfile_samples

from drivelaw.data.shard_index import read_index
from drivelaw.data.skips import DATA_ERRORS, SkipCounter, SkipLedger

log = logging.getLogger("drivelaw.data")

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
    ) -> None:
        self.urls = expand_shards(shards)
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
        self.rank, self.world_size = default_rank()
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
        """Keep the epoch in shared memory, so persistent DataLoader workers (which hold their own
        copy of this stream for the whole run) see each new epoch. Call before the workers start."""
        if self._shared_epoch is None:
            self._shared_epoch = multiprocessing.Value("q", self._epoch, lock=False)

    def share_skips(self) -> None:
        """Count the skips of all DataLoader workers in one shared ledger (reset by the loader at
        each pass, not by each worker). Call before the workers start."""
        self.skips.ledger.share()

    def set_distributed(self, rank: int, world_size: int) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is outside world size {world_size}")
        self.rank, self.world_size = rank, world_size

    # -- iteration ------------------------------------------------------------------------------

    def shards_for_reader(self, worker: int, num_workers: int) -> list[str]:
        """The shards this (rank, worker) reads in the current epoch."""
        urls = list(self.urls)
        if self.shuffle:
            random.Random(f"{self.seed}-{self.epoch}").shuffle(urls)
        readers = self.world_size * num_workers
        reader = self.rank * num_workers + worker
        return urls[reader::readers]

    def _raw_samples(self, urls: list[str]) -> Iterator[tuple[str, dict]]:
        """``(url, raw sample)`` of ``urls`` in order; unreadable tar parts are skipped and counted."""
        for url in urls:
            for sample, failure in read_shard(url):
                if failure is not None and failure.lost:
                    self.skips.skip(url, None, failure.reason, count=failure.lost)
                elif failure is not None:
                    log.warning("shard %s: %s; every indexed sample was read", url, failure.reason)
                else:
                    yield url, sample

    def _transformed(self, raw: Iterator[tuple[str, dict]]) -> Iterator[dict]:
        for url, sample in raw:
            try:
                item = self.transform(sample, self.epoch)
            except DATA_ERRORS as exn:
                self.skips.skip(url, sample.get("__key__"), _error_text(exn))
                continue
            self.skips.ok()
            if self.expand_examples and isinstance(item, dict) and "examples" in item:
                yield from item["examples"]
            else:
                yield item

    def __iter__(self) -> Iterator[dict]:
        worker, num_workers = reader_index()
        if not self.skips.ledger.shared:
            self.skips.ledger.reset()  # a pass of its own; a shared ledger is reset by its loader
        raw = self._raw_samples(self.shards_for_reader(worker, num_workers))
        if self.shuffle and self.shuffle_buffer > 1:
            # Shuffle the samples as they are stored, before the transform decodes them: a buffer
            # of mp4 bytes is some 50x smaller than one of decoded clips (64 clips of 121 uint8 frames
            # at 1280x704 would hold 21 GB per worker), and each clip is batched while its frames
            # are still in the cache.
            raw = _buffer_shuffle(raw, self.shuffle_buffer, random.Random(f"{self.seed}-{self.epoch}-{self.rank}-{worker}"))
        yield from self._transformed(raw)
        if not self.skips.ledger.shared:  # a shared ledger is judged by its loader once every worker is done
            self.skips.check()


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
    """

    def __init__(self, dataset: ClipStream, *args, epoch_source: Callable[[], int] | None = None, **kwargs) -> None:
        super().__init__(dataset, *args, **kwargs)
        if self.persistent_workers:
            dataset.share_epoch()
        if self.num_workers > 0:
            dataset.share_skips()
        self._epoch_source = epoch_source
        self._passes = 0

    def __iter__(self):
        epoch = self._epoch_source() if self._epoch_source is not None else self._passes
        self.dataset.set_epoch(epoch)
        self._passes += 1
        if self.dataset.skips.ledger.shared:
            self.dataset.skips.ledger.reset()
        return self._checked(super().__iter__())

    def _checked(self, batches: Iterator):
        """The pass's batches, then the stop decision on the whole pass's counts (all workers)."""
        yield from batches
        self.dataset.skips.check()

    def shutdown_workers(self) -> None:
        """Stop the persistent workers now; the next pass starts new ones. Lightning does this at
        the end of each loop. Outside it (a notebook, a script) call it when done with the loader:
        a loader left to the cyclic garbage collector keeps each worker ~5 s (torch's worker status
        interval) before it exits, because its index queues are closed before the stop signal."""
        iterator = getattr(self, "_iterator", None)
        if iterator is not None and hasattr(iterator, "_shutdown_workers"):
            iterator._shutdown_workers()
        self._iterator = None
