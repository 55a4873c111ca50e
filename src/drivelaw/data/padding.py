"""Padding rows: the copies that even the ranks' step counts in an exact evaluation on several ranks.

In ``test``, ``validate``, ``predict`` and ``cache-features`` on several ranks every reader reads
its shards once (:mod:`drivelaw.data.pipeline`), so the ranks' batch counts differ; the loader
(:class:`~drivelaw.data.pipeline.EpochLoader` with ``any_rank``) evens them: a rank that is out of
batches while another still has some yields copies of its last real batch. Every batch of such a
loader carries ``batch["padding"]``, bool ``(B,)``: True for the rows of such a copy.

The forward passes run on the whole batch (under FSDP2 every rank must run the same ones); what
is counted, logged or written takes the real rows only (:func:`real_part`, :func:`real_count`).
A batch without the key (one process, training) is all real.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

PADDING = "padding"
"""The batch entry that marks padding rows: bool ``(B,)``."""


def batch_rows(batch: Mapping) -> int:
    """B: the rows of a collated batch (its keys, else its first tensor's rows)."""
    if "key" in batch:
        return len(batch["key"])
    return next(value.shape[0] for value in batch.values() if isinstance(value, torch.Tensor) and value.dim() > 0)


def real_rows(batch: Mapping) -> torch.Tensor | None:
    """Bool ``(B,)``, True for the rows that are samples of the split; None when the batch has no
    padding mark (all its rows are real)."""
    padding = batch.get(PADDING) if isinstance(batch, Mapping) else None
    return None if padding is None else ~padding.bool()


def real_count(batch: Mapping) -> int:
    """How many rows of ``batch`` are samples of the split (all of them without a padding mark)."""
    rows = real_rows(batch)
    return batch_rows(batch) if rows is None else int(rows.sum())


def real_values(batch: Mapping, *values: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``values`` (tensors of the batch's B rows: a plan, a target) at the batch's real rows; as
    they are when it has no padding mark."""
    rows = real_rows(batch)
    return values if rows is None else tuple(value[rows.to(value.device)] for value in values)


def take_rows(batch: Mapping, rows: torch.Tensor) -> dict:
    """``batch`` restricted to ``rows`` (bool ``(B,)``): the tensors with B rows and the lists and
    tuples of B entries are indexed; any other value (an ``fps`` number, a list of levels) is kept."""
    size, keep = rows.shape[0], rows.bool()
    picked = keep.nonzero().flatten().tolist()
    out = {}
    for name, value in batch.items():
        if isinstance(value, torch.Tensor) and value.dim() > 0 and value.shape[0] == size:
            out[name] = value[keep.to(value.device)]
        elif isinstance(value, (list, tuple)) and len(value) == size:
            out[name] = type(value)(value[index] for index in picked)
        else:
            out[name] = value
    return out


def real_part(batch: Mapping) -> Mapping:
    """The real rows of ``batch`` (:func:`take_rows`); ``batch`` itself when it has no padding mark."""
    rows = real_rows(batch)
    return batch if rows is None else take_rows(batch, rows)


def batch_weight(batch: Mapping) -> int:
    """The weight of a mean over the whole batch (a flow loss, a PSNR) in an epoch's mean: B when
    every row is real, 0 (do not log it) when every row is padding. The loader pads whole batches;
    a batch with both kinds of rows is refused, since its mean would count the padding rows."""
    rows = real_rows(batch)
    if rows is None or bool(rows.all()):
        return batch_rows(batch)
    if not bool(rows.any()):
        return 0
    raise ValueError(
        f"a batch with {int(rows.sum())} real and {int((~rows).sum())} padding rows: a mean over the whole batch would "
        "count the padding; compute the value per row and average the real rows"
    )


def marked(batch: dict, padding: bool) -> dict:
    """``batch`` with ``padding`` set on every row (``batch["padding"]`` bool ``(B,)``)."""
    batch[PADDING] = torch.full((batch_rows(batch),), padding, dtype=torch.bool)
    return batch


def copied(value):
    """A copy of a collated batch (or any of its values) sharing no tensor storage with it: a
    batch may live in a DataLoader worker's shared-memory slot that is written over once freed
    (:mod:`drivelaw.data.worker_batches`)."""
    if isinstance(value, torch.Tensor):
        return value.clone()
    if isinstance(value, Mapping):
        return {name: copied(item) for name, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(copied(item) for item in value)
    return value
