"""Moving batches from DataLoader workers to the training process without per-batch shared memory.

torch's DataLoader collates each batch in the worker into newly allocated shared memory, one
segment per tensor, and passes each segment's file descriptor to the training process, which
maps it. For uint8 video batches (10 MB at 4 x 25 x 256 x 128, 1.3 GB at 4 x 121 x 1280 x 704)
the kernel zeroes and maps every page anew, and the small tensors (ego rows, commands) pay the
same fixed costs: together a fifth of a worker's time per clip on 2 cores. :class:`WorkerCollate`
instead

- keeps ``slots`` buffers per worker and frame entry, allocated once and written over and over.
  A view decodes each example's frames straight into a row of one (:func:`frame_destination`),
  so the batch needs no copy; otherwise the entries are stacked into one. A buffer's descriptor
  crosses to the training process only the first time; later batches name the slot, and the
  training process reads the mapping it keeps.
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


ARRIVALS = ("in place", "copied", "fresh")
"""How a frame entry reaches the training process: in a slot the view decoded into, in a slot
the entries were stacked into, or in fresh memory because all of the worker's slots were held."""


@dataclass
class _Rings:
    """The training process's side of one :class:`WorkerCollate`."""

    free: object
    """Shared flags, one per (worker, entry, slot): 1 when the training process holds no view of it."""
    mapped: dict[int, np.ndarray] = field(default_factory=dict)
    """Slot buffers as mapped here, by flag index."""
    received: dict[str, int] = field(default_factory=lambda: dict.fromkeys(ARRIVALS, 0))
    """Frame entries received so far, by how they came (see :data:`ARRIVALS`)."""


_RINGS: dict[str, _Rings] = {}
"""The :class:`_Rings` of each WorkerCollate made in this process, by token: a batch unpickled
here finds its slots by the token it carries."""


