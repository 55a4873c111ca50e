"""The frozen LTX-Video VAE (diffusers ``AutoencoderKLLTXVideo``) behind a latent-space interface.

Latents leave :meth:`VideoVAE.encode` normalized with the VAE's per-channel ``latents_mean`` /
``latents_std`` (LTX's convention), so the diffusion model always sees unit-scale latents, and
:meth:`VideoVAE.decode` undoes it. Shapes: video ``(B, 3, T, H, W)`` in [-1, 1] with
``T = 1 + 8k``; latents ``(B, C, 1 + k, H / 32, W / 32)``. The encoder is causal: latent frame 0
encodes pixel frame 0, latent frame j >= 1 pixel frames 8(j-1)+1 .. 8j.
"""

from __future__ import annotations

import torch
from diffusers import AutoencoderKLLTXVideo
from torch import nn


class VideoVAE(nn.Module):
    """Frozen encoder/decoder pair; ``decode`` takes the hybrid-decoding timestep."""

    def __init__(self, vae: AutoencoderKLLTXVideo) -> None:
        super().__init__()
        self.vae = vae
        self.vae.requires_grad_(False)
        self.vae.eval()

    def train(self, mode: bool = True) -> VideoVAE:
        return super().train(False)  # frozen in all three stages: never in train mode

    # -- geometry ------------------------------------------------------------------------------

    @property
    def latent_channels(self) -> int:
        return self.vae.config.latent_channels

    @property
    def spatial_compression(self) -> int:
        return self.vae.spatial_compression_ratio

    @property
    def temporal_compression(self) -> int:
        return self.vae.temporal_compression_ratio

    @property
    def timestep_conditioning(self) -> bool:
        return bool(self.vae.config.timestep_conditioning)

    def latent_frames(self, num_frames: int) -> int:
        """Latent frames of a ``num_frames`` clip (causal: 1 + (T - 1) / 8)."""
        return 1 + (num_frames - 1) // self.temporal_compression

    def pixel_frames(self, latent_frames: int) -> int:
        return 1 + (latent_frames - 1) * self.temporal_compression

    # -- encode / decode -------------------------------------------------------------------------

    def _stats(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.vae.latents_mean.view(1, -1, 1, 1, 1).to(like.device, like.dtype)
        std = self.vae.latents_std.view(1, -1, 1, 1, 1).to(like.device, like.dtype)
        return mean, std / self.vae.config.scaling_factor

    @torch.no_grad()
    def encode(self, video: torch.Tensor) -> torch.Tensor:
        """``(B, 3, T, H, W)`` in [-1, 1] -> normalized latents ``(B, C, F, h, w)`` (posterior mean)."""
        latents = self.vae.encode(video.to(self.vae.dtype)).latent_dist.mode()  # (B, C, F, h, w)
        mean, std = self._stats(latents)
        return (latents - mean) / std

    @torch.no_grad()
    def decode(self, latents: torch.Tensor, timestep: float | torch.Tensor | None = None) -> torch.Tensor:
        """Normalized latents ``(B, C, F, h, w)`` -> video ``(B, 3, T, H, W)`` clamped to [-1, 1].

        ``timestep`` is the noise level of ``latents`` for the timestep-conditioned decoder
        (hybrid decoding: D(z_t1, t1)); ``None`` decodes as clean (t = 0).
        """
        mean, std = self._stats(latents)
        raw = latents.to(self.vae.dtype) * std + mean
        temb = None
        if self.timestep_conditioning:
            value = 0.0 if timestep is None else timestep
            temb = torch.as_tensor(value, dtype=raw.dtype, device=raw.device).expand(raw.shape[0]).contiguous()
        return self.vae.decode(raw, temb=temb).sample.clamp(-1.0, 1.0)  # (B, 3, T, H, W)
