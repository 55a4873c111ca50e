"""Noise drawn per sample key, so a sample's result depends on the sample, not on its batch.

Evaluation and prediction draw the planner's action noise (and the Video DiT's future-latent noise)
with :func:`keyed_randn`: every row comes from its own generator seeded by a hash of
``(salt, key)``. A test run then gives the same plan for a sample at any batch size, in any order,
on any number of ranks, and ``drivelaw predict`` writes exactly the plans ``drivelaw test`` scored.
Video generation in ``predict`` and ``VideoMetricsReport`` takes one such generator per clip
(:func:`keyed_generators`) for all of its draws.

Training does the same with ``training_noise: keyed`` (:class:`KeyedDraws`, salted with the step):
N ranks at batch ``b`` then draw exactly the noise one process draws at batch ``N x b``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from drivelaw.errors import ConfigError

TRAINING_NOISE = ("batch", "keyed")
"""The ``training_noise`` choices: torch's generator once per batch, or :class:`KeyedDraws`."""


def check_training_noise(value: str) -> None:
    if value not in TRAINING_NOISE:
        raise ConfigError(f"training_noise={value!r}; choose batch (torch's generator) or keyed (per sample key and step)")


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
    kind: str = "randn",
) -> torch.Tensor:
    """Standard normal noise ``(len(keys), *shape)``, row ``i`` seeded by ``(salt, keys[i])``
    (``kind="rand"``: uniform in [0, 1)).

    Drawn on the CPU in float32 (the same numbers on every device), then moved and cast.
    """
    draw = getattr(torch, kind)
    rows = [draw(shape, generator=torch.Generator().manual_seed(key_seed(str(key), salt))) for key in keys]
    return torch.stack(rows).to(device=device, dtype=dtype)


@dataclass(frozen=True)
class KeyedDraws:
    """The random draws of one training step, each sample's from its own generators.

    Draw ``name`` of sample ``keys[i]`` is seeded by ``(salt, name, keys[i])``; ``salt`` names the
    step (``train-<global step>``), so a sample seen again in a later epoch gets new noise.
    """

    keys: Sequence[str]
    salt: str

    @classmethod
    def of(cls, keys: Sequence, salt: str) -> KeyedDraws:
        """The draws of samples ``keys`` (any printable keys, e.g. a batch's ``key``) under ``salt``."""
        return cls([str(key) for key in keys], salt)

    def rand(self, name: str, shape: tuple[int, ...], device=None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``(B, *shape)`` uniform in [0, 1)."""
        return keyed_randn(self.keys, shape, f"{self.salt}/{name}", device, dtype, kind="rand")

    def randn(self, name: str, shape: tuple[int, ...], device=None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``(B, *shape)`` standard normal."""
        return keyed_randn(self.keys, shape, f"{self.salt}/{name}", device, dtype)


def draw(
    kind: str, shape: tuple[int, ...], name: str, draws: KeyedDraws | None = None,
    generator: torch.Generator | None = None, device=None, dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """``kind`` (``rand``: uniform in [0, 1); ``randn``: standard normal) noise of ``shape`` (batch
    first): draw ``name`` of ``draws`` when given, else one draw from ``generator``."""
    if draws is not None:
        return getattr(draws, kind)(name, tuple(shape[1:]), device, dtype)
    return getattr(torch, kind)(shape, generator=generator, device=device, dtype=dtype)


def draw_rand(shape: tuple[int, ...], name: str, *args, **kwargs) -> torch.Tensor:
    return draw("rand", shape, name, *args, **kwargs)


def draw_randn(shape: tuple[int, ...], name: str, *args, **kwargs) -> torch.Tensor:
    return draw("randn", shape, name, *args, **kwargs)


def keyed_generators(keys: Sequence, salt: str) -> list[torch.Generator]:
    """One CPU generator per sample, seeded by ``(salt, key)``: generation given this list (diffusers'
    ``randn_tensor`` draws row ``i`` from generator ``i``) draws each clip's noise from its own, so a
    generated clip depends on its sample, not on its batch, its rank or the clips before it."""
    return [torch.Generator().manual_seed(key_seed(str(key), salt)) for key in keys]


def training_draws(mode: str, keys: Sequence, step: int) -> KeyedDraws | None:
    """A training step's :class:`KeyedDraws` under ``training_noise: keyed``; None under ``batch``."""
    return KeyedDraws.of(keys, f"train-{step}") if mode == "keyed" else None
