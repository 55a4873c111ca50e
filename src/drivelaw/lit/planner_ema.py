"""The planner's EMA: a moving average of the weights stage 3 trains, which evaluation plans with.

The released DriveLaW-Act trainer (``run_training_videodrive.py``, settings in its
``video_model_infer_navsim.yaml``) keeps one over every weight it trains (diffusers' ``EMAModel``:
decay 0.999, warm-up ``1 - (1 + step / inv_gamma) ** -power`` with inv_gamma 0.5, power 0.75, a
plain copy for the first 3000 steps), validates with it and saves it beside the weights
(``step_<N>_ema``); the paper says nothing of an EMA.

Here the average is a ``torch.optim.swa_utils.AveragedModel`` of the trained parts, whose weights and
update count are in the planner's state dict (a resumed run continues the average where it was),
and each update's decay is diffusers' ``EMAModel.get_decay`` of that count, so the settings are
``EMAModel``'s own keyword arguments. Evaluation swaps the averaged weights into the live modules
(:meth:`PlannerEMA.swap`), so every path that plans (features, Action DiT, ego prior) uses them.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import torch
from diffusers.training_utils import EMAModel
from torch import nn

from drivelaw.distributed import reshard
from drivelaw.errors import ConfigError
from drivelaw.models.planning_policy import EMA_PART_PREFIXES, EMA_PREFIX

EMA_SETTINGS = ("decay", "min_decay", "update_after_step", "use_ema_warmup", "inv_gamma", "power")
"""``ema`` keys: diffusers ``EMAModel``'s keyword arguments."""


def check_ema_settings(settings: Mapping) -> None:
    """Refuse unknown keys and a decay outside (0, 1)."""
    unknown = sorted(set(settings) - set(EMA_SETTINGS))
    if unknown:
        raise ConfigError(f"ema has unknown keys {unknown}: it takes diffusers EMAModel's {', '.join(EMA_SETTINGS)}")
    decay = settings.get("decay", 0.9999)
    if not 0.0 < decay < 1.0:
        raise ConfigError(f"ema.decay={decay} must be in (0, 1) (the released trainer's is 0.999); ema: null turns the EMA off")


class PlannerEMA(nn.Module):
    """An EMA of ``parts`` (names of :data:`~drivelaw.models.planning_policy.EMA_PART_PREFIXES`:
    ``action_dit``, ``ego_prior``, ``video_dit``). Methods take the live parts as the same dict."""

    def __init__(self, parts: Mapping[str, nn.Module], settings: Mapping) -> None:
        super().__init__()
        check_ema_settings(settings)
        unknown = sorted(set(parts) - set(EMA_PART_PREFIXES))
        if unknown:
            raise ValueError(f"PlannerEMA parts {unknown} are not among {sorted(EMA_PART_PREFIXES)}")
        self.schedule = EMAModel([], **settings)  # only its decay rule: it holds no weights, and is not a Module
        self._decay = 0.0
        self.averaged = torch.optim.swa_utils.AveragedModel(
            nn.ModuleDict(dict(parts)), multi_avg_fn=self._average, use_buffers=False
        )
        self.averaged.requires_grad_(False)
        self.in_use = False  # the averaged weights are in the live modules (between swaps at evaluation)

    def _average(self, averaged: list[torch.Tensor], current: list[torch.Tensor], _count) -> None:
        torch._foreach_lerp_(averaged, current, 1.0 - self._decay)

    @property
    def updates(self) -> int:
        """Updates so far (the optimizer steps since the EMA started, restored on resume)."""
        return int(self.averaged.n_averaged)

    @torch.no_grad()
    def update(self, parts: Mapping[str, nn.Module]) -> None:
        """One update after an optimizer step: the first copies, the k-th uses ``get_decay(k)``."""
        if self.in_use:
            raise RuntimeError("PlannerEMA.update while the averaged weights are swapped in: swap them out first")
        self._decay = self.schedule.get_decay(self.updates + 1)
        self.averaged.update_parameters(_sharded(parts))

    @torch.no_grad()
    def swap(self, parts: Mapping[str, nn.Module]) -> None:
        """Exchange the live weights of ``parts`` with the averaged ones (a second call undoes it)."""
        live = _sharded(parts).parameters()
        for current, average in zip(live, self.averaged.module.parameters(), strict=True):
            kept = current.detach().clone()
            current.detach().copy_(average)
            average.copy_(kept)
        self.in_use = not self.in_use

    def fill_missing(self, state: dict, prefix: str = "") -> bool:
        """Give a planner ``state`` dict written without an EMA (an older run, an imported
        checkpoint) the EMA entries, starting the average from its weights; whether any was missing."""
        count_key = f"{prefix}{EMA_PREFIX[: -len('module.')]}n_averaged"
        missing = count_key not in state
        if missing:
            state[count_key] = torch.zeros((), dtype=torch.long)
        for average_key, live_key in self._state_keys(prefix):
            if average_key not in state and live_key in state:
                state[average_key], missing = state[live_key], True
        return missing

    def swap_in_state_dict(self, state: dict, prefix: str = "") -> None:
        """Exchange the live and averaged weights in a planner ``state`` dict (in place): a
        checkpoint written while the averaged weights are in use keeps each where it belongs."""
        for average_key, live_key in self._state_keys(prefix):
            state[average_key], state[live_key] = state[live_key], state[average_key]

    def _state_keys(self, prefix: str) -> Iterator[tuple[str, str]]:
        """``(averaged, live)`` state-dict keys of every averaged weight."""
        for name, _ in self.averaged.module.named_parameters():
            part, rest = name.split(".", 1)
            yield f"{prefix}{EMA_PREFIX}{name}", f"{prefix}{EMA_PART_PREFIXES[part]}{rest}"


def _sharded(parts: Mapping[str, nn.Module]) -> nn.ModuleDict:
    """``parts`` as the ``ModuleDict`` the average mirrors, their FSDP2 units resharded first: the
    averaged copies are DTensor shards, and a sharded root keeps its gathered (full, plain) weights
    after a forward without backward, such as every validation forward (see
    :func:`~drivelaw.distributed.reshard`)."""
    for part in parts.values():
        reshard(part)
    return nn.ModuleDict(dict(parts))
