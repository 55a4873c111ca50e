"""Checkpoint files from sharded (FSDP2) runs, for the single-process readers.

Under :class:`~drivelaw.distributed.FSDP2Strategy` with ``save_distributed_checkpoint: true`` a
checkpoint is a folder: ``torch.distributed.checkpoint`` shards of ``state_dict`` and
``optimizer_<i>`` plus Lightning's ``meta.pt`` (everything else: hyperparameters, loops, callbacks).
Everything that reads one checkpoint on one process (``drivelaw predict`` / ``test`` on one
device, ``drivelaw export``, ``init_checkpoint`` / ``video_checkpoint``, the NAVSIM agent) goes
through :func:`checkpoint_file`, which turns such a folder into one ordinary Lightning checkpoint
beside it (``last.ckpt/`` -> ``last-consolidated.ckpt``), once, and reuses it while it is newer
than the folder. Only torch is needed here (the NAVSIM environment has no Lightning).
"""

from __future__ import annotations

import inspect
import os
import re
import shutil
from pathlib import Path

import torch

META_FILENAME = "meta.pt"  # Lightning's name for the non-tensor part of a sharded checkpoint
DCP_METADATA = ".metadata"  # torch.distributed.checkpoint's index of the shards


def is_sharded_checkpoint(path: str | os.PathLike) -> bool:
    path = Path(path)
    return path.is_dir() and (path / DCP_METADATA).is_file()


def replace_folder(new: str | os.PathLike, target: str | os.PathLike) -> None:
    """Put the complete checkpoint folder ``new`` in the place of ``target``: ``target`` moves
    aside to ``.<name>.old``, ``new`` takes its name, the old one is deleted. A kill between the
    two renames leaves ``.<name>.old`` whole, and :func:`recover_replaced_folders` puts it back."""
    new, target = Path(new), Path(target)
    aside = target.with_name(f".{target.name}.old")
    if aside.exists():
        shutil.rmtree(aside)
    if target.exists():
        target.rename(aside)
    new.rename(target)
    if aside.exists():
        shutil.rmtree(aside)


def recover_replaced_folders(root: str | os.PathLike) -> list[Path]:
    """Under ``root``, put back every ``.<name>.old`` checkpoint folder whose ``<name>`` is missing
    (a kill inside :func:`replace_folder`); returns the folders put back."""
    recovered = []
    for aside in Path(root).rglob(".*.old"):
        target = aside.with_name(aside.name[1 : -len(".old")])
        if is_sharded_checkpoint(aside) and not target.exists():
            aside.rename(target)
            recovered.append(target)
    return recovered


def consolidated_path(folder: str | os.PathLike) -> Path:
    folder = Path(folder)
    name = folder.name[: -len(".ckpt")] if folder.name.endswith(".ckpt") else folder.name
    return folder.with_name(f"{name}-consolidated.ckpt")


def consolidate(folder: str | os.PathLike, output: str | os.PathLike | None = None) -> Path:
    """Write the sharded checkpoint ``folder`` as one Lightning checkpoint file; returns its path.

    The whole checkpoint (weights and optimizer states) is assembled in host memory.
    """
    from torch.distributed.checkpoint import FileSystemReader
    from torch.distributed.checkpoint.format_utils import _EmptyStateDictLoadPlanner
    from torch.distributed.checkpoint.state_dict_loader import _load_state_dict

    folder = Path(folder)
    output = Path(output) if output is not None else consolidated_path(folder)
    state: dict = {}
    _load_state_dict(state, storage_reader=FileSystemReader(folder), planner=_EmptyStateDictLoadPlanner(), no_dist=True)
    meta = folder / META_FILENAME
    checkpoint = torch.load(meta, map_location="cpu", weights_only=True) if meta.is_file() else {}
    checkpoint["state_dict"] = state.pop("state_dict")
    optimizers = sorted((key for key in state if re.fullmatch(r"optimizer_\d+", key)), key=lambda key: int(key.split("_")[1]))
    if optimizers:
        checkpoint["optimizer_states"] = [state.pop(key) for key in optimizers]
    partial = output.with_name(f"{output.name}.{os.getpid()}.partial")  # ranks may consolidate the same folder at once
    torch.save(checkpoint, partial)
    os.replace(partial, output)  # a reader never sees half a file
    return output


def checkpoint_file(path: str | os.PathLike) -> str:
    """``path`` itself for a checkpoint file; for a sharded checkpoint folder, its consolidated
    file (written now unless an up-to-date one exists)."""
    if not is_sharded_checkpoint(path):
        return str(path)
    folder = Path(path)
    output = consolidated_path(folder)
    newest_part = max(p.stat().st_mtime for p in folder.iterdir())
    if not output.is_file() or output.stat().st_mtime < newest_part:
        consolidate(folder, output)
    return str(output)


def load_checkpoint_file(file: str | os.PathLike) -> dict:
    """``torch.load`` of one checkpoint file on the CPU with ``weights_only=True``, memory-mapped: the
    tensors a caller never touches (the optimizer's moments: 14 of a paper-preset stage-1/2
    checkpoint's 21.5 GiB) are never read. torch < 2.1 (NAVSIM v1.1 pins 2.0.1) reads the whole file."""
    mapped = {"mmap": True} if "mmap" in inspect.signature(torch.load).parameters else {}
    return torch.load(file, map_location="cpu", weights_only=True, **mapped)


def read_checkpoint(path: str | os.PathLike) -> dict:
    """A Lightning checkpoint file, or a sharded (FSDP2) checkpoint folder through its consolidated
    copy, read by :func:`load_checkpoint_file`."""
    file = Path(checkpoint_file(path))
    if not file.is_file():
        raise FileNotFoundError(f"checkpoint {str(file)!r} does not exist")
    return load_checkpoint_file(file)
