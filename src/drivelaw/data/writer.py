"""Writing ``drivelaw.clip/1`` shards atomically.

Each shard is written to ``<name>.tar.tmp``, fsynced, indexed (``<name>.tar.index.json``: its
sample count and checksum, see :mod:`drivelaw.data.shard_index`) and renamed when it is complete,
so an interrupted job never leaves a partial shard that looks finished, a rerun can skip finished
shards, and a reader of a shard damaged later knows how many samples it lost.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from webdataset import TarWriter

from drivelaw.data.schema import encode_json, encode_npy, shard_name
from drivelaw.data.shard_index import write_index


def encode_clip_sample(
    key: str,
    meta: dict,
    mp4: bytes,
    ego: np.ndarray | None = None,
    agents: np.ndarray | None = None,
    map_data: dict | None = None,
) -> dict:
    """A WebDataset sample dict (key suffix -> bytes) for one clip."""
    if "." in key:
        raise ValueError(f"sample key {key!r} must not contain '.' (WebDataset splits key and suffix there)")
    sample = {"__key__": key, "mp4": mp4, "json": encode_json(meta)}
    if ego is not None:
        sample["ego.npy"] = encode_npy(ego.astype(np.float32))
    if agents is not None:
        sample["agents.npy"] = encode_npy(agents.astype(np.float32))
    if map_data is not None:
        sample["map.json"] = encode_json(map_data)
    return sample


def tar_writer(target) -> TarWriter:
    """A WebDataset tar writer (path or binary file object) that writes the same bytes for the same samples.

    mtime 0 and no encoder make it deterministic. The mtime is an int on purpose: a float one
    (``0.0``) makes ``tarfile`` add a PAX header to every member, which doubles the header
    parsing of every read (a tenth of a video loader worker's time per clip).
    """
    return TarWriter(target, encoder=False, mtime=0)


class ShardSink:
    """Writes samples into ``<out>/<split>-<source>-%06d.tar``, ``max_count`` samples per shard."""

    def __init__(self, out_dir: str | os.PathLike, split: str, source: str, max_count: int = 100, start_index: int = 0):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.pattern = shard_name(split, source)
        self.max_count = max_count
        self.index = start_index
        self.count = 0
        self._writer: TarWriter | None = None
        self._tmp: Path | None = None
        self.written: list[Path] = []

    def path_for(self, index: int) -> Path:
        return self.out_dir / (self.pattern % index)

    def write(self, sample: dict) -> None:
        if self._writer is None:
            self._tmp = self.path_for(self.index).with_suffix(".tar.tmp")
            self._writer = tar_writer(str(self._tmp))
        self._writer.write(sample)
        self.count += 1
        if self.count >= self.max_count:
            self._finish()

    def _finish(self) -> None:
        if self._writer is None:
            return
        self._writer.close()
        with open(self._tmp, "rb+") as handle:  # on disk before it gets its final name
            os.fsync(handle.fileno())
        final = self.path_for(self.index)
        write_index(final, self.count, data_path=self._tmp)
        os.replace(self._tmp, final)
        self.written.append(final)
        self._writer, self._tmp = None, None
        self.index += 1
        self.count = 0

    def close(self) -> list[Path]:
        self._finish()
        return self.written

    def abort(self) -> None:
        """Drop the unfinished shard (on error or interrupt)."""
        if self._writer is not None:
            self._writer.close()
            self._tmp.unlink(missing_ok=True)
            self._writer, self._tmp = None, None

    def __enter__(self) -> ShardSink:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
