"""Losses of VAE training (stage 0) beyond pixels and KL: the video-DWT loss and the paired
"reconstruction GAN" discriminator of LTX-Video / DriveLaW (paper appendix A.1).

- :func:`video_dwt_loss`: one level of the 3D Haar wavelet transform splits a clip into eight
  sub-bands (low/high in time x height x width); the loss is the L1 distance per sub-band,
  averaged over the eight, so the seven high-frequency bands weigh as much as the low one (a
  plain pixel loss is dominated by the low band, where most of the energy is).
- :func:`local_contrast` / :func:`detail_weighted_l1`: pixel L1 weighted up where the input
  differs from its own local mean (cars, lamps, lane edges). A plain L1 is dominated by the large
  flat regions (sky, road, grass), so a VAE trained for a short budget learns them first and
  decodes small objects as the background; the weight makes it spend capacity on them early.
- :class:`PairedDiscriminator`: a 3D patch discriminator that sees the input and its
  reconstruction side by side (channel-concatenated) and tells which of the two is the real one.
  Judging the pair, not a lone sample, makes it look at the differences, which is what a
  reconstruction GAN needs; it is trained with the hinge loss of :func:`hinge_discriminator_loss`.

Shapes: videos ``(B, 3, T, H, W)`` in [-1, 1].
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _haar_split(x: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Orthonormal Haar low / high halves along ``dim`` (length even)."""
    even, odd = x.unfold(dim, 2, 2).unbind(-1)
    return (even + odd) * 0.5**0.5, (even - odd) * 0.5**0.5


def haar_dwt3d(video: torch.Tensor) -> torch.Tensor:
    """One level of the 3D Haar transform: ``(B, C, T, H, W)`` -> ``(B, 8, C, T/2, H/2, W/2)``.

    Odd sizes are padded by repeating the last frame / row / column. Sub-band ``k`` has bits
    (time, height, width) = high-pass where set: index 0 is the low band.
    """
    pads = [0, video.shape[-1] % 2, 0, video.shape[-2] % 2, 0, video.shape[-3] % 2]
    if any(pads):
        video = F.pad(video, pads, mode="replicate")
    bands = [video]
    for dim in (2, 3, 4):  # time, height, width
        bands = [half for band in bands for half in _haar_split(band, dim)]
    return torch.stack(bands, dim=1)


def video_dwt_loss(reconstruction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over the eight 3D Haar sub-bands of their L1 error (a scalar, float32)."""
    difference = haar_dwt3d(reconstruction.float()) - haar_dwt3d(target.float())  # (B, 8, C, T', H', W')
    return difference.abs().mean(dim=(0, 2, 3, 4, 5)).mean()


def local_contrast(video: torch.Tensor, kernel: int = 9) -> torch.Tensor:
    """Per-pixel contrast ``(B, 1, T, H, W)``: the L1 distance (summed over channels) of each pixel
    of ``video`` ``(B, C, T, H, W)`` from the mean of its ``kernel`` x ``kernel`` neighbourhood in
    its own frame (edges replicated). Zero on flat regions, up to ~2 per channel on a lone dot."""
    b, c, t, h, w = video.shape
    frames = video.float().transpose(1, 2).reshape(b * t, c, h, w)
    pad = kernel // 2
    padded = F.pad(frames, (pad, pad, pad, pad), mode="replicate")
    local_mean = _box_mean(_box_mean(padded, kernel, dim=3), kernel, dim=2)  # (B*T, C, H, W)
    contrast = (frames - local_mean).abs().sum(dim=1, keepdim=True)  # (B*T, 1, H, W)
    return contrast.reshape(b, t, 1, h, w).transpose(1, 2)


def _box_mean(x: torch.Tensor, kernel: int, dim: int) -> torch.Tensor:
    """Means of every ``kernel`` consecutive entries along ``dim`` (no padding: that size shrinks by
    ``kernel - 1``), from a running sum: 8x faster on a CPU than ``avg_pool2d``'s 9 x 9 window, which
    took 7 % of ``vae: synthetic``'s training on one thread."""
    running = torch.cumsum(x, dim)
    running = torch.cat([torch.zeros_like(running.narrow(dim, 0, 1)), running], dim)
    size = x.shape[dim] - kernel + 1
    return (running.narrow(dim, kernel, size) - running.narrow(dim, 0, size)) / kernel


def detail_weighted_l1(reconstruction: torch.Tensor, target: torch.Tensor, weight: float, kernel: int = 9) -> torch.Tensor:
    """L1 with per-pixel weights ``1 + weight * contrast / mean(contrast)`` (contrast of ``target``,
    :func:`local_contrast`, mean over the batch), normalized by the mean weight so that its scale
    matches a plain L1's: ``weight = 0`` is plain L1. A scalar, float32."""
    error = (reconstruction.float() - target.float()).abs()
    if weight == 0:
        return error.mean()
    contrast = local_contrast(target, kernel)
    pixel_weight = 1.0 + weight * contrast / contrast.mean().clamp_min(1e-6)
    return (error * pixel_weight).mean() / pixel_weight.mean()


def detail_psnr(reconstruction: torch.Tensor, target: torch.Tensor, threshold: float = 0.3, kernel: int = 9) -> torch.Tensor:
    """PSNR in dB over the detailed pixels only (``local_contrast(target) > threshold``: objects,
    lamps, lane edges), pooled over the batch; whole-clip PSNR hides a VAE that paints every
    object as road. A scalar; NaN when no pixel passes the threshold."""
    mask = local_contrast(target, kernel) > threshold  # (B, 1, T, H, W)
    squared = (reconstruction.float() - target.float()).pow(2).mean(dim=1, keepdim=True)
    if not mask.any():
        return squared.new_tensor(float("nan"))
    return 10.0 * torch.log10(4.0 / squared[mask].mean().clamp_min(1e-10))


class PairedDiscriminator(nn.Module):
    """3D patch discriminator over ``(input, reconstruction)`` pairs: ``(B, 6, T, H, W) -> (B, 1, t, h, w)``.

    Logits are high where the first half of the channels is the real clip.
    """

    def __init__(self, channels: int = 64, layers: int = 3) -> None:
        super().__init__()
        blocks: list[nn.Module] = []
        width_in = 6
        for index in range(layers):
            width_out = channels * 2 ** min(index, 2)
            stride = (1, 2, 2) if index == 0 else (2, 2, 2)
            blocks += [nn.Conv3d(width_in, width_out, 3, stride=stride, padding=1), nn.GroupNorm(min(32, width_out // 4), width_out), nn.SiLU()]
            width_in = width_out
        blocks.append(nn.Conv3d(width_in, 1, 3, padding=1))
        self.net = nn.Sequential(*blocks)

    def forward(self, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([first, second], dim=1))

    def logits_for(self, real: torch.Tensor, fake: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits of the two orders: ``(real, fake)`` should score high, ``(fake, real)`` low."""
        return self(real, fake), self(fake, real)


def hinge_discriminator_loss(real_first: torch.Tensor, fake_first: torch.Tensor) -> torch.Tensor:
    """Hinge loss of the discriminator: ``relu(1 - D(real, fake)) + relu(1 + D(fake, real))``, averaged."""
    return 0.5 * (F.relu(1.0 - real_first).mean() + F.relu(1.0 + fake_first).mean())


def generator_adversarial_loss(real_first: torch.Tensor, fake_first: torch.Tensor) -> torch.Tensor:
    """The autoencoder's side: make the discriminator take the reconstruction for the real clip."""
    return 0.5 * (real_first.mean() - fake_first.mean())
