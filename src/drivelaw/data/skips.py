"""Skip-and-count bookkeeping for bad samples.

A multi-day run must not die on one truncated tar, nor silently train on a dataset that is half
broken. Every skip is logged with its shard, key and reason and counted per shard; once the
skipped fraction passes ``max_skip_fraction`` (after at least ``min_samples`` have been seen, and
always at the end of an epoch) :class:`TooManyBadSamples` stops the run naming the worst shard.
"""

from __future__ import annotations

import json
import logging
import tarfile
from collections import Counter
from dataclasses import dataclass, field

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


@dataclass
class SkipCounter:
    """Counts good and skipped samples of one reader (one DataLoader worker)."""

    max_skip_fraction: float = 0.1
    """Stop when more than this fraction of samples was skipped."""
    min_samples: int = 50
    """Judge the fraction mid-epoch only after this many samples (always at the end)."""
    seen: int = 0
    skipped: int = 0
    per_shard: Counter = field(default_factory=Counter)
    reasons: Counter = field(default_factory=Counter)

    def __post_init__(self) -> None:
        if not 0.0 <= self.max_skip_fraction <= 1.0:
            raise ValueError(f"max_skip_fraction must be in [0, 1], got {self.max_skip_fraction}")

    def ok(self) -> None:
        self.seen += 1

    def skip(self, shard: str, key: str | None, reason: str, count: int = 1) -> None:
        """Count ``count`` bad samples of ``shard`` (more than one: the samples a shard lost at once)."""
        self.seen += count
        self.skipped += count
        self.per_shard[shard] += count
        self.reasons[reason.split(":")[0]] += count
        if count == 1:
            log.warning("skipped sample: shard=%s key=%s reason=%s", shard, key, reason)
        else:
            log.warning("skipped %d samples: shard=%s reason=%s", count, shard, reason)
        if self.seen >= self.min_samples:
            self.check()

    @property
    def fraction(self) -> float:
        return self.skipped / self.seen if self.seen else 0.0

    def check(self) -> None:
        """Raise :class:`TooManyBadSamples` when the skipped fraction is over the limit."""
        if self.skipped and self.fraction > self.max_skip_fraction:
            worst, count = self.per_shard.most_common(1)[0]
            raise TooManyBadSamples(
                f"{self.skipped} of {self.seen} samples were bad ({self.fraction:.1%} > max_skip_fraction="
                f"{self.max_skip_fraction}); worst shard: {worst} ({count} bad). Run `drivelaw data inspect "
                f"{worst}` to see why, or raise max_skip_fraction."
            )

    def summary(self) -> dict:
        return {"seen": self.seen, "skipped": self.skipped, "per_shard": dict(self.per_shard), "reasons": dict(self.reasons)}
