"""Moving batches from DataLoader workers to the training process without per-batch shared memory.

torch's DataLoader collates each batch in the worker into newly allocated shared memory, one
segment per tensor, and passes each segment's file descriptor to the training process, which
maps it. For uint8 video batches (10 MB at 4 x 25 x 256 x 128, 1 GB at 4 x 121 x 1280 x 704)
the kernel zeroes and maps every page anew, and the small tensors (ego rows, commands) pay the
same fixed costs: together a fifth of a worker's time per clip on 2 cores. :class:`WorkerCollate`
instead

- stacks the frame entries into ``slots`` buffers per worker and entry, allocated once and
  written over and over. A buffer's descriptor crosses to the training process only the first
  time; later batches name the slot, and the training process reads the mapping it keeps.
- sends tensors of up to :data:`INLINE_BYTES` inside the pickled batch, with no shared memory.

A slot is busy from the moment a worker fills it until the training process has dropped the last
reference to the tensor it received (or to any view of it): that tensor's storage holds the
array whose finalizer marks the slot free again, in a flag array both processes share. When all
of a worker's slots are held (a consumer that keeps batches, such as ``list(loader)``), the
worker stacks into fresh shared memory as ``default_collate`` does: keeping batches is slower,
never a deadlock nor a batch overwritten under its reader.
"""

from __future__ import annotations

import multiprocessing
import os
import uuid
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils.data import get_worker_info

INLINE_BYTES = 256 * 1024
"""Tensors up to this size travel inside the pickled batch (a copy) rather than in shared memory
(a segment, a descriptor and a mapping per tensor, whatever its size)."""


@dataclass
class _Rings:
    """The training process's side of one :class:`WorkerCollate`."""

    free: object
    """Shared flags, one per (worker, entry, slot): 1 when the training process holds no view of it."""
    mapped: dict[int, np.ndarray] = field(default_factory=dict)
    """Slot buffers as mapped here, by flag index."""
    reused: int = 0
    """Frame entries received in a slot."""
    fresh: int = 0
    """Frame entries received in fresh memory because all of their worker's slots were held."""


_RINGS: dict[str, _Rings] = {}
"""The :class:`_Rings` of each WorkerCollate made in this process, by token: a batch unpickled
here finds its slots by the token it carries."""


class WorkerCollate:
    """``collate_fn`` that collates with ``collate`` and, in a DataLoader worker, moves the result
    as the module docstring says; in the main process (``num_workers=0``) it is just ``collate``.

    Build it in the main process, before the workers start, with the loader's ``num_workers``.
    ``slots`` per worker should cover the loader's ``prefetch_factor`` (the batches a worker has
    in flight) plus the batches the consumer holds at once, usually 2 (the current one and the
    one Lightning fetched ahead).
    """

    def __init__(self, collate: Callable[[list[dict]], dict], frame_keys: Sequence[str], num_workers: int, slots: int) -> None:
        if num_workers < 1 or slots < 1:
            raise ValueError(f"WorkerCollate needs num_workers >= 1 and slots >= 1, got {num_workers} and {slots}")
        self.collate = collate
        self.frame_keys = tuple(frame_keys)
        self.slots = slots
        self.token = uuid.uuid4().hex
        self._owner = os.getpid()
        _RINGS[self.token] = _Rings(multiprocessing.RawArray("b", [1] * (num_workers * len(self.frame_keys) * slots)))
        self._free = _RINGS[self.token].free  # travels to spawned workers with the collate
        self._buffers: dict[int, torch.Tensor] = {}  # worker-local: flag index -> slot buffer
        self._sent: set[int] = set()  # worker-local: slots whose buffer the training process has

    def stats(self) -> dict[str, int]:
        """Frame entries the training process received so far in a reused slot and in fresh memory."""
        rings = _RINGS[self.token]
        return {"reused": rings.reused, "fresh": rings.fresh}

    def __del__(self) -> None:
        if os.getpid() == getattr(self, "_owner", None):
            _RINGS.pop(self.token, None)  # batches still held keep their own references

    def __call__(self, batch: list[dict]) -> dict:
        info = get_worker_info()
        if info is None:
            return self.collate(batch)
        frames = [key for key in self.frame_keys if isinstance(batch[0].get(key), torch.Tensor)]
        out = self.collate([{name: value for name, value in example.items() if name not in frames} for example in batch])
        for name, value in out.items():
            if isinstance(value, torch.Tensor) and value.nbytes <= INLINE_BYTES:
                out[name] = _Inline(value.numpy())
        for key in frames:
            first = (info.id * len(self.frame_keys) + self.frame_keys.index(key)) * self.slots
            out[key] = self._stack([example[key] for example in batch], range(first, first + self.slots))
        return out

    def _stack(self, values: list[torch.Tensor], indices: range) -> _Slot:
        shape, dtype = (len(values), *values[0].shape), values[0].dtype
        for index in indices:
            if not self._free[index]:
                continue
            buffer = self._buffers.get(index)
            if buffer is None or buffer.dtype != dtype or buffer.shape[1:] != shape[1:] or len(buffer) < len(values):
                buffer = self._buffers[index] = torch.empty(shape, dtype=dtype).share_memory_()
                self._sent.discard(index)
            self._free[index] = 0
            torch.stack(values, out=buffer[: len(values)])
            first_time = index not in self._sent
            self._sent.add(index)
            return _Slot(self.token, index, len(values), buffer if first_time else None)
        return _Slot(self.token, -1, len(values), torch.stack(values, out=torch.empty(shape, dtype=dtype).share_memory_()))


class _Inline:
    """A small tensor's values, pickled with the batch; a tensor again when unpickled."""

    def __init__(self, array: np.ndarray) -> None:
        self.array = array

    def __reduce__(self):
        return torch.from_numpy, (self.array,)


class _Slot:
    """A frame entry on its way to the training process, where it arrives as a plain tensor:
    rows ``[:length]`` of slot ``index`` (``buffer`` is the slot's buffer the first time it
    travels), or ``buffer`` itself for ``index`` -1 (fresh memory: every slot was held)."""

    def __init__(self, token: str, index: int, length: int, buffer: torch.Tensor | None) -> None:
        self.token, self.index, self.length, self.buffer = token, index, length, buffer

    def __reduce__(self):
        return _receive, (self.token, self.index, self.length, self.buffer)


def _receive(token: str, index: int, length: int, buffer: torch.Tensor | None) -> torch.Tensor:
    """Unpickling in the training process (every batch is unpickled here, in order, even those a
    new epoch's reset drops, so each slot's buffer is seen before any batch that only names it)."""
    rings = _RINGS.get(token)
    if rings is None:  # not the process that built the collate
        if buffer is None:
            raise RuntimeError("this batch names a buffer slot of another process's DataLoader; only that process can read it")
        return buffer[:length]
    if index < 0:
        rings.fresh += 1
        return buffer
    if buffer is not None:
        rings.mapped[index] = buffer.numpy()
    rings.reused += 1
    rows = rings.mapped[index][:length]  # a new array object per batch, whose death frees the slot
    weakref.finalize(rows, _release, rings.free, index).atexit = False
    return torch.from_numpy(rows)


def _release(free, index: int) -> None:
    free[index] = 1
