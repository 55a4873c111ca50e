"""The shard-encoding run both modes of ``drivelaw preprocess`` share.

:mod:`drivelaw.commands.preprocess` (clip windows into ``drivelaw.latents/1``) and
:mod:`drivelaw.commands.preprocess_planning` (planning examples into
``drivelaw.planning-latents/1``) differ only in what they encode; this module holds the rest:
resolving the split's input shards (and refusing to mix with earlier output), reading clips in
order with their skip counts, encoding in batches under the chosen precision, and the loop that
writes, reports and returns the exit status.
"""

from __future__ import annotations

import argparse
import sys
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Iterable
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from drivelaw.data.pipeline import ClipStream, expand_shards
from drivelaw.data.skips import TooManyBadSamples
from drivelaw.data.writer import ShardSink
from drivelaw.errors import one_line, original_message

SKIPS_ITEM = "__skips__"


# ---------------------------------------------------------------------------------------------
# Errors and input shards
# ---------------------------------------------------------------------------------------------


def fail(message: str) -> int:
    """Print ``message`` as an error of ``drivelaw preprocess``; returns the exit status (2)."""
    print(f"drivelaw preprocess: {message}", file=sys.stderr)
    return 2


def _old_outputs(out: Path, split: str, source: str) -> list[Path]:
    """This split's shards (finished or ``.tar.tmp`` left by a killed run) already in ``out``."""
    return sorted(out.glob(f"{split}-{source}-*.tar")) + sorted(out.glob(f"{split}-{source}-*.tar.tmp"))


class UsageError(Exception):
    """A problem with the command's arguments or configs; the message says the fix."""


def split_urls(args: argparse.Namespace, datamodule, out: Path, source: str) -> list[str]:
    """The clip shards of ``args.split``, after refusing (or, with ``--overwrite``, deleting) this
    split's ``source`` shards already in ``out``; raises :class:`UsageError`."""
    old = _old_outputs(out, args.split, source)
    if old and not args.overwrite:
        raise UsageError(
            f"{out} already holds {len(old)} {args.split}-{source} shard file(s) (from an earlier or interrupted "
            "run); pass --overwrite to replace them, or choose another --out"
        )
    datamodule.prepare_data()
    # Only the chosen split is resolved: setup("fit") would also insist on the val shards.
    patterns = datamodule.split_shards(args.split)
    if not patterns:
        raise UsageError(f"the data config has no {args.split}_shards (set --data.init_args.{args.split}_shards)")
    urls = expand_shards(patterns)
    for path in old:  # --overwrite, once the configs are known to work
        path.unlink()
    return urls


# ---------------------------------------------------------------------------------------------
# Reading clips
# ---------------------------------------------------------------------------------------------


class ReportingClipStream(ClipStream):
    """A ClipStream whose every reader ends with ``{SKIPS_ITEM: skip summary}``, so that the counts of
    DataLoader worker processes reach the main process."""

    def __iter__(self):
        yield from super().__iter__()
        yield {SKIPS_ITEM: self.skips.summary()}


def _as_is(item):
    return item


def clip_loader(urls: list[str], view, datamodule, args: argparse.Namespace) -> torch.utils.data.DataLoader:
    """The clips of ``urls`` through ``view``, in order, decoded in ``--num-workers`` processes
    (default: the data config's), one item per clip; skip summaries arrive as items too."""
    stream = ReportingClipStream(urls, view, shuffle=False, max_skip_fraction=datamodule.max_skip_fraction)
    num_workers = datamodule.num_workers if args.num_workers is None else args.num_workers
    return torch.utils.data.DataLoader(stream, batch_size=None, num_workers=num_workers, collate_fn=_as_is)


# ---------------------------------------------------------------------------------------------
# Encoding and writing
# ---------------------------------------------------------------------------------------------


class BatchedEncoder(ABC):
    """Queues entries and encodes them ``batch_size`` at a time (``encode``, in subclasses), writing
    every sample to ``sink``; ``written`` counts them."""

    def __init__(self, sink: ShardSink, provenance: dict, batch_size: int, device: torch.device, precision: str):
        self.sink, self.provenance = sink, provenance
        self.batch_size, self.device, self.precision = batch_size, device, precision
        self.pending: list = []
        self.written = 0

    def add(self, entry) -> None:
        self.pending.append(entry)
        if len(self.pending) >= self.batch_size:
            self.flush()

    @torch.no_grad()
    def flush(self) -> None:
        if not self.pending:
            return
        batch, self.pending = self.pending, []
        autocast = torch.autocast(self.device.type, dtype=torch.bfloat16) if self.precision == "bf16-mixed" else nullcontext()
        with autocast:
            samples = self.encode(batch)
        for sample in samples:
            self.sink.write(sample)
            self.written += 1

    @abstractmethod
    def encode(self, batch: list) -> list[dict]:
        """The samples of a batch of entries (runs under the precision's autocast)."""

    @staticmethod
    def float16(*tensors: torch.Tensor | None) -> list[np.ndarray | None]:
        """The tensors as float16 numpy arrays (``None`` stays ``None``); raises when one overflows."""
        arrays = [None if t is None else t.float().cpu().numpy().astype(np.float16) for t in tensors]
        if not all(a is None or np.isfinite(a).all() for a in arrays):
            raise RuntimeError("latents or prompt embeddings overflow float16 (or are NaN); check the model's weights and --precision")
        return arrays


def run_encoding(loader, encoder, sink: ShardSink, out: Path, entries: Callable[[dict], Iterable], label: str) -> int:
    """Feed the ``entries(item)`` of every clip the loader yields to ``encoder`` (``add`` /
    ``flush`` / ``written``), which writes into ``sink``; shows progress, reports skips and sizes,
    and returns the exit status."""
    clips, skipped, reasons = 0, 0, Counter()
    try:
        with sink, tqdm(desc="preprocess", unit="clip", file=sys.stderr) as progress:
            for item in loader:
                if SKIPS_ITEM in item:
                    skipped += item[SKIPS_ITEM]["skipped"]
                    reasons.update(item[SKIPS_ITEM]["reasons"])
                    continue
                clips += 1
                for entry in entries(item):
                    encoder.add(entry)
                progress.update(1)
                progress.set_postfix(samples=encoder.written + len(encoder.pending), skipped=skipped)
            encoder.flush()
    except TooManyBadSamples as error:
        print(f"drivelaw preprocess: {one_line(original_message(error))}", file=sys.stderr)
        print(f"the {len(sink.written)} shard(s) finished so far stay in {out}; rerun with --overwrite", file=sys.stderr)
        return 1
    written = sink.written
    per_sample = sum(path.stat().st_size for path in written) / encoder.written if encoder.written else 0.0
    why = f" ({', '.join(f'{k}: {v}' for k, v in reasons.most_common())})" if skipped else ""
    print(f"clips: {clips} written, {skipped} skipped{why}")
    print(f"samples: {encoder.written} in {len(written)} shard(s), {per_sample:,.0f} bytes per sample")
    print(f"{label}: {out}")
    return 0 if encoder.written else 1
