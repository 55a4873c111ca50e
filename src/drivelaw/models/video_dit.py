"""The Video DiT: diffusers ``LTXVideoTransformer3DModel`` on ``(B, C, F, h, w)`` latents.

The wrapper only serializes latents to tokens (1x1x1 patches: token order frame, row, column)
and back, converts per-token noise levels to LTX's timestep scale (sigma x 1000), and sets RoPE's
fractional coordinates from the frame rate and the VAE's compression (LTX's
``rope_interpolation_scale``: latent frame f at pixel frame 8f; or, with ``frame_positions``, each
latent frame at a pixel frame of the caller's choice, given to diffusers as ``video_coords``). Per-block features are read with forward hooks on
``transformer.transformer_blocks[i]``, which return plain ``(B, N, D)`` tensors.
"""

from __future__ import annotations

import torch
from diffusers import LTXVideoTransformer3DModel
from torch import nn

# LTX-Video's timestep embedding was trained on sigma * 1000.
TIMESTEP_SCALE = 1000.0


def latents_to_tokens(latents: torch.Tensor) -> torch.Tensor:
    """``(B, C, F, h, w)`` -> ``(B, F*h*w, C)``."""
    return latents.flatten(2).transpose(1, 2)


def tokens_to_latents(tokens: torch.Tensor, frames: int, height: int, width: int) -> torch.Tensor:
    """``(B, F*h*w, C)`` -> ``(B, C, F, h, w)``."""
    return tokens.transpose(1, 2).unflatten(2, (frames, height, width))


class VideoDiT(nn.Module):
    """Velocity model v = eps - x0 over normalized latents, conditioned on prompt embeddings."""

    casts_own_inputs = True
    """Latents and prompt embeddings are cast to the parameters' dtype here and sigma is not: FSDP2
    leaves this root's inputs alone (:func:`drivelaw.distributed.parallelize`), so the timesteps
    reach the embedding in float32 as under single-device autocast."""

    def __init__(self, transformer: LTXVideoTransformer3DModel, spatial_compression: int = 32, temporal_compression: int = 8):
        super().__init__()
        if transformer.config.patch_size != 1 or transformer.config.patch_size_t != 1:
            raise ValueError("drivelaw's Video DiT serializes 1x1x1 patches; the transformer has patch size "
                             f"{transformer.config.patch_size_t}x{transformer.config.patch_size}x{transformer.config.patch_size}")
        self.transformer = transformer
        self.spatial_compression = spatial_compression
        self.temporal_compression = temporal_compression

    @property
    def blocks(self) -> nn.ModuleList:
        return self.transformer.transformer_blocks

    def parameters_after(self, block: int) -> list[nn.Parameter]:
        """The parameters that a loss on the output of ``blocks[block]`` alone never reaches: the later
        blocks' and the output head's (LTX's final scale-shift table, norm and projection)."""
        transformer = self.transformer
        later = [parameter for later_block in self.blocks[block + 1 :] for parameter in later_block.parameters()]
        return later + [transformer.scale_shift_table, *transformer.norm_out.parameters(), *transformer.proj_out.parameters()]

    @property
    def hidden_size(self) -> int:
        return self.transformer.config.num_attention_heads * self.transformer.config.attention_head_dim

    def set_gradient_checkpointing(self, enabled: bool) -> None:
        if enabled:
            self.transformer.enable_gradient_checkpointing()
        else:
            self.transformer.disable_gradient_checkpointing()

    def forward(
        self,
        latents: torch.Tensor,
        sigma: torch.Tensor,
        prompt_embeds: torch.Tensor,
        prompt_mask: torch.Tensor,
        fps: float,
        frame_positions: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predict the velocity.

        Args:
            latents: noisy normalized latents ``(B, C, F, h, w)``.
            sigma: noise level per token ``(B, F, h, w)`` in [0, 1] (0 on clean conditioning frames).
            prompt_embeds: text-encoder states ``(B, L, D_text)``.
            prompt_mask: ``(B, L)``, 1 for real tokens.
            fps: frame rate of the pixel video (Hz), for RoPE's temporal coordinates.
            frame_positions: ``(F,)`` pixel-frame index of each latent frame for RoPE (time
                coordinate ``position / fps`` seconds); None: ``temporal_compression x f``, LTX's grid.

        Returns:
            velocity ``(B, C, F, h, w)``.
        """
        batch, _, frames, height, width = latents.shape
        dtype = self.transformer.proj_in.weight.dtype  # bf16 when FSDP2 gathers the parameters so
        tokens = latents_to_tokens(latents).to(dtype)  # (B, N, C)
        # float32: bf16 would round 998.3 to 1000 (diffusers' sinusoidal embedding computes in float32).
        timestep = sigma.reshape(batch, -1).float() * TIMESTEP_SCALE  # (B, N)
        rope_scale = (self.temporal_compression / fps, self.spatial_compression, self.spatial_compression)
        video_coords = None
        if frame_positions is not None:
            video_coords = self.video_coords(frame_positions, batch, height, width, fps, latents.device)
        out = self.transformer(
            hidden_states=tokens,
            encoder_hidden_states=prompt_embeds.to(tokens.dtype),
            timestep=timestep,
            encoder_attention_mask=prompt_mask,
            num_frames=frames,
            height=height,
            width=width,
            rope_interpolation_scale=rope_scale,
            video_coords=video_coords,
            return_dict=False,
        )[0]  # (B, N, C)
        return tokens_to_latents(out, frames, height, width).contiguous()  # not a view: FSDP2 hooks its backward on the output

    def video_coords(
        self, frame_positions: torch.Tensor, batch: int, height: int, width: int, fps: float, device: torch.device
    ) -> torch.Tensor:
        """diffusers' ``video_coords`` ``(B, 3, F*h*w)``: seconds, pixel row, pixel column of every token
        (the transformer divides them by its base sizes, as it does LTX's own grid)."""
        if frame_positions.ndim != 1:
            raise ValueError(f"frame_positions must be (F,), one pixel frame per latent frame; got {tuple(frame_positions.shape)}")
        seconds = frame_positions.to(device=device, dtype=torch.float32) / fps  # (F,)
        rows = torch.arange(height, dtype=torch.float32, device=device) * self.spatial_compression
        cols = torch.arange(width, dtype=torch.float32, device=device) * self.spatial_compression
        grid = torch.stack(torch.meshgrid(seconds, rows, cols, indexing="ij"))  # (3, F, h, w), token order f, row, col
        return grid.flatten(1).unsqueeze(0).expand(batch, -1, -1)  # (B, 3, N)
