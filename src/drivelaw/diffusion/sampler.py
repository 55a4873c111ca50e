"""Euler sampler for the flow-matching video model, with step hooks.

Conventions are those of ``flow.py``: ``x_s = (1 - s) x0 + s eps``, the denoiser returns
``v = eps - x0`` and one Euler step is ``x <- x + (s_next - s) v``.

Shapes: latents ``(B, C, F, h, w)``; per-token noise levels ``(B, F, h, w)``. A ``denoise`` callable
``denoise(latents, sigma) -> velocity`` is bound by the caller (the DiT with its prompt, guidance,
conditioning); the sampler never builds a model.

Conditioning tokens (the encoded past frames) are marked by ``clean_mask``: they are shown to the
denoiser with sigma 0, and reset to ``clean_latents`` before every step, after the hooks and at
the end, so sampling returns them bit-exact. With ``conditioning_noise_scale`` c > 0 they are shown
as ``clean + c s^2 eps`` instead (fresh eps each step, before the hooks; still labelled sigma 0), as
diffusers' ``LTXConditionPipeline`` does with ``image_cond_noise_scale`` (0.15 there); the returned
conditioning tokens stay the clean ones. A hook whose ``writes_conditioning`` attribute is true (the
release's noise reinjection, ``recipe: official``) may change the conditioning tokens too: the step's
denoiser pass sees its values, which stay until conditioning noise next replaces them (every step with
c > 0, never with c = 0, as in that pipeline); the returned ones are still the clean ones.

The schedule is a :class:`~drivelaw.diffusion.schedules.FlowSchedule` (LTX-Video's, read from the
model folder) or a :class:`~drivelaw.diffusion.schedules.LinearQuadraticSchedule` (the official
DriveLaW pipelines'): ``set_timesteps(num_steps, num_tokens)`` fills the levels from 1 down to 0.
Hybrid decoding (the decoder takes the last step in pixel space) lives in
:meth:`drivelaw.models.vae.VideoVAE.decode`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from diffusers.utils.torch_utils import randn_tensor
from torch import Tensor

from drivelaw.diffusion.flow import SigmaLike, expand_sigma
from drivelaw.diffusion.schedules import LTX_VIDEO_091, FlowSchedule, LinearQuadraticSchedule

Denoiser = Callable[[Tensor, Tensor], Tensor]
"""``denoise(latents (B, C, F, h, w), sigma (B, F, h, w)) -> velocity (B, C, F, h, w)``."""

@dataclass
class StepState:
    """What a step hook sees before step ``index`` (before that step's denoiser pass)."""

    index: int
    """Step number, ``0 .. num_steps - 1``."""
    num_steps: int
    sigma: float
    """Noise level of ``latents`` (of the generated tokens; conditioning tokens are at 0)."""
    sigma_next: float
    """Noise level after this step."""
    latents: Tensor
    """``(B, C, F, h, w)`` at ``sigma``; after an earlier hook, that hook's output."""
    clean_mask: Tensor | None
    """Bool ``(B, 1 or C, F, h, w)``, True on conditioning tokens, or None."""
    denoise: Denoiser
    """The sampler's denoiser; calls made through it are counted in ``velocities_evaluated``."""
    previous_velocity: Tensor | None
    """``(B, C, F, h, w)``: the velocity of the previous Euler step (None at step 0)."""
    generator: torch.Generator | list[torch.Generator] | None
    denoise_unanchored: Denoiser | None = None
    """The same denoiser on the sampled tokens alone, without extra conditioning tokens such as the
    anchor frame (``anchor.py``), counted the same way; None where there are none (use ``denoise``)."""

    def token_sigma(self, sigma: float | None = None) -> Tensor:
        """Per-token noise levels ``(B, F, h, w)`` as the denoiser sees them (0 on clean tokens)."""
        return _token_sigma(self.sigma if sigma is None else sigma, self.latents, self.clean_mask)

    def uniform_sigma(self) -> Tensor:
        """``(B, F, h, w)`` filled with ``sigma``, conditioning tokens included."""
        return _token_sigma(self.sigma, self.latents, None)


StepHook = Callable[[StepState], "Tensor | None"]
"""Called before each step; may return new latents ``(B, C, F, h, w)`` (for example reinjected)."""


@dataclass
class SampleResult:
    """Output of :meth:`FlowEulerSampler.sample`."""

    latents: Tensor
    """``(B, C, F, h, w)``, denoised (the schedule ends at 0)."""
    velocities_evaluated: int
    """Calls of ``denoise``, hooks' calls included (a guided denoiser counts once per call)."""


# --------------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------------


def _normalize_clean_mask(clean_mask: Tensor | None, latents: Tensor) -> Tensor | None:
    """Bool ``(B, 1 or C, F, h, w)`` from a ``(B, F, h, w)`` or 5-d mask."""
    if clean_mask is None:
        return None
    clean_mask = clean_mask.to(device=latents.device, dtype=torch.bool)
    if clean_mask.ndim == latents.ndim - 1:  # (B, F, h, w) -> (B, 1, F, h, w)
        clean_mask = clean_mask.unsqueeze(1)
    if clean_mask.ndim != latents.ndim:
        raise ValueError(
            f"clean_mask {tuple(clean_mask.shape)} does not match latents {tuple(latents.shape)}"
        )
    return clean_mask


def _token_sigma(sigma: float, latents: Tensor, clean_mask: Tensor | None) -> Tensor:
    """``(B, F, h, w)`` filled with ``sigma``, 0 where any channel of a token is conditioning."""
    batch, _, frames, height, width = latents.shape
    token_sigma = torch.full(
        (batch, frames, height, width), sigma, dtype=latents.dtype, device=latents.device
    )
    if clean_mask is not None:
        token_sigma = token_sigma.masked_fill(clean_mask.any(dim=1), 0.0)
    return token_sigma


def guided(denoise_cond: Denoiser, denoise_uncond: Denoiser, scale: float) -> Denoiser:
    """Classifier-free guidance: a denoiser returning ``v_u + scale (v_c - v_u)``.

    ``scale == 1`` returns ``denoise_cond`` itself (no unconditional pass).
    """
    if scale == 1.0:
        return denoise_cond

    def denoise(latents: Tensor, sigma: Tensor) -> Tensor:
        v_uncond = denoise_uncond(latents, sigma)
        v_cond = denoise_cond(latents, sigma)
        return v_uncond + scale * (v_cond - v_uncond)

    return denoise


# --------------------------------------------------------------------------------------------------
# Sampler
# --------------------------------------------------------------------------------------------------


class FlowEulerSampler:
    """Euler integration of ``dx/ds = v`` from s = 1 to 0 on a :class:`FlowSchedule` (or a
    :class:`LinearQuadraticSchedule`).

    Usage mirrors a diffusers scheduler: ``set_timesteps(num_steps, num_tokens)`` fills
    ``self.sigmas`` (``[num_steps + 1]``, from 1 to 0), then either call :meth:`step` yourself or
    run the whole loop with :meth:`sample`.
    """

    def __init__(self, num_steps: int = 30, schedule: FlowSchedule | LinearQuadraticSchedule = LTX_VIDEO_091, num_tokens: int | None = None, shift: float | None = None):
        self.schedule = schedule
        self.set_timesteps(num_steps, num_tokens, shift)

    def set_timesteps(self, num_steps: int, num_tokens: int | None = None, shift: float | None = None) -> None:
        """Levels for ``num_steps`` steps over ``num_tokens`` latent tokens (the shift depends on it
        unless ``shift`` is given; default: the schedule's base token count)."""
        self.num_steps = num_steps
        self.num_tokens = self.schedule.base_image_seq_len if num_tokens is None else num_tokens
        exact = self.schedule.sigmas(num_steps, self.num_tokens, shift=shift, dtype=torch.float64)  # (N + 1,)
        self.sigmas = exact.float()
        # Python floats for hooks and the loop.
        self.sigma_values: list[float] = exact.tolist()

    def step(self, velocity: Tensor, sigma: SigmaLike, sigma_next: SigmaLike, latents: Tensor) -> Tensor:
        """One Euler step ``x + (sigma_next - sigma) v``; sigmas are floats or per token ``(B, F, h, w)``.

        Computed in float32 and cast back to the latents' dtype.
        """
        step_size = expand_sigma(sigma_next, latents.float()) - expand_sigma(sigma, latents.float())
        return (latents.float() + step_size * velocity.float()).to(latents.dtype)

    def sample(
        self,
        denoise: Denoiser,
        latents: Tensor,
        clean_latents: Tensor | None = None,
        clean_mask: Tensor | None = None,
        hooks: Sequence[StepHook] = (),
        generator: torch.Generator | list[torch.Generator] | None = None,
        conditioning_noise_scale: float = 0.0,
        denoise_unanchored: Denoiser | None = None,
    ) -> SampleResult:
        """Run the schedule in ``self.sigmas``.

        Args:
            denoise: ``denoise(latents (B, C, F, h, w), sigma (B, F, h, w)) -> velocity``.
            latents: ``(B, C, F, h, w)`` at noise level 1 (pure noise on the generated tokens).
            clean_latents: ``(B, C, F, h, w)`` holding the conditioning tokens; if None while
                ``clean_mask`` is given, the conditioning values are taken from ``latents``.
            clean_mask: bool ``(B, 1 or C, F, h, w)`` or ``(B, F, h, w)``, True on conditioning tokens.
            hooks: called in order before each step; each may return new latents.
            generator: handed to hooks (for example for reinjection noise); also draws the
                conditioning noise. One generator, or one per sample (row ``i`` drawn from the ``i``-th).
            conditioning_noise_scale: c >= 0: at step level s the conditioning tokens are
                ``clean + c s^2 eps``, eps ~ N(0, 1) of ``latents``' shape drawn from ``generator``
                at the start of each step (0: exactly clean, no draw).
            denoise_unanchored: ``denoise`` without extra conditioning tokens (the anchor frame),
                for hooks that need that pass (``StepState.denoise_unanchored``); None: ``denoise``.
        """
        if conditioning_noise_scale < 0:
            raise ValueError(f"conditioning_noise_scale must be >= 0, got {conditioning_noise_scale}")
        clean_mask = _normalize_clean_mask(clean_mask, latents)
        if clean_latents is not None and clean_mask is None:
            raise ValueError("clean_latents needs a clean_mask saying which tokens are conditioning")
        if clean_mask is not None and clean_latents is None:
            clean_latents = latents.clone()

        def reset_clean(current: Tensor, conditioning: Tensor | None = None) -> Tensor:
            if clean_mask is None:
                return current
            return torch.where(clean_mask, clean_latents if conditioning is None else conditioning, current)

        def noised_conditioning(sigma: float) -> Tensor | None:
            if clean_mask is None or conditioning_noise_scale == 0:
                return None
            noise = randn_tensor(latents.shape, generator=generator, device=latents.device, dtype=latents.dtype)
            # The noise shrinks with s^2, so the last steps see nearly clean conditioning.
            return clean_latents + (conditioning_noise_scale * sigma**2) * noise

        evaluations = 0

        def counted(function: Denoiser) -> Denoiser:
            def run(current: Tensor, sigma: Tensor) -> Tensor:
                nonlocal evaluations
                evaluations += 1
                return function(current, sigma)

            return run

        counted_denoise = counted(denoise)
        counted_unanchored = None if denoise_unanchored is None else counted(denoise_unanchored)
        sigmas = self.sigma_values
        latents = reset_clean(latents)
        previous_velocity = None
        carried = None  # conditioning values a hook wrote, kept while no conditioning noise replaces them
        for index in range(self.num_steps):
            sigma, sigma_next = sigmas[index], sigmas[index + 1]
            conditioning = noised_conditioning(sigma)  # None: the clean tokens
            if conditioning is None:
                conditioning = carried
            latents = reset_clean(latents, conditioning)
            state = StepState(
                index=index,
                num_steps=self.num_steps,
                sigma=sigma,
                sigma_next=sigma_next,
                latents=latents,
                clean_mask=clean_mask,
                denoise=counted_denoise,
                denoise_unanchored=counted_unanchored,
                previous_velocity=previous_velocity,
                generator=generator,
            )
            wrote_conditioning = False
            for hook in hooks:
                new_latents = hook(state)
                if new_latents is not None:
                    state.latents = new_latents
                    wrote_conditioning |= bool(getattr(hook, "writes_conditioning", False))
            if wrote_conditioning:
                latents = state.latents  # the denoiser sees the hook's conditioning values
                if clean_mask is not None and conditioning_noise_scale == 0:
                    carried = latents
            else:
                latents = reset_clean(state.latents, conditioning)

            token_sigma = _token_sigma(sigma, latents, clean_mask)  # (B, F, h, w)
            token_sigma_next = _token_sigma(sigma_next, latents, clean_mask)  # (B, F, h, w)
            velocity = counted_denoise(latents, token_sigma)  # (B, C, F, h, w)
            latents = reset_clean(self.step(velocity, token_sigma, token_sigma_next, latents), carried)
            previous_velocity = velocity

        return SampleResult(latents=reset_clean(latents), velocities_evaluated=evaluations)
