"""Raw pixel patches as planner features: the control of the representation ablation.

No encoder at all: every history frame is cut into ``patch x patch`` squares, and each square's
RGB values (in [-1, 1]) are one token, ``(B, T*(H/p)*(W/p), 3*p*p)``, one feature level. The
planner then sees everything the camera saw, nothing learned in between, so this row bounds what
a learned representation can add on a given world and planner recipe, and tells "the features
hold nothing" apart from "the planner cannot use what they hold". Measured on the synthetic world
(train seed 101, 2048 clips; held-out seed 202, 512 clips; tiny Action DiT, 1500 steps at batch 32):
16-pixel patches plan 1.39 m at 3 s against 1.46 m of an ego-status MLP, with a derangement
penalty of +0.20 +- 0.04 m, where the latents of a 16x tiny VAE trained on reconstruction give
+0.005 +- 0.013 m (docs/tiny_chain.md, section 4).
"""

from __future__ import annotations

from typing import Any

from torch import Tensor, nn

DEFAULT_PATCH = 16
"""Patch side (pixels): 768-d tokens, 32 per 128x64 frame, the token count of a 16x VAE grid."""


class PixelPatchFeatures(nn.Module):
    """``history (B, 3, T, H, W)`` -> ``[(B, T*(H/p)*(W/p), 3*p*p)]``, one level, nothing to train."""

    def __init__(self, patch: int = DEFAULT_PATCH):
        super().__init__()
        if patch < 1:
            raise ValueError(f"pixel patch={patch} must be >= 1")
        self.patch = patch
        self.config = {"patch": patch}  # what the feature-cache fingerprint hashes

    @property
    def feature_dims(self) -> tuple[int, ...]:
        return (3 * self.patch * self.patch,)

    @property
    def levels(self) -> int:
        return 1

    def forward(self, history: Tensor, **kwargs: Any) -> list[Tensor]:
        batch, channels, frames, height, width = history.shape
        p = self.patch
        if height % p or width % p:
            raise ValueError(f"history frames are {width}x{height}; pixel patch={p} must divide both (set model.init_args.pixel_patch)")
        patches = history.reshape(batch, channels, frames, height // p, p, width // p, p)
        tokens = patches.permute(0, 2, 3, 5, 1, 4, 6)  # (B, T, H/p, W/p, 3, p, p)
        return [tokens.reshape(batch, frames * (height // p) * (width // p), channels * p * p)]