class WorkerCollate:
    """``collate_fn`` that collates with ``collate`` and, in a DataLoader worker, moves the result
    as the module docstring says; in the main process (``num_workers=0``) it is just ``collate``.

    Build it in the main process, before the workers start, with the loader's ``num_workers`` and
    ``batch_size``. ``slots`` per worker should cover the loader's ``prefetch_factor`` (the batches
    a worker has in flight) plus the consumer's batches from that worker: Lightning holds the
    current one and one fetched ahead, from two workers unless there is one. The slots stay
    allocated for the loader's life: ``slots x num_workers`` batches of frames in shared memory,
    about what torch's loader has in flight anyway. Pass :meth:`activate` as the loader's
    ``worker_init_fn`` to let views decode straight into the slots (:func:`frame_destination`).
    """

    def __init__(
        self, collate: Callable[[list[dict]], dict], frame_keys: Sequence[str], num_workers: int, slots: int, batch_size: int
    ) -> None:
        if num_workers < 1 or slots < 1 or batch_size < 1:
            raise ValueError(
                f"WorkerCollate needs num_workers, slots and batch_size >= 1, got {num_workers}, {slots} and {batch_size}"
            )
        self.collate = collate
        self.frame_keys = tuple(frame_keys)
        self.slots = slots
        self.batch_size = batch_size
        self.token = uuid.uuid4().hex
        self._owner = os.getpid()
        _RINGS[self.token] = _Rings(multiprocessing.RawArray("b", [1] * (num_workers * len(self.frame_keys) * slots)))
        self._free = _RINGS[self.token].free  # travels to spawned workers with the collate
        # Worker-local state:
        self._buffers: dict[int, torch.Tensor] = {}  # flag index -> slot buffer
        self._sent: set[int] = set()  # slots whose buffer the training process has
        self._filling: dict[str, tuple[int, int]] = {}  # key -> (slot, rows handed out) of the batch being read

    def stats(self) -> dict[str, int]:
        """Frame entries the training process received so far, by :data:`ARRIVALS`."""
        return dict(_RINGS[self.token].received)

    def __del__(self) -> None:
        if os.getpid() == getattr(self, "_owner", None):
            _RINGS.pop(self.token, None)  # batches still held keep their own references

    def activate(self, worker_id: int) -> None:
        """``worker_init_fn``: make this the collate that :func:`frame_destination` serves in this worker."""
        global _ACTIVE
        _ACTIVE = self

    # -- in the worker ----------------------------------------------------------------------------

    def next_row(self, key: str, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor | None:
        """The row of a slot that the next example's ``key`` frames go to, or None when every slot
        is held or the slot is full (skipped examples took rows): the view then allocates its own."""
        index, rows = self._filling.get(key, (None, 0))
        if index is None:
            index = self._claim(key, (self.batch_size, *shape), dtype)
            if index is None:
                return None
        buffer = self._buffers[index]
        if rows == len(buffer) or buffer.shape[1:] != shape or buffer.dtype != dtype:
            return None
        self._filling[key] = (index, rows + 1)
        return buffer[rows]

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
            out[key] = self._frames(key, [example[key] for example in batch])
        return out

    def _frames(self, key: str, values: list[torch.Tensor]) -> _Slot:
        index, rows = self._filling.pop(key, (None, 0))
        if index is not None:
            buffer = self._buffers[index]
            if rows == len(values) and all(value.data_ptr() == buffer[row].data_ptr() for row, value in enumerate(values)):
                return self._send(index, len(values), "in place")
            # A skipped example took a row, or examples came from elsewhere: copy them to another slot.
            sent = self._stack(key, values)
            self._free[index] = 1
            return sent
        return self._stack(key, values)

    def _stack(self, key: str, values: list[torch.Tensor]) -> _Slot:
        shape, dtype = (len(values), *values[0].shape), values[0].dtype
        index = self._claim(key, shape, dtype)
        if index is None:
            fresh = torch.stack(values, out=torch.empty(shape, dtype=dtype).share_memory_())
            return _Slot(self.token, -1, len(values), fresh, "fresh")
        buffer = self._buffers[index]
        if any(value.untyped_storage().data_ptr() == buffer.untyped_storage().data_ptr() for value in values):
            # Examples that one clip expanded into (several anchors) can hold rows of the very slot
            # claimed now; stacking them onto it in place would overwrite rows still to be read.
            values = [value.clone() for value in values]
        torch.stack(values, out=buffer[: len(values)])
        return self._send(index, len(values), "copied")

    def _claim(self, key: str, shape: tuple[int, ...], dtype: torch.dtype) -> int | None:
        """A free slot of this worker for ``key``, its buffer (re)allocated to hold ``shape``, now
        marked busy; None when all are held."""
        first = (get_worker_info().id * len(self.frame_keys) + self.frame_keys.index(key)) * self.slots
        for index in range(first, first + self.slots):
            if not self._free[index]:
                continue
            buffer = self._buffers.get(index)
            if buffer is None or buffer.dtype != dtype or buffer.shape[1:] != shape[1:] or len(buffer) < shape[0]:
                self._buffers[index] = torch.empty(shape, dtype=dtype).share_memory_()
                self._sent.discard(index)
            self._free[index] = 0
            return index
        return None

    def _send(self, index: int, length: int, arrival: str) -> _Slot:
        first_time = index not in self._sent
        self._sent.add(index)
        return _Slot(self.token, index, length, self._buffers[index] if first_time else None, arrival)


_ACTIVE: WorkerCollate | None = None
"""The collate of the DataLoader this process is a worker of (set by :meth:`WorkerCollate.activate`)."""


def frame_destination(key: str, shape: Sequence[int], dtype: torch.dtype = torch.uint8) -> torch.Tensor | None:
    """Where a view should write the ``key`` frames (``shape``, ``dtype``) of the example it is
    making: a row of this DataLoader worker's batch slot, so the batch needs no copy, or None
    (outside such a worker, or no slot free): the view then allocates as usual. Like
    ``get_worker_info``, it answers for the process it runs in."""
    if _ACTIVE is None or key not in _ACTIVE.frame_keys:
        return None
    return _ACTIVE.next_row(key, tuple(shape), dtype)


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

    def __init__(self, token: str, index: int, length: int, buffer: torch.Tensor | None, arrival: str) -> None:
        self.token, self.index, self.length, self.buffer, self.arrival = token, index, length, buffer, arrival

    def __reduce__(self):
        return _receive, (self.token, self.index, self.length, self.buffer, self.arrival)


def _receive(token: str, index: int, length: int, buffer: torch.Tensor | None, arrival: str) -> torch.Tensor:
    """Unpickling in the training process (every batch is unpickled here, in order, even those a
    new epoch's reset drops, so each slot's buffer is seen before any batch that only names it)."""
    rings = _RINGS.get(token)
    if rings is None:  # not the process that built the collate
        if buffer is None:
            raise RuntimeError("this batch names a buffer slot of another process's DataLoader; only that process can read it")
        return buffer[:length]
    rings.received[arrival] += 1
    if index < 0:
        return buffer
    if buffer is not None:
        rings.mapped[index] = buffer.numpy()
    rows = rings.mapped[index][:length]  # a new array object per batch, whose death frees the slot
    weakref.finalize(rows, _release, rings.free, index).atexit = False
    return torch.from_numpy(rows)


def _release(free, index: int) -> None:
    free[index] = 1
