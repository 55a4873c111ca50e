"""Noise reinjection into high-frequency regions (paper sec. 3.3, eq. 6-8); inference only.

Before each of the first ``steps`` denoising steps at noise level ``s`` with latents ``L_s``:

1. estimate the clean latents ``L0_hat = L_s - s v`` (flow convention of ``flow.py``),
2. decode them to frames ``I0_hat = D(L0_hat)`` in [-1, 1] and convert to grayscale ``G_f``,
3. ``H_f = |G_f * K_L|`` with the 3x3 Laplacian ``K_L``; per frame ``tau = beta * std(H_f)``;
   the pixel mask is ``M_f = H_f > tau`` (eq. 6),
4. nearest-downsample the mask to the latent grid (see :func:`to_latent_mask`),
5. ``L'_s = L_s + strength * M * eps`` with ``eps ~ N(0, I)`` (eq. 7-8); conditioning tokens are
   left untouched.

``recipe: official`` runs the step as the released DriveLaW-Video inference does instead
(``_apply_noise_reinjection`` in its copy of diffusers' ``pipeline_ltx_condition.py``): the x0 pass
sees the sampled tokens alone (no anchor frame) all at the step's level ``s`` (history included),
``L0_hat = L_s + s v``; the Laplacian zero-pads, ``tau`` uses the sample std; the mask reaches the
latent grid by ``F.interpolate(mode="nearest")`` over (frames, height, width); and the noise lands
on every sampled token, history included, which the step's denoiser pass then sees. The paper
states none of these; drivelaw's default follows its equations with the choices above.

Everything is vectorized over batch and frames: the Laplacian is one ``conv2d`` over
``(B * T, 1, H, W)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch
import torch.nn.functional as F
from diffusers.utils.torch_utils import randn_tensor
from torch import Tensor

from drivelaw.diffusion.flow import expand_sigma, x0_from_velocity
from drivelaw.diffusion.sampler import StepState

# ITU-R BT.601 luma weights for R, G, B.
BT601_LUMA = (0.299, 0.587, 0.114)

# The 4-neighbour discrete Laplacian.
LAPLACIAN_3X3 = ((0.0, 1.0, 0.0), (1.0, -4.0, 1.0), (0.0, 1.0, 0.0))


def grayscale(frames: Tensor) -> Tensor:
    """BT.601 luma of RGB frames ``(B, 3, T, H, W)``: ``(B, 1, T, H, W)``."""
    weights = torch.tensor(BT601_LUMA, dtype=frames.dtype, device=frames.device).view(1, 3, 1, 1, 1)
    return (frames * weights).sum(dim=1, keepdim=True)


Recipe = Literal["paper", "official"]


def high_frequency_mask(frames: Tensor, beta: float, recipe: Recipe = "paper") -> Tensor:
    """Pixel mask of high-frequency detail (paper eq. 6).

    Args:
        frames: RGB ``(B, 3, T, H, W)`` in [-1, 1].
        beta: threshold factor; a pixel is marked when ``|Laplacian| > beta * std`` of its frame's
            ``|Laplacian|``. A flat frame has std 0 and marks nothing.
        recipe: ``paper``: replicate-padded Laplacian, population std (border pixels see their
            own value outside). ``official``: zero-padded (``conv2d(padding=1)``), sample std
            (``torch.std``), as the released pipeline: the frame border reads as an edge there.

    Returns:
        Bool ``(B, 1, T, H, W)``.
    """
    batch, _, num_frames, height, width = frames.shape
    gray = grayscale(frames.float())  # (B, 1, T, H, W)
    gray = gray.permute(0, 2, 1, 3, 4).reshape(batch * num_frames, 1, height, width)  # (B*T, 1, H, W)
    kernel = torch.tensor(LAPLACIAN_3X3, dtype=gray.dtype, device=gray.device).view(1, 1, 3, 3)
    official = recipe == "official"
    padded = F.pad(gray, (1, 1, 1, 1), mode="constant" if official else "replicate")  # (B*T, 1, H+2, W+2)
    response = F.conv2d(padded, kernel).abs()  # (B*T, 1, H, W)
    tau = beta * response.flatten(1).std(dim=1, correction=1 if official else 0)  # (B*T,)
    mask = response > tau.view(-1, 1, 1, 1)  # (B*T, 1, H, W)
    return mask.view(batch, num_frames, 1, height, width).permute(0, 2, 1, 3, 4)  # (B, 1, T, H, W)


def to_latent_mask(pixel_mask: Tensor, latent_shape: tuple[int, int, int], recipe: Recipe = "paper") -> Tensor:
    """Nearest-downsample a pixel mask ``(B, 1, T, H, W)`` to latents ``(F, h, w)``: float ``(B, 1, F, h, w)``.

    ``recipe: official`` is the released pipeline's ``F.interpolate(size=(F, h, w), mode="nearest")``:
    latent frame ``j`` takes pixel frame ``floor(j T / F)`` (0, 6, 13, 19, 26 for 33 frames in 5),
    which is not a frame that latent frame encodes; spatially the same pixel as below. Otherwise:

    Temporal folding: the LTX VAE is causal, latent frame 0 encodes pixel frame 0 and latent frame
    ``j >= 1`` encodes pixel frames ``r (j - 1) + 1 .. r j`` (``r = 8`` for LTX). Latent frame ``j``
    takes the mask of pixel frame ``r j``, the newest frame it encodes (frame 0 for ``j = 0``).
    ``r = (T - 1) // (F - 1)`` is read from the shapes, so ``T = 1 + r (F - 1)`` is required.

    Spatial: nearest neighbour as in ``F.interpolate(mode="nearest")``, i.e. the top-left pixel of
    each ``(H / h) x (W / w)`` block; ``H`` and ``W`` must be multiples of ``h`` and ``w``.
    """
    if recipe == "official":
        return F.interpolate(pixel_mask.float(), size=tuple(latent_shape), mode="nearest")  # (B, 1, F, h, w)
    num_frames, height, width = pixel_mask.shape[-3:]
    latent_frames, latent_height, latent_width = latent_shape
    if latent_frames > 1:
        temporal_stride = (num_frames - 1) // (latent_frames - 1)
        if temporal_stride < 1 or 1 + temporal_stride * (latent_frames - 1) != num_frames:
            raise ValueError(
                f"{num_frames} pixel frames do not fold causally into {latent_frames} latent frames"
            )
    else:
        temporal_stride = 0
    if height % latent_height or width % latent_width:
        raise ValueError(
            f"pixel size {height}x{width} is not a multiple of latent size {latent_height}x{latent_width}"
        )
    stride_h, stride_w = height // latent_height, width // latent_width
    frame_index = torch.arange(latent_frames, device=pixel_mask.device) * temporal_stride  # (F,)
    picked = pixel_mask.index_select(2, frame_index)  # (B, 1, F, H, W)
    picked = picked[..., ::stride_h, ::stride_w]  # (B, 1, F, h, w)
    return picked.float()


class ReinjectionHook:
    """Step hook that re-noises high-frequency regions before the first ``steps`` sampler steps.

    Args:
        decode: ``decode(latents (B, C, F, h, w)) -> frames (B, 3, T, H, W)`` in [-1, 1], bound by
            the caller (the VAE decoder, with its timestep if it is timestep-conditioned).
        beta: threshold factor of the Laplacian mask (paper default 1.0).
        strength: noise strength ``sigma'`` (paper default 0.3).
        steps: reinject before steps ``0 .. steps - 1`` (paper default 3).
        x0_from: how the clean estimate is obtained. ``"extra_pass"`` (the paper) calls the
            denoiser once more at the current level. ``"previous_step"`` reuses the previous Euler
            step's velocity: that step went from ``x_{k-1}`` at ``s_{k-1}`` with ``v_{k-1}`` to
            ``x_k = x_{k-1} + (s_k - s_{k-1}) v_{k-1}``, so its clean estimate
            ``x_{k-1} - s_{k-1} v_{k-1}`` equals ``x_k - s_k v_{k-1}``, free of charge. Step 0 has
            no previous velocity and falls back to an extra pass.
        x0_estimate: ``"paper"``: ``x0 = x_s - s v`` (the clean estimate). ``"official"``: the
            released code's ``x_s + s v``, which with ``v = eps - x0`` is ``(1 - 2s) x0 + 2s eps``:
            near noise at the first steps, so its mask marks other pixels. With ``recipe: paper``
            that sign is all that changes (the sign ablation). None: the recipe's.
        recipe: ``"paper"`` (drivelaw's step, following eq. 6-8) or ``"official"``: the released
            inference's step in full (module docstring): the x0 pass without the anchor frame and
            with every token at level ``s``, the release's mask arithmetic, and the noise on the
            history tokens too (``writes_conditioning``). Needs ``x0_from: extra_pass``.

    After each call, ``last_mask_fraction`` is the fraction of the latent tokens that may receive
    noise (the generated ones; all sampled ones under ``recipe: official``) that received it (None
    before the first reinjection). With ``keep_masks`` (what ``drivelaw.api`` sets to show them; off
    in evaluation, where they would hold device memory), ``pixel_masks`` holds the pixel masks
    ``(B, 1, T, H, W)`` bool of the last sample's reinjected steps, in step order.
    """

    def __init__(
        self,
        decode: Callable[[Tensor], Tensor],
        beta: float = 1.0,
        strength: float = 0.3,
        steps: int = 3,
        x0_from: Literal["extra_pass", "previous_step"] = "extra_pass",
        x0_estimate: Literal["paper", "official"] | None = None,
        recipe: Recipe = "paper",
    ):
        if x0_from not in ("extra_pass", "previous_step"):
            raise ValueError(f"x0_from must be 'extra_pass' or 'previous_step', got {x0_from!r}")
        if recipe not in ("paper", "official"):
            raise ValueError(f"recipe must be 'paper' or 'official', got {recipe!r}")
        x0_estimate = recipe if x0_estimate is None else x0_estimate
        if x0_estimate not in ("paper", "official"):
            raise ValueError(f"x0_estimate must be 'paper' or 'official' (or null: the recipe's), got {x0_estimate!r}")
        if recipe == "official" and x0_from != "extra_pass":
            raise ValueError(
                f"recipe: official runs the release's extra x0 pass (no anchor, history at the step's level), "
                f"which x0_from={x0_from!r} would skip; set x0_from: extra_pass, or recipe: paper"
            )
        self.x0_estimate = x0_estimate
        self.recipe = recipe
        # The sampler lets this hook's noise on the conditioning tokens reach the step's denoiser pass.
        self.writes_conditioning = recipe == "official"
        self.decode = decode
        self.beta = beta
        self.strength = strength
        self.steps = steps
        self.x0_from = x0_from
        self.last_mask_fraction: float | None = None
        self.keep_masks = False
        self.pixel_masks: list[Tensor] = []

    def estimate_x0(self, state: StepState) -> Tensor:
        """Latents ``(B, C, F, h, w)`` whose decode gives the mask, estimated at ``state.sigma``."""
        if self.recipe == "official":
            # The release's pass: the sampled tokens alone, all labelled s (the history tokens too).
            sigma = state.uniform_sigma()  # (B, F, h, w)
            velocity = (state.denoise_unanchored or state.denoise)(state.latents, sigma)  # (B, C, F, h, w)
        else:
            sigma = state.token_sigma()  # (B, F, h, w), 0 on conditioning tokens
            if self.x0_from == "previous_step" and state.previous_velocity is not None:
                velocity = state.previous_velocity
            else:
                velocity = state.denoise(state.latents, sigma)  # (B, C, F, h, w)
        if self.x0_estimate == "official":  # the released code's sign: (1 - 2s) x0 + 2s eps
            return state.latents + expand_sigma(sigma, state.latents) * velocity
        return x0_from_velocity(state.latents, velocity, sigma)

    @torch.no_grad()
    def __call__(self, state: StepState) -> Tensor | None:
        if state.index >= self.steps:
            return None
        latents = state.latents  # (B, C, F, h, w)
        x0_hat = self.estimate_x0(state)
        frames = self.decode(x0_hat)  # (B, 3, T, H, W)
        pixel_mask = high_frequency_mask(frames, self.beta, self.recipe)  # (B, 1, T, H, W)
        if self.keep_masks:
            self.pixel_masks = [*self.pixel_masks, pixel_mask] if state.index > 0 else [pixel_mask]
        mask = to_latent_mask(pixel_mask, tuple(latents.shape[-3:]), self.recipe).to(latents.dtype)  # (B, 1, F, h, w)
        generated = torch.ones_like(mask, dtype=torch.bool)
        if state.clean_mask is not None and not self.writes_conditioning:
            generated = ~state.clean_mask.any(dim=1, keepdim=True)  # (B, 1, F, h, w)
            mask = mask * generated.to(mask.dtype)
        self.last_mask_fraction = float(mask.sum() / generated.sum().clamp_min(1))

        noise = randn_tensor(latents.shape, generator=state.generator, device=latents.device, dtype=latents.dtype)
        return latents + self.strength * mask * noise  # (B, C, F, h, w)
