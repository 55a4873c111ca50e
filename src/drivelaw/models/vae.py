"""The frozen LTX-Video VAE (diffusers ``AutoencoderKLLTXVideo``) behind a latent-space interface.

Latents leave :meth:`VideoVAE.encode` normalized with the VAE's per-channel ``latents_mean`` /
``latents_std`` (LTX's convention), so the diffusion model always sees unit-scale latents, and
:meth:`VideoVAE.decode` undoes it. Shapes: video ``(B, 3, T, H, W)`` in [-1, 1] with
``T = 1 + 8k``; latents ``(B, C, 1 + k, H / 32, W / 32)``. The encoder is causal: latent frame 0
encodes pixel frame 0, latent frame j >= 1 pixel frames 8(j-1)+1 .. 8j.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from diffusers import AutoencoderKLLTXVideo
from diffusers.utils.torch_utils import randn_tensor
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

    # -- memory ----------------------------------------------------------------------------------

    @contextmanager
    def tiled(self, enabled: bool = True) -> Iterator[None]:
        """diffusers' spatial tiling on inside the block when ``enabled``; the VAE's own setting after.

        Frames wider or taller than diffusers' tile (512 pixels, stride 448: 16 latent tokens, 14 apart
        at 32x) are encoded and decoded tile by tile, all frames and clips of the batch at once, and
        blended over the 64-pixel overlaps: beyond the network's reach of an overlap (about 50 pixels
        on the tiny preset) the result is the untiled one (``tests/test_video_model.py``). The
        peak activation shrinks with the tile (1280x704: six 512x512 tiles). diffusers'
        ``enable_slicing`` is not offered: in 0.43 it breaks every timestep-conditioned decode of more
        than one clip (``decode(z, temb)`` unpacks ``(z.split(1), temb.split(1))`` as pairs).
        """
        before = self.vae.use_tiling
        if enabled:
            self.vae.enable_tiling()
        try:
            yield
        finally:
            self.vae.use_tiling = before

    # -- encode / decode -------------------------------------------------------------------------

    def _stats(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.vae.latents_mean.view(1, -1, 1, 1, 1).to(like.device, like.dtype)
        std = self.vae.latents_std.view(1, -1, 1, 1, 1).to(like.device, like.dtype)
        return mean, std / self.vae.config.scaling_factor

    @torch.no_grad()
    def encode(self, video: torch.Tensor, generator: torch.Generator | list[torch.Generator] | None = None) -> torch.Tensor:
        """``(B, 3, T, H, W)`` in [-1, 1] -> normalized float32 latents ``(B, C, F, h, w)``, whatever the
        VAE's own dtype: the posterior mean, or a posterior sample drawn from ``generator`` when given."""
        posterior = self.vae.encode(video.to(self.vae.dtype)).latent_dist
        latents = (posterior.mode() if generator is None else posterior.sample(generator)).float()  # (B, C, F, h, w)
        mean, std = self._stats(latents)
        return (latents - mean) / std

    def denormalize(self, latents: torch.Tensor) -> torch.Tensor:
        """Normalized latents -> the VAE's raw latent space (LTX's ``_denormalize_latents``)."""
        mean, std = self._stats(latents)
        return (latents * std + mean).to(self.vae.dtype)

    @torch.no_grad()
    def decode(
        self,
        latents: torch.Tensor,
        timestep: float | None = None,
        noise_scale: float | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
    ) -> torch.Tensor:
        """Normalized latents ``(B, C, F, h, w)`` -> video ``(B, 3, T, H, W)`` clamped to [-1, 1].

        Hybrid decoding (paper sec. 3.2, as LTX-Video's pipeline does it): with a ``timestep``, the
        raw latents of every frame (conditioning frames too) are noised,
        ``z = (1 - s) z + s eps`` with ``s = noise_scale`` (default: ``timestep``), and the
        timestep-conditioned decoder maps them to pixels at ``temb = timestep``: the last
        denoising step happens in pixel space. ``None`` decodes as clean (``temb = 0`` when the
        decoder is timestep-conditioned). A decoder without timestep conditioning refuses a
        timestep rather than silently ignoring it.
        """
        raw = self.denormalize(latents)
        temb = None
        if timestep is not None:
            if not self.timestep_conditioning:
                raise ValueError(
                    f"hybrid decoding at timestep {timestep} needs a timestep-conditioned VAE decoder, and this "
                    "VAE has timestep_conditioning: false; set hybrid_t1: null (or use an LTX-Video >= 0.9.1 VAE)"
                )
            scale = timestep if noise_scale is None else noise_scale
            noise = randn_tensor(raw.shape, generator=generator, device=raw.device, dtype=raw.dtype)
            raw = (1.0 - scale) * raw + scale * noise
            temb = torch.full((raw.shape[0],), float(timestep), dtype=raw.dtype, device=raw.device)
        elif self.timestep_conditioning:
            temb = torch.zeros(raw.shape[0], dtype=raw.dtype, device=raw.device)
        video = self.vae.decode(raw, temb=temb).sample  # (B, 3, T, H, W), in the VAE's dtype
        return video.to(latents.dtype if latents.is_floating_point() else torch.float32).clamp(-1.0, 1.0)
