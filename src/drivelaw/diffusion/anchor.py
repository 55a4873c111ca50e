"""The anchor frame: extra clean conditioning tokens that only the denoiser sees.

The released DriveLaW-Video inference (diffusers' ``LTXConditionPipeline``) conditions on the history
frames and, once more, on the last of them encoded alone as an image condition at the first
generated frame's index (its "transition anchor"). Those tokens sit at noise level 0, take the
pipeline's conditioning noise like the history tokens, and are dropped from the output.

Here the anchor is one latent frame ``(B, C, 1, h, w)`` appended after the sampled latents inside the
denoiser: the transformer does not care where in the sequence a token sits (RoPE reads the frame
positions given with it), and the sampler and its hooks (reinjection decodes the x0 estimate) never
see it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from diffusers.utils.torch_utils import randn_tensor
from torch import Tensor

from drivelaw.diffusion.sampler import Denoiser

PositionedDenoiser = Callable[[Tensor, Tensor, Tensor], Tensor]
"""``denoise(latents (B, C, F, h, w), sigma (B, F, h, w), frame_positions (F,)) -> velocity``."""


class AnchorFrame:
    """The anchor's clean latents ``(B, C, 1, h, w)``, its RoPE place ``position`` (a pixel-frame index)
    and the conditioning noise: at step level s it is shown as ``clean + noise_scale s^2 eps``, one eps
    per level from ``generator`` (guidance's two passes and reinjection's extra pass at one step share it)."""

    def __init__(
        self,
        latents: Tensor,
        position: int,
        noise_scale: float = 0.0,
        generator: torch.Generator | list[torch.Generator] | None = None,
    ):
        if latents.ndim != 5 or latents.shape[2] != 1:
            raise ValueError(f"the anchor is one latent frame (B, C, 1, h, w), got {tuple(latents.shape)}")
        self.latents = latents
        self.position = position
        self.noise_scale = noise_scale
        self.generator = generator
        self._level: float | None = None
        self._shown = latents

    def at(self, level: float) -> Tensor:
        """``(B, C, 1, h, w)`` as the denoiser sees it at step level ``level``."""
        if self.noise_scale == 0:
            return self.latents
        if level != self._level:
            noise = randn_tensor(self.latents.shape, generator=self.generator, device=self.latents.device, dtype=self.latents.dtype)
            self._level, self._shown = level, self.latents + (self.noise_scale * level**2) * noise
        return self._shown


def anchored(denoise: PositionedDenoiser, anchor: AnchorFrame, frame_positions: Tensor) -> Denoiser:
    """A denoiser on ``(B, C, F, h, w)`` that runs ``denoise`` on those latents plus the anchor frame
    (level 0, at ``anchor.position``) and returns the velocity of the F frames alone.

    ``frame_positions``: ``(F,)`` pixel-frame index of each sampled latent frame."""

    def run(latents: Tensor, sigma: Tensor) -> Tensor:
        frames = latents.shape[2]
        level = float(sigma.amax())  # the generated tokens' level (conditioning tokens are at 0)
        tokens = torch.cat([latents, anchor.at(level).to(latents.dtype)], dim=2)  # (B, C, F + 1, h, w)
        levels = torch.cat([sigma, sigma.new_zeros(sigma[:, :1].shape)], dim=1)  # (B, F + 1, h, w)
        positions = torch.cat([frame_positions, frame_positions.new_tensor([anchor.position])])  # (F + 1,)
        return denoise(tokens, levels, positions)[:, :, :frames]

    return run
