"""Loading detector weights from local files only, with a strict, readable key check.

Evaluation never downloads anything: a detector's weights come from a path in the config. A
missing file, a file that is not a state dict, or a state dict whose keys or shapes differ from the
module raises :class:`DetectorWeightsError` naming the file, what was expected and where it is
published. ``torch.load(weights_only=True)`` is used, so a checkpoint cannot run code.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

# Batch-norm step counters are bookkeeping, not weights: old checkpoints omit them.
_IGNORED_SUFFIXES = ("num_batches_tracked",)


class DetectorWeightsError(ValueError):
    """Detector weights that are missing or do not fit the module."""


def require_weights_path(weights: str | Path | None, what: str, hint: str) -> Path:
    """The existing local file ``weights``, else a :class:`DetectorWeightsError` with ``hint``."""
    if weights is None:
        raise DetectorWeightsError(
            f"{what} needs a local weights file and none was given ({hint}). "
            "Tests may pass weights=None, allow_random_weights=True (scores then mean nothing)."
        )
    path = Path(weights).expanduser()
    if not path.is_file():
        raise DetectorWeightsError(f"{what}: weights file {str(path)!r} does not exist ({hint})")
    return path


def _unwrap(state: object, path: Path) -> Mapping[str, torch.Tensor]:
    if isinstance(state, Mapping) and "state_dict" in state and isinstance(state["state_dict"], Mapping):
        state = state["state_dict"]
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DetectorWeightsError(f"{path} does not hold a state dict of tensors (got {type(state).__name__})")
    return state


def load_state_dict_strict(module: nn.Module, weights: str | Path, what: str) -> None:
    """Load ``weights`` into ``module`` after checking every key and shape; explain any mismatch."""
    path = Path(weights)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # re-raised with the file named
        raise DetectorWeightsError(f"{what}: cannot read {path} with torch.load(weights_only=True): {error}") from error
    state = dict(_unwrap(state, path))
    state = {k.removeprefix("module."): v for k, v in state.items()}
    expected = module.state_dict()

    def relevant(keys):
        return {k for k in keys if not k.endswith(_IGNORED_SUFFIXES)}

    missing = sorted(relevant(expected) - relevant(state))
    unexpected = sorted(relevant(state) - relevant(expected))
    wrong_shape = sorted(
        f"{k}: file {tuple(state[k].shape)} vs module {tuple(expected[k].shape)}"
        for k in relevant(expected) & relevant(state)
        if state[k].shape != expected[k].shape
    )
    if missing or unexpected or wrong_shape:
        lines = [f"{what}: {path} does not match the module ({len(expected)} tensors expected)"]
        for label, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong_shape)):
            if items:
                shown = ", ".join(items[:6]) + (f", ... ({len(items)} in all)" if len(items) > 6 else "")
                lines.append(f"  {label}: {shown}")
        raise DetectorWeightsError("\n".join(lines))
    for key in relevant(expected):
        state[key] = state[key].to(expected[key].dtype)
    module.load_state_dict(state, strict=False)
