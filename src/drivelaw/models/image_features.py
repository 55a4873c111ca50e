"""Image-backbone features for the representation ablation (the paper's "BEV features" row).

A transformers ``ResNetModel`` runs on every history frame (the frames of the batch go through as
one batch of ``B*T`` images). Each ResNet stage's output is one feature level: ``(B*T, C_l, h, w)``
is average-pooled so that a level holds at most ``max_tokens_per_level`` tokens, then flattened over
(time, row, column) into ``(B, T*h*w, C_l)``. The paper's row uses perspective features of a ResNet
(no BEV projection); the ``paper`` preset is a ResNet-34 layout, the image encoder of NAVSIM's
TransFuser.

Frames arrive in [-1, 1]; they are mapped to [0, 1] and standardized with the ImageNet mean and std
that torchvision- and transformers-pretrained ResNets were trained with.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

RESNET_PRESETS: dict[str, dict[str, Any]] = {
    # CPU-sized: four stages of 16, 32, 64, 64 channels, one basic block each.
    "tiny": dict(embedding_size=16, hidden_sizes=[16, 32, 64, 64], depths=[1, 1, 1, 1], layer_type="basic"),
    # ResNet-34 (NAVSIM TransFuser's image encoder).
    "paper": dict(embedding_size=64, hidden_sizes=[64, 128, 256, 512], depths=[3, 4, 6, 3], layer_type="basic"),
}


def pooled_grid(height: int, width: int, max_tokens: int) -> tuple[int, int]:
    """The largest ``(h, w)`` grid with ``h * w <= max_tokens`` keeping the aspect ratio (>= 1x1)."""
    if height * width <= max_tokens:
        return height, width
    factor = math.sqrt(max_tokens / (height * width))
    rows, cols = max(1, math.floor(height * factor)), max(1, math.floor(width * factor))
    while rows * cols > max_tokens and (rows > 1 or cols > 1):  # floor rounding can still overshoot by one row
        if rows >= cols:
            rows -= 1
        else:
            cols -= 1
    return rows, cols


class ImageBackboneFeatures(nn.Module):
    """Per-stage ResNet features of the history frames: ``list[(B, N_l, C_l)]``.

    Args:
        config: ``ResNetConfig`` keyword arguments, or a :data:`RESNET_PRESETS` name; ``None`` is
            ``"tiny"``. Ignored when ``pretrained`` is given.
        pretrained: a local transformers ResNet folder (``config.json`` + weights); never downloaded.
        max_tokens_per_level: cap on tokens per level per sample, over all frames (``None``: no
            pooling). Each frame gets ``max_tokens_per_level // T`` tokens (at least one).
        stages: which ResNet stages (0-based) become levels; ``None`` takes all of them.
        freeze: keep the backbone fixed (no gradients, BatchNorm in eval mode).
    """

    def __init__(
        self,
        config: dict[str, Any] | str | None = None,
        pretrained: str | None = None,
        max_tokens_per_level: int | None = 256,
        stages: list[int] | None = None,
        freeze: bool = True,
    ):
        super().__init__()
        from transformers import ResNetConfig, ResNetModel

        if pretrained:
            folder = Path(pretrained).expanduser()
            if not (folder / "config.json").is_file():
                raise FileNotFoundError(
                    f"pretrained ResNet folder {str(folder)!r} does not exist or has no config.json; point "
                    "`pretrained` at a local transformers ResNet folder (nothing is downloaded), or set it to null"
                )
            self.backbone = ResNetModel.from_pretrained(folder, local_files_only=True)
        else:
            if config is None or isinstance(config, str):
                name = config or "tiny"
                if name not in RESNET_PRESETS:
                    raise ValueError(f"unknown ResNet preset {name!r}; choose one of {sorted(RESNET_PRESETS)}")
                config = RESNET_PRESETS[name]
            self.backbone = ResNetModel(ResNetConfig(**config))
        hidden_sizes = tuple(self.backbone.config.hidden_sizes)
        self.stages = tuple(range(len(hidden_sizes))) if stages is None else tuple(stages)
        for stage in self.stages:
            if not 0 <= stage < len(hidden_sizes):
                raise ValueError(f"stages has {stage}; the ResNet has stages 0..{len(hidden_sizes) - 1}")
        self._feature_dims = tuple(hidden_sizes[s] for s in self.stages)
        self.max_tokens_per_level = max_tokens_per_level
        self.freeze = freeze
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if freeze:
            self.backbone.requires_grad_(False)
            self.backbone.eval()

    @classmethod
    def from_config(cls, config: dict[str, Any] | str | None = None, **kwargs) -> ImageBackboneFeatures:
        """Random weights from ``ResNetConfig(**config)`` (``None``: the tiny preset)."""
        return cls(config=config, **kwargs)

    @property
    def feature_dims(self) -> tuple[int, ...]:
        return self._feature_dims

    @property
    def levels(self) -> int:
        return len(self._feature_dims)

    def train(self, mode: bool = True) -> ImageBackboneFeatures:
        super().train(mode)
        if self.freeze:  # a frozen backbone keeps its BatchNorm statistics
            self.backbone.eval()
        return self

    def forward(self, history: Tensor, **kwargs: Any) -> list[Tensor]:
        """``history (B, 3, T, H, W)`` in [-1, 1] -> one ``(B, N_l, C_l)`` tensor per stage."""
        batch, _, frames, height, width = history.shape
        images = history.permute(0, 2, 1, 3, 4).reshape(batch * frames, 3, height, width)  # (B*T, 3, H, W)
        images = ((images + 1) / 2 - self.pixel_mean) / self.pixel_std  # ImageNet-standardized
        images = images.to(self.backbone.dtype)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze):
            hidden = self.backbone(pixel_values=images, output_hidden_states=True).hidden_states  # stem + stages
        levels = []
        for stage in self.stages:
            level = hidden[stage + 1]  # (B*T, C, h, w)
            if self.max_tokens_per_level is not None:
                per_frame = max(1, self.max_tokens_per_level // frames)
                grid = pooled_grid(level.shape[-2], level.shape[-1], per_frame)
                if grid != tuple(level.shape[-2:]):
                    level = F.adaptive_avg_pool2d(level, grid)  # (B*T, C, h', w')
            channels, rows, cols = level.shape[1:]
            level = level.view(batch, frames, channels, rows, cols).permute(0, 1, 3, 4, 2)  # (B, T, h, w, C)
            levels.append(level.reshape(batch, frames * rows * cols, channels))  # (B, T*h*w, C)
        return levels
