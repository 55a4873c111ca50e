"""Noise drawn per sample key, so a sample's result depends on the sample, not on its batch.

Evaluation and prediction draw the planner's action noise (and the Video DiT's future-latent noise)
with :func:`keyed_randn`: every row comes from its own generator seeded by a hash of
``(salt, key)``. A test run then gives the same plan for a sample at any batch size, in any order,
on any number of ranks, and ``drivelaw predict`` writes exactly the plans ``drivelaw test`` scored.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import torch


def key_seed(key: str, salt: str) -> int:
    """A 63-bit seed from ``salt`` and ``key`` (stable across processes and Python versions)."""
    digest = hashlib.sha256(f"{salt}\0{key}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


def keyed_randn(
    keys: Sequence[str],
    shape: tuple[int, ...],
    salt: str,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Standard normal noise ``(len(keys), *shape)``, row ``i`` seeded by ``(salt, keys[i])``.

    Drawn on the CPU in float32 (the same numbers on every device), then moved and cast.
    """
    rows = [torch.randn(shape, generator=torch.Generator().manual_seed(key_seed(str(key), salt))) for key in keys]
    return torch.stack(rows).to(device=device, dtype=dtype)
