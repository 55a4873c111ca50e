"""Batching of clip examples: tensors stack, agents pad, strings and maps stay lists."""

from __future__ import annotations

import torch
from torch.utils.data import default_collate


def pad_agents(items: list[torch.Tensor]) -> torch.Tensor:
    """Stack ``[F, A_i, 8]`` agent tensors into ``[B, F, max A, 8]``; padding rows have valid = 0."""
    most = max(item.shape[1] for item in items)
    out = items[0].new_zeros((len(items), items[0].shape[0], most, items[0].shape[2]))
    for row, item in enumerate(items):
        out[row, :, : item.shape[1]] = item
    return out


def collate_clips(batch: list[dict]) -> dict:
    """Collate examples from :class:`~drivelaw.data.video_view.VideoView` or ``PlanningView``."""
    out = {}
    for name in batch[0]:
        values = [example[name] for example in batch]
        if name == "agents":
            out[name] = pad_agents(values)
        elif isinstance(values[0], (str, dict, bool)):
            out[name] = values
        else:
            out[name] = default_collate(values)
    return out
