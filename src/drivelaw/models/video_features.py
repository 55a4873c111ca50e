"""Video DiT features at a denoise step: DriveLaW-Act's planning state (paper sec. 3.4, appendix A.2).

The history frames (NAVSIM: 4 at 2 Hz, oldest first) are VAE-encoded one frame per latent frame:
the causal encoder encodes a clip's first frame on its own, so a single-frame encode is exactly
how LTX conditions on images. ``future_frames`` latent frames of pure noise follow (default 8:
one per future pose, 0.5 s apart). RoPE sees the latent frames ``1 / history_rate_hz`` apart,
since the DiT is told a frame rate of ``temporal_compression x history_rate_hz``.

At denoise step ``k`` (1 = the first step, the paper's default) the sampler first runs ``k - 1``
Euler steps of the ``sampling_steps``-step schedule that video generation uses (the same
:class:`~drivelaw.diffusion.schedules.FlowSchedule`, the same token-count shift, or the same
``sampling_shift`` override; or, with ``sampling_schedule: linear_quadratic``, the official
pipelines' :class:`~drivelaw.diffusion.schedules.LinearQuadraticSchedule`, on which the official
planner's features are taken: 10 steps, step 10 at sigma 0.347), then one DiT pass whose per-block hidden
states ``(B, N, D)`` are captured by forward hooks on ``transformer_blocks[i]``. Tokens are
ordered (frame, row, column); ``pool`` averages ``pool x pool`` spatial neighbourhoods per frame;
``tokens`` keeps all of them, or only those of the history or of the future latent frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn

from drivelaw.diffusion.flow import conditioning_frame_mask
from drivelaw.diffusion.keyed_noise import keyed_randn
from drivelaw.diffusion.sampler import FlowEulerSampler
from drivelaw.diffusion.schedules import LTX_VIDEO_091, FlowSchedule, LinearQuadraticSchedule
from drivelaw.models.text import PromptEncoder
from drivelaw.models.vae import VideoVAE
from drivelaw.models.video_dit import VideoDiT


@contextmanager
def capture_blocks(dit: VideoDiT, blocks: Sequence[int]):
    """Collect the outputs ``(B, N, D)`` of ``dit.blocks[i]`` for ``i in blocks`` into a dict."""
    captured: dict[int, torch.Tensor] = {}
    handles = [
        dit.blocks[index].register_forward_hook(lambda _m, _i, output, index=index: captured.__setitem__(index, output))
        for index in blocks
    ]
    try:
        yield captured
    finally:
        for handle in handles:
            handle.remove()


def pool_tokens(tokens: torch.Tensor, frames: int, height: int, width: int, pool: int) -> torch.Tensor:
    """Average ``pool x pool`` spatial neighbourhoods: ``(B, F*h*w, D)`` -> ``(B, F*(h/p)*(w/p), D)``."""
    if pool == 1:
        return tokens
    batch, _, dim = tokens.shape
    grid = tokens.view(batch, frames, height, width, dim).permute(0, 1, 4, 2, 3).flatten(0, 1)  # (B*F, D, h, w)
    pooled = F.avg_pool2d(grid, pool, ceil_mode=True)  # (B*F, D, h', w')
    return pooled.unflatten(0, (batch, frames)).permute(0, 1, 3, 4, 2).reshape(batch, -1, dim)


class VideoDiTFeatures(nn.Module):
    """Feature source for the planner: ``forward(history, prompts) -> [(B, N, D)] * len(blocks)``."""

    def __init__(
        self,
        vae: VideoVAE,
        dit: VideoDiT,
        text: PromptEncoder,
        blocks: Sequence[int] | None = None,
        denoise_step: int = 1,
        sampling_steps: int = 30,
        sampling_shift: float | None = None,
        future_frames: int = 8,
        history_rate_hz: float = 2.0,
        pool: int = 1,
        schedule: FlowSchedule | LinearQuadraticSchedule = LTX_VIDEO_091,
        tokens: str = "all",
        constant_prompt: str | None = None,
    ) -> None:
        super().__init__()
        self.vae, self.dit, self.text = vae, dit, text
        depth = len(dit.blocks)
        self.blocks = list(range(depth)) if blocks is None else list(blocks)
        bad = [b for b in self.blocks if not 0 <= b < depth]
        if bad or not self.blocks:
            raise ValueError(f"feature blocks {bad or self.blocks} are outside the Video DiT's 0..{depth - 1}")
        if not 1 <= denoise_step <= sampling_steps:
            raise ValueError(f"denoise_step={denoise_step} must be in 1..sampling_steps={sampling_steps}")
        if pool < 1 or future_frames < 1:
            raise ValueError(f"pool={pool} and future_frames={future_frames} must be >= 1")
        self.denoise_step = denoise_step
        self.sampler = FlowEulerSampler(sampling_steps, schedule)
        self.sampling_steps = sampling_steps
        self.sampling_shift = sampling_shift
        if tokens not in ("all", "history", "future"):
            raise ValueError(f"feature tokens must be all, history or future, got {tokens!r}")
        self.tokens = tokens
        self.future_frames = future_frames
        self.history_rate_hz = history_rate_hz
        self.pool = pool
        self.constant_prompt = constant_prompt
        self.last_feature_sigma: float | None = None
        """Noise level of the generated tokens in the last captured pass (None before the first): what
        feature shards and the test report record, since with a token-count shift it depends on the frames."""

    @property
    def feature_dims(self) -> tuple[int, ...]:
        return (self.dit.hidden_size,) * len(self.blocks)

    @property
    def levels(self) -> int:
        return len(self.blocks)

    @property
    def fps(self) -> float:
        return self.vae.temporal_compression * self.history_rate_hz

    def step_sigmas(self, num_tokens: int) -> list[float]:
        """The generation schedule's levels ``[sampling_steps + 1]`` for ``num_tokens`` latent tokens."""
        self.sampler.set_timesteps(self.sampling_steps, num_tokens=num_tokens, shift=self.sampling_shift)
        return self.sampler.sigma_values

    def feature_sigma(self, latent_shape: tuple[int, int, int]) -> float:
        """Noise level of the generated tokens at the denoise step, for latents ``(F, h, w)`` (history + future)."""
        frames, height, width = latent_shape
        return self.step_sigmas(frames * height * width)[self.denoise_step - 1]

    def encode_history(self, history: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """``(B, 3, T, H, W)`` -> normalized latents ``(B, C, T, h, w)``, one latent frame per image
        (the posterior mean; a sample drawn from ``generator`` when given)."""
        batch, _, frames, height, width = history.shape
        single = history.permute(0, 2, 1, 3, 4).reshape(batch * frames, 3, 1, height, width)  # (B*T, 3, 1, H, W)
        latents = self.vae.encode(single, generator=generator)  # (B*T, C, 1, h, w)
        return latents.squeeze(2).unflatten(0, (batch, frames)).permute(0, 2, 1, 3, 4)  # (B, C, T, h, w)

    def forward(
        self,
        history: torch.Tensor | None = None,
        prompts: list[str] | None = None,
        history_latents: torch.Tensor | None = None,
        prompt_embeds: torch.Tensor | None = None,
        prompt_mask: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        noise_keys: Sequence[str] | None = None,
        noise_salt: str = "video-features",
    ) -> list[torch.Tensor]:
        """Per-block features at the denoise step.

        Takes raw ``history`` frames ``(B, 3, T, H, W)`` and ``prompts``, or their cached encodings
        ``history_latents`` ``(B, C, T, h, w)`` and ``prompt_embeds`` / ``prompt_mask``. With
        ``noise_keys`` (one per sample) the future latents' noise is drawn per key
        (:func:`~drivelaw.diffusion.keyed_noise.keyed_randn`, salted with ``noise_salt``), else from
        ``generator``.
        """
        if history_latents is None:
            history_latents = self.encode_history(history)
        if prompt_embeds is None:
            if self.constant_prompt is not None:  # one prompt for every sample (the official code's), whatever the batch says
                prompts = [self.constant_prompt] * (history_latents.shape[0])
            prompt_embeds, prompt_mask = self.text(list(prompts))
        batch, channels, past, height, width = history_latents.shape
        dtype = next(self.dit.parameters()).dtype
        history_latents = history_latents.to(dtype)
        noise_shape = (channels, self.future_frames, height, width)
        if noise_keys is not None:
            noise = keyed_randn(noise_keys, noise_shape, noise_salt, history_latents.device, dtype)
        else:
            noise = torch.randn((batch, *noise_shape), generator=generator, device=history_latents.device, dtype=dtype)
        latents = torch.cat([history_latents, noise], dim=2)  # (B, C, T + F, h, w)
        return self.features_from_latents(latents, past, prompt_embeds, prompt_mask)

    def features_from_latents(
        self, latents: torch.Tensor, past: int, prompt_embeds: torch.Tensor, prompt_mask: torch.Tensor
    ) -> list[torch.Tensor]:
        """Per-block features of ``latents`` ``(B, C, T + F, h, w)``: ``past`` clean history latent
        frames, then the future frames' noise; the ``denoise_step - 1`` steps, then the captured pass."""
        batch, _, frames, height, width = latents.shape
        dtype = next(self.dit.parameters()).dtype
        latents = latents.to(dtype)
        clean = conditioning_frame_mask((batch, frames, height, width), past, latents.device)  # (B, T+F, h, w)
        prompt_embeds = prompt_embeds.to(dtype)

        def denoise(x, sigma):
            return self.dit(x, sigma.to(dtype), prompt_embeds, prompt_mask, self.fps)

        sigmas = self.step_sigmas(frames * height * width)
        for index in range(self.denoise_step - 1):
            sigma = torch.where(clean, 0.0, sigmas[index]).to(dtype)
            sigma_next = torch.where(clean, 0.0, sigmas[index + 1]).to(dtype)
            latents = torch.where(clean.unsqueeze(1), latents, self.sampler.step(denoise(latents, sigma), sigma, sigma_next, latents))
        self.last_feature_sigma = float(sigmas[self.denoise_step - 1])
        sigma = torch.where(clean, 0.0, self.last_feature_sigma).to(dtype)  # (B, T+F, h, w)
        with capture_blocks(self.dit, self.blocks) as captured:
            denoise(latents, sigma)
        keep = {"all": slice(0, frames), "history": slice(0, past), "future": slice(past, frames)}[self.tokens]
        kept = keep.stop - keep.start
        return [
            pool_tokens(captured[b].unflatten(1, (frames, -1))[:, keep].flatten(1, 2), kept, height, width, self.pool)
            for b in self.blocks
        ]
