"""Model sizes in one place: ``tiny`` (CPU, seconds) beside ``paper`` (DriveLaW's sizes).

``paper`` follows the public LTX-Video 0.9.1 layout (the one the DriveLaW paper builds on): a
128-channel causal VAE with 32x32 spatial and 8x temporal compression and a timestep-conditioned
decoder, a 28-block Video DiT of width 2048 (32 heads x 64) with 1x1x1 patches, and T5-XXL
(4096-d) prompt embeddings. ``tiny`` keeps every structural choice (compression ratios, causal
encoder, timestep conditioning, per-token timesteps) at a width that trains on a laptop CPU.
Real runs load weights from a local diffusers folder and take the sizes from it instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

PresetName = Literal["tiny", "paper"]


@dataclass(frozen=True)
class VideoModelPreset:
    """Constructor arguments of the three video-side models."""

    vae: dict[str, Any]
    """``AutoencoderKLLTXVideo`` keyword arguments."""
    transformer: dict[str, Any]
    """``LTXVideoTransformer3DModel`` keyword arguments."""
    text_encoder: dict[str, Any]
    """``T5Config`` keyword arguments (``vocab_size`` comes from the tokenizer)."""
    max_prompt_tokens: int = 128
    """Prompts are padded / truncated to this many tokens (LTX-Video uses 128)."""
    extra: dict[str, Any] = field(default_factory=dict)


# The decoder layout that supports timestep conditioning in diffusers 0.43 (LTX 0.9.1's):
# width-changing up-blocks fail with temb, these residual 2x up-blocks do not.
_DECODER_LAYOUT = dict(
    decoder_spatio_temporal_scaling=(True, True, True),
    decoder_inject_noise=(True, True, True, False),
    upsample_residual=(True, True, True),
    upsample_factor=(2, 2, 2),
    timestep_conditioning=True,
    patch_size=4,
    patch_size_t=1,
    encoder_causal=True,
    decoder_causal=False,
    spatio_temporal_scaling=(True, True, True, False),
)

VIDEO_PRESETS: dict[str, VideoModelPreset] = {
    "tiny": VideoModelPreset(
        vae=dict(
            latent_channels=16,
            block_out_channels=(16, 32, 64, 64),
            decoder_block_out_channels=(16, 32, 64),
            layers_per_block=(1, 1, 1, 1, 1),
            decoder_layers_per_block=(1, 1, 1, 1),
            **_DECODER_LAYOUT,
        ),
        transformer=dict(
            in_channels=16,
            out_channels=16,
            num_attention_heads=4,
            attention_head_dim=16,
            cross_attention_dim=64,
            num_layers=4,
            caption_channels=32,
        ),
        text_encoder=dict(d_model=32, d_kv=8, d_ff=64, num_layers=2, num_heads=4, feed_forward_proj="gated-gelu"),
        max_prompt_tokens=128,
    ),
    "paper": VideoModelPreset(
        vae=dict(
            latent_channels=128,
            block_out_channels=(128, 256, 512, 512),
            decoder_block_out_channels=(128, 256, 512),
            layers_per_block=(4, 3, 3, 3, 4),
            decoder_layers_per_block=(5, 6, 7, 8),
            **_DECODER_LAYOUT,
        ),
        transformer=dict(
            in_channels=128,
            out_channels=128,
            num_attention_heads=32,
            attention_head_dim=64,
            cross_attention_dim=2048,
            num_layers=28,
            caption_channels=4096,
        ),
        # T5-XXL v1.1 encoder.
        text_encoder=dict(d_model=4096, d_kv=64, d_ff=10240, num_layers=24, num_heads=64, feed_forward_proj="gated-gelu"),
        max_prompt_tokens=128,
    ),
}


def video_preset(name: str) -> VideoModelPreset:
    if name not in VIDEO_PRESETS:
        raise ValueError(f"unknown video preset {name!r}; choose one of {sorted(VIDEO_PRESETS)}")
    return VIDEO_PRESETS[name]
