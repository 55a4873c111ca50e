"""``drivelaw data inspect``: validate shards against ``drivelaw.clip/1`` before anyone trains on them.

Every sample is parsed and its mp4 fully decoded (frame count and size checked against the
json), and a shard with an index (``<shard>.tar.index.json``) must hold its indexed sample count
and checksum. The report counts good clips per (source, split) and lists every bad shard and key
with the reason; the command exits non-zero when anything is bad.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from tqdm.auto import tqdm

from drivelaw.data.clip import parse_clip
from drivelaw.data.pipeline import expand_shards, read_shard
from drivelaw.data.shard_index import file_sha256, read_index
from drivelaw.data.skips import DATA_ERRORS

KNOWN_KEYS = {"__key__", "__url__", "__local_path__", "mp4", "json", "ego.npy", "agents.npy", "map.json"}


@dataclass
class InspectReport:
    good: Counter = field(default_factory=Counter)
    """Good clips per (source, split)."""
    frames: Counter = field(default_factory=Counter)
    """Frames of good clips per (source, split)."""
    problems: list[tuple[str, str, str]] = field(default_factory=list)
    """(shard, key, reason) of every bad sample or unreadable shard."""
    shards: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def format(self) -> str:
        lines = [f"{self.shards} shard(s), {sum(self.good.values())} good clip(s), {len(self.problems)} problem(s)"]
        for (source, split), count in sorted(self.good.items()):
            lines.append(f"  {source:>12} {split:>5}: {count} clips, {self.frames[(source, split)]} frames")
        for shard, key, reason in self.problems:
            lines.append(f"  BAD {shard} key={key}: {reason}")
        return "\n".join(lines)


def inspect_sample(sample: dict) -> tuple[str, str, int]:
    """Validate one raw sample fully; returns (source, split, frames) or raises a data error."""
    clip = parse_clip(sample)
    unknown = set(sample) - KNOWN_KEYS
    if unknown:
        raise ValueError(f"unknown keys {sorted(unknown)} (drivelaw.clip/1 has {sorted(KNOWN_KEYS - {'__key__', '__url__', '__local_path__'})})")
    frames = clip.frames()
    return clip.meta["source"], clip.meta["split"], len(frames)


def inspect_shards(patterns: list[str], progress: bool = True) -> InspectReport:
    report = InspectReport()
    urls = expand_shards(patterns)
    report.shards = len(urls)
    for url in tqdm(urls, desc="inspect", unit="shard", disable=not progress):
        for sample, failure in read_shard(url):
            if failure is not None:
                report.problems.append((url, "-", str(failure)))
                continue
            try:
                source, split, num_frames = inspect_sample(sample)
            except DATA_ERRORS as exn:
                report.problems.append((url, sample.get("__key__", "?"), f"{type(exn).__name__}: {exn}"))
                continue
            report.good[(source, split)] += 1
            report.frames[(source, split)] += num_frames
        index = read_index(url)
        if index is not None and file_sha256(url) != index["sha256"]:
            report.problems.append((url, "-", "shard differs from its index (sha256): copy it again, or run "
                                    "`drivelaw data index --overwrite` if it was changed on purpose"))
    return report
