"""Skip-and-count bookkeeping for bad samples.

A multi-day run must not die on one truncated tar, nor silently train on a dataset that is half
broken. Every skip is logged with its shard, key and reason and counted per shard; once the
skipped fraction passes ``max_skip_fraction`` (after at least ``min_samples`` have been seen, and
always at the end of an epoch) :class:`TooManyBadSamples` stops the run naming the worst shard.
The counts of all DataLoader workers of a stream go into one :class:`SkipLedger`, so the
fraction and the worst shard are those of the whole rank; ``drivelaw.callbacks.SkipReport`` sums
the ledgers over ranks at each epoch's end, logs them and writes ``<run>/skipped.json``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import tarfile
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from drivelaw.data.schema import SchemaError
from drivelaw.data.video_codec import VideoDecodeError

log = logging.getLogger("drivelaw.data")

# What bad *data* raises. Anything else (TypeError, AttributeError, ...) is a bug and propagates.
DATA_ERRORS = (
    SchemaError,
    VideoDecodeError,
    ValueError,
    KeyError,
    OSError,
    EOFError,
    tarfile.TarError,
    json.JSONDecodeError,
)


class TooManyBadSamples(RuntimeError):
    """The skipped fraction exceeded ``max_skip_fraction``."""


RESUMED_REASON = "before resume"
"""The kind of the samples a resumed pass knows only by their count: those the interrupted pass's
transform rejected before its checkpoint (the resumed pass does not decode them again)."""

REASON_KINDS = ("unreadable tar", "shard ends early", "SchemaError", "VideoDecodeError", "KeyError", "ValueError", "OSError",
                RESUMED_REASON, "other")  # fmt: skip
"""The kinds skips are summed by (a reason's text before its first colon; anything else is ``other``)."""


def reason_kind(reason: str) -> str:
    kind = reason.split(":")[0].split(" (")[0]
    return kind if kind in REASON_KINDS else "other"


class SkipLedger:
    """Good and bad sample counts of every reader of one stream on this rank: all DataLoader
    workers add into one array, in shared memory once :meth:`share` was called before they
    started, so the stop decision uses the rank's whole fraction and names the truly worst shard.

    Layout of the int64 counts: ``[seen, skipped, per shard (len(shards)), per reason kind]``.
    """

    def __init__(self, shards: list[str]) -> None:
        self.shards = list(shards)
        self._shard_index = {shard: i for i, shard in enumerate(self.shards)}
        self._local = np.zeros(2 + len(self.shards) + len(REASON_KINDS), np.int64)
        self._shared = None

    def share(self) -> None:
        if self._shared is None:
            self._shared = multiprocessing.Array("q", len(self._local))  # with a lock

    @property
    def shared(self) -> bool:
        return self._shared is not None

    def counts(self) -> np.ndarray:
        """The live counts (a view of the shared memory when shared)."""
        return self._local if self._shared is None else np.frombuffer(self._shared.get_obj(), dtype=np.int64)

    def _lock(self):
        return contextlib.nullcontext() if self._shared is None else self._shared.get_lock()

    def add(self, seen: int, skipped: int = 0, shard: str | None = None, reason: str | None = None) -> None:
        with self._lock():
            counts = self.counts()
            counts[0] += seen
            counts[1] += skipped
            if skipped and shard is not None and shard in self._shard_index:
                counts[2 + self._shard_index[shard]] += skipped
            if skipped and reason is not None:
                counts[2 + len(self.shards) + REASON_KINDS.index(reason_kind(reason))] += skipped

    def reset(self) -> None:
        with self._lock():
            self.counts()[:] = 0

    def snapshot(self) -> np.ndarray:
        with self._lock():
            return self.counts().copy()

    def unpack(self, counts: np.ndarray | None = None) -> dict:
        """``seen``, ``skipped``, ``per_shard`` and ``reasons`` (non-zero entries) of ``counts``
        (default: the live ones); ``counts`` may be a sum over ranks."""
        counts = self.snapshot() if counts is None else counts
        n = len(self.shards)
        per_shard = {shard: int(c) for shard, c in zip(self.shards, counts[2 : 2 + n]) if c}
        reasons = {kind: int(c) for kind, c in zip(REASON_KINDS, counts[2 + n :]) if c}
        return {"seen": int(counts[0]), "skipped": int(counts[1]), "per_shard": per_shard, "reasons": reasons}


def too_many_bad_samples(summary: dict, max_skip_fraction: float, where: str = "") -> TooManyBadSamples | None:
    """The error to stop with when ``summary``'s skipped fraction is over ``max_skip_fraction``."""
    seen, skipped = summary["seen"], summary["skipped"]
    if not skipped or skipped / max(seen, 1) <= max_skip_fraction:
        return None
    worst, count = max(summary["per_shard"].items(), key=lambda item: item[1]) if summary["per_shard"] else ("?", skipped)
    return TooManyBadSamples(
        f"{skipped} of {seen} samples{where} were bad ({skipped / seen:.1%} > max_skip_fraction="
        f"{max_skip_fraction}); worst shard: {worst} ({count} bad). Run `drivelaw data inspect "
        f"{worst}` to see why, or raise max_skip_fraction."
    )


@dataclass
class SkipCounter:
    """Counts good and skipped samples of one stream into its :class:`SkipLedger` (shared by the
    stream's DataLoader workers) and stops the run past ``max_skip_fraction``."""

    max_skip_fraction: float = 0.1
    """Stop when more than this fraction of samples was skipped."""
    min_samples: int = 50
    """Judge the fraction mid-epoch only after this many samples (always at the end)."""
    ledger: SkipLedger = field(default_factory=lambda: SkipLedger([]))
    collective: bool = False
    """Another judge stops the run on the counts of all ranks (``SkipReport`` on several ranks):
    this rank's :meth:`check` only warns, for a rank that raised alone would leave the others
    waiting in their next collective."""
    _warned: bool = field(default=False, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.max_skip_fraction <= 1.0:
            raise ValueError(f"max_skip_fraction must be in [0, 1], got {self.max_skip_fraction}")

    def ok(self) -> None:
        self.ledger.add(1)

    def skip(self, shard: str, key: str | None, reason: str, count: int = 1) -> None:
        """Count ``count`` bad samples of ``shard`` (more than one: the samples a shard lost at once)."""
        self.ledger.add(count, count, shard, reason)
        if count == 1:
            log.warning("skipped sample: shard=%s key=%s reason=%s", shard, key, reason)
        else:
            log.warning("skipped %d samples: shard=%s reason=%s", count, shard, reason)
        if self.seen >= self.min_samples:
            self.check()

    @property
    def seen(self) -> int:
        return int(self.ledger.counts()[0])

    @property
    def skipped(self) -> int:
        return int(self.ledger.counts()[1])

    @property
    def per_shard(self) -> Counter:
        return Counter(self.ledger.unpack()["per_shard"])

    @property
    def reasons(self) -> Counter:
        return Counter(self.ledger.unpack()["reasons"])

    @property
    def fraction(self) -> float:
        return self.skipped / self.seen if self.seen else 0.0

    def check(self) -> None:
        """Raise :class:`TooManyBadSamples` when the skipped fraction is over the limit (warn once
        instead when :attr:`collective`)."""
        error = too_many_bad_samples(self.ledger.unpack(), self.max_skip_fraction, where=" on this rank" if self.collective else "")
        if error is None:
            return
        if not self.collective:
            raise error
        if not self._warned:
            self._warned = True
            log.warning("%s The run stops when the fraction over all ranks passes the limit too.", error)

    def summary(self) -> dict:
        return self.ledger.unpack()
