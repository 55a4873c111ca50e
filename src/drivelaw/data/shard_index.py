"""Shard indexes: each shard's sample count and checksum, in a small JSON file beside it.

``<name>.tar`` gets ``<name>.tar.index.json``: ``{"schema": "drivelaw.shard-index/1", "samples":
N, "sha256": "...", "bytes": B}``. Every :class:`~drivelaw.data.writer.ShardSink` writes one when it
finishes a shard (before the shard gets its final name, so a finished shard always has its
index); ``drivelaw data index DIR`` writes them for shards written by someone else.

Readers use the count: when a shard cannot be read to its end (a truncated copy, garbage bytes),
the samples it lost are ``samples`` minus those read, each one counted as a skip, so the skipped
fraction says how much data is really gone. A shard without an index still reads; its failure
counts as one skip, as no count says more.

An index goes stale when its shard is written again (a re-conversion, a copy from elsewhere) and
the index is not: its ``bytes`` then differ from the file's. A shard that is shorter or longer
than its index but still ends as a whole tar does (with the end-of-archive blocks) was written
again, not damaged, so its index is ignored with a warning and ``drivelaw data index`` rewrites it;
a shard that ends mid-member is a damaged copy, and its index counts what it lost.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

from webdataset.tariterators import tarfile_samples

SCHEMA = "drivelaw.shard-index/1"
SUFFIX = ".index.json"
TAR_BLOCK = 512

log = logging.getLogger("drivelaw.data")
_warned_stale: set[str] = set()


def index_path(shard: str | os.PathLike) -> Path:
    return Path(f"{shard}{SUFFIX}")


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def write_atomically(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file, fsynced before the rename."""
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def write_index(shard: str | os.PathLike, samples: int, data_path: str | os.PathLike | None = None) -> dict:
    """Write the index of ``shard`` (its bytes read from ``data_path``, default the shard itself)."""
    data_path = data_path or shard
    record = {"schema": SCHEMA, "samples": int(samples), "sha256": file_sha256(data_path), "bytes": os.path.getsize(data_path)}
    write_atomically(index_path(shard), json.dumps(record, indent=1).encode())
    return record


def read_index(shard: str | os.PathLike) -> dict | None:
    """The index of ``shard``, or None when it has none, an unreadable one, or a stale one (the
    shard was written again after it: module docstring); each counts as none."""
    try:
        record = json.loads(index_path(shard).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("schema") != SCHEMA or not isinstance(record.get("samples"), int):
        return None
    if is_stale(shard, record):
        if str(shard) not in _warned_stale:
            _warned_stale.add(str(shard))
            log.warning(
                "shard %s was written again after its index (the index says %s bytes, the file has %d): its samples are "
                "counted by reading it; `drivelaw data index %s` rewrites the index",
                shard, record["bytes"], os.path.getsize(shard), Path(shard).parent,
            )  # fmt: skip
        return None
    return record


def is_stale(shard: str | os.PathLike, record: dict) -> bool:
    """Whether ``record`` belongs to an earlier version of ``shard``: the sizes differ and the file
    still ends as a whole tar does (a size that is a multiple of 512 bytes, ending in two zero
    blocks), which a copy cut short almost never does."""
    size = os.path.getsize(shard)
    if not isinstance(record.get("bytes"), int) or record["bytes"] == size:
        return False
    if size < 2 * TAR_BLOCK or size % TAR_BLOCK:
        return False
    with open(shard, "rb") as handle:
        handle.seek(size - 2 * TAR_BLOCK)
        return not any(handle.read(2 * TAR_BLOCK))


def count_samples(shard: str | os.PathLike) -> int:
    """Samples in a readable tar (members grouped by key, as WebDataset reads them); raises on a bad tar."""
    return sum(1 for _ in tarfile_samples([{"url": str(shard)}]))


def split_samples(shards: list[str]) -> tuple[int, int]:
    """``(samples, unindexed)`` of ``shards``: the indexes' counts, and for each shard without an
    index its samples counted by reading it (``unindexed`` says how many were read)."""
    samples = unindexed = 0
    for shard in shards:
        index = read_index(shard)
        if index is None:
            samples, unindexed = samples + count_samples(shard), unindexed + 1
        else:
            samples += index["samples"]
    return samples, unindexed


def index_folder(folder: str | os.PathLike, overwrite: bool = False) -> tuple[list[Path], list[tuple[Path, str]]]:
    """Index every ``*.tar`` of ``folder`` without one or with a stale one (``overwrite``: all of
    them); returns the indexed shards and the ``(shard, reason)`` of those that could not be read to their end."""
    indexed, failed = [], []
    for shard in sorted(Path(folder).glob("*.tar")):
        if not overwrite and read_index(shard) is not None:
            continue
        try:
            samples = count_samples(shard)
        except Exception as error:  # noqa: BLE001 - any failure to read the tar is reported, not raised
            failed.append((shard, f"{type(error).__name__}: {error}"))
            continue
        write_index(shard, samples)
        indexed.append(shard)
    return indexed, failed
