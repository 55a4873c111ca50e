"""Per-token, per-channel standardization of the planner's scene features.

A VAE trained for reconstruction on little data encodes a scene as a small variation on a large
per-position constant (the mean road, sky and verge at each token). The Action DiT's per-token
LayerNorm keeps that constant, so the planner can treat the features as a bias and plan from ego
status alone. ``(feature - mean) / std`` with one mean and std per (token, channel) of each level,
fitted on training features like :class:`~drivelaw.models.trajectory_norm.TrajectoryNormalizer`,
removes it. Measured on the synthetic world (docs/tiny_chain.md, section 4): the same VAE
latents went from a derangement penalty of +0.01 +- 0.01 m to +0.11 +- 0.03 m; per channel alone
(statistics shared over tokens) did not help (+0.01 +- 0.01 m).

The buffers hold ``2 x N_l x C_l`` numbers per level: small on the tiny preset, but the paper
preset's 28 levels x 6144 tokens x 2048 channels would be 2.8 GB, so pool the tokens
(``feature_pool``) or pick blocks (``feature_blocks``) before turning it on there.
The statistics are buffers, sized on the first fit or when a checkpoint is loaded.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from torch import Tensor, nn

MIN_STD = 1e-3
"""Floor of each fitted std: a token channel that never varies is left near its scale."""


class FeatureNormalizer(nn.Module):
    """``normalize(features)[l] = (features[l] - mean_l) / std_l``, ``mean_l``, ``std_l`` of shape ``(N_l, C_l)``."""

    def __init__(self, levels: int, min_std: float = MIN_STD):
        super().__init__()
        if levels < 1:
            raise ValueError(f"FeatureNormalizer needs at least one feature level, got {levels}")
        self.levels = levels
        self.min_std = min_std
        for level in range(levels):
            self.register_buffer(f"mean_{level}", torch.zeros(0))
            self.register_buffer(f"std_{level}", torch.zeros(0))
        self.register_buffer("fitted", torch.tensor(False))

    @staticmethod
    def moments(features: Sequence[Tensor]) -> list[Tensor]:
        """Per level ``(3, N_l, C_l)`` float64 sums over the batch: count, sum, sum of squares."""
        out = []
        for level in features:
            values = level.detach().to(torch.float64)  # (B, N, C)
            count = torch.full(values.shape[1:], float(values.shape[0]), dtype=torch.float64, device=values.device)
            out.append(torch.stack([count, values.sum(0), values.pow(2).sum(0)]))
        return out

    @torch.no_grad()
    def fit_moments(self, moments: Sequence[Tensor]) -> FeatureNormalizer:
        """Set the statistics from summed :meth:`moments` (over batches, and ranks)."""
        if len(moments) != self.levels:
            raise ValueError(f"got moments of {len(moments)} feature levels; this normalizer has {self.levels}")
        for level, (count, total, total_sq) in enumerate(moments):
            if float(count.min()) < 2:
                raise ValueError("FeatureNormalizer.fit needs at least two samples")
            mean = total / count
            std = (total_sq / count - mean.pow(2)).clamp_min(0).sqrt().clamp_min(self.min_std)
            setattr(self, f"mean_{level}", mean.float())
            setattr(self, f"std_{level}", std.float())
        self.fitted.fill_(True)
        return self

    @classmethod
    def summed_moments(cls, batches: Iterable[Sequence[Tensor]]) -> list[Tensor]:
        """:meth:`moments` summed over feature batches ``[[(B, N_l, C_l)] per level] per batch``."""
        total = None
        for features in batches:
            moments = cls.moments(features)
            total = moments if total is None else [a + b for a, b in zip(total, moments)]
        if total is None:
            raise ValueError("FeatureNormalizer: no feature batch to fit the statistics on")
        return total

    def fit(self, batches: Iterable[Sequence[Tensor]]) -> FeatureNormalizer:
        """Fit from feature batches ``[[(B, N_l, C_l)] per level] per batch``."""
        return self.fit_moments(self.summed_moments(batches))

    def normalize(self, features: Sequence[Tensor]) -> list[Tensor]:
        """``[(B, N_l, C_l)]`` -> standardized, same shapes and dtypes."""
        if not bool(self.fitted):
            raise RuntimeError("FeatureNormalizer is not fitted: fit it on training features, or load a checkpoint that holds its statistics")
        out = []
        for level, values in enumerate(features):
            mean, std = getattr(self, f"mean_{level}"), getattr(self, f"std_{level}")
            if values.shape[1:] != mean.shape:
                raise ValueError(
                    f"feature level {level} has tokens x channels {tuple(values.shape[1:])}; the normalizer was fitted on "
                    f"{tuple(mean.shape)} (another resolution, pooling, token choice or history length)"
                )
            out.append((values - mean.to(values)) / std.to(values))
        return out

    def blank(self, features: Sequence[Tensor]) -> list[Tensor]:
        """Features that normalize to zero (the training mean): the "no information" input."""
        return [getattr(self, f"mean_{level}").to(values).expand_as(values) for level, values in enumerate(features)]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # The statistics' shapes come from the data: take them from the checkpoint before loading.
        for level in range(self.levels):
            for name in (f"mean_{level}", f"std_{level}"):
                if prefix + name in state_dict:
                    setattr(self, name, torch.empty_like(state_dict[prefix + name], device=getattr(self, name).device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def extra_repr(self) -> str:
        return f"levels={self.levels}, min_std={self.min_std}, fitted={bool(self.fitted)}"
