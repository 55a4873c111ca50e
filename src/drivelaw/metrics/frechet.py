"""Frechet distance between Gaussians fitted to features, and streaming Gaussian statistics.

For feature sets summarised as ``N(mu1, S1)`` and ``N(mu2, S2)``::

    FD = ||mu1 - mu2||^2 + tr(S1) + tr(S2) - 2 tr( (S1^1/2 S2 S1^1/2)^1/2 )

The trace term uses the *symmetric* form: ``S1^1/2 S2 S1^1/2`` is symmetric positive
semi-definite with the eigenvalues of ``S1 S2``, so no complex parts or ``sqrtm`` failures of the
non-symmetric ``S1 S2`` form arise. The square roots ``S^1/2`` come from ``eigh`` with negative
(round-off) eigenvalues clipped to 0. The trace of ``(S1^1/2 S2 S1^1/2)^1/2`` is then taken as the
sum of the singular values of ``A = S2^1/2 S1^1/2`` (``A^T A`` is that matrix): the same number as
``sum(sqrt(eigvalsh(S1^1/2 S2 S1^1/2)))``, but singular values carry an absolute error ~eps * |A|
where the square roots of eigenvalues carry ~sqrt(eps) * |S|, which matters when covariances are
(near) singular: for identical rank-deficient sets the eigvalsh route leaves ~1e-7 of the trace,
this one ~1e-14. Everything runs in float64.

:class:`GaussianStats` accumulates ``sum x``, ``sum x x^T`` and the count in float64, so the
statistics stream over batches and add up across processes (the states reduce with ``sum``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor
from torchmetrics import Metric


class NotEnoughSamplesError(ValueError):
    """Fewer samples than a full-rank covariance of the features needs."""


def _as_float64(value: Tensor | np.ndarray) -> Tensor:
    if isinstance(value, Tensor):
        return value.detach().to(torch.float64)
    return torch.as_tensor(np.asarray(value), dtype=torch.float64)


def _symmetric_sqrt(matrix: Tensor) -> Tensor:
    """Principal square root of a symmetric PSD matrix ``(D, D)`` (negative eigenvalues -> 0)."""
    eigenvalues, eigenvectors = torch.linalg.eigh(matrix)
    roots = eigenvalues.clamp(min=0.0).sqrt()
    return (eigenvectors * roots) @ eigenvectors.T


def frechet_distance(
    mu1: Tensor | np.ndarray, sigma1: Tensor | np.ndarray, mu2: Tensor | np.ndarray, sigma2: Tensor | np.ndarray
) -> float:
    """Frechet distance between ``N(mu1, sigma1)`` and ``N(mu2, sigma2)``, computed in float64.

    Args:
        mu1, mu2: means, shape ``(D,)``.
        sigma1, sigma2: covariances, shape ``(D, D)``, symmetric positive semi-definite.
    """
    mu1, sigma1, mu2, sigma2 = (_as_float64(v) for v in (mu1, sigma1, mu2, sigma2))
    if mu1.shape != mu2.shape or mu1.ndim != 1 or sigma1.shape != (mu1.numel(),) * 2 or sigma2.shape != sigma1.shape:
        raise ValueError(
            f"frechet_distance needs means (D,) and covariances (D, D) of one D; got mu1 {tuple(mu1.shape)}, "
            f"sigma1 {tuple(sigma1.shape)}, mu2 {tuple(mu2.shape)}, sigma2 {tuple(sigma2.shape)}"
        )
    sigma1 = (sigma1 + sigma1.T) / 2
    sigma2 = (sigma2 + sigma2.T) / 2
    # tr((S1^1/2 S2 S1^1/2)^1/2) = nuclear norm of S2^1/2 S1^1/2 (see the module docstring).
    trace_sqrt = torch.linalg.svdvals(_symmetric_sqrt(sigma2) @ _symmetric_sqrt(sigma1)).sum()
    mean_term = (mu1 - mu2).square().sum()
    return float(mean_term + sigma1.trace() + sigma2.trace() - 2.0 * trace_sqrt)


class GaussianStats:
    """Streaming mean and covariance of ``D``-dimensional features, float64.

    ``total`` ``(D,)`` is ``sum x``, ``outer`` ``(D, D)`` is ``sum x x^T``, ``count`` ``()`` the
    number of samples. The three tensors may be torchmetrics states (see :meth:`add_states` and
    :meth:`of_metric`): :meth:`update` changes them in place, and their ``sum`` across processes is
    the statistics of the union of the data.
    """

    def __init__(self, total: Tensor, outer: Tensor, count: Tensor, name: str = "features") -> None:
        self.total, self.outer, self.count, self.name = total, outer, count, name

    @classmethod
    def empty(cls, num_features: int, device: torch.device | str | None = None, name: str = "features") -> GaussianStats:
        return cls(
            torch.zeros(num_features, dtype=torch.float64, device=device),
            torch.zeros(num_features, num_features, dtype=torch.float64, device=device),
            torch.zeros((), dtype=torch.float64, device=device),
            name,
        )

    # -- as torchmetrics states -------------------------------------------------------------------

    @staticmethod
    def add_states(metric: Metric, prefix: str, num_features: int) -> None:
        """Register ``{prefix}_sum``, ``{prefix}_outer``, ``{prefix}_count`` on ``metric`` (sum-reduced)."""
        metric.add_state(f"{prefix}_sum", torch.zeros(num_features, dtype=torch.float64), dist_reduce_fx="sum")
        metric.add_state(
            f"{prefix}_outer", torch.zeros(num_features, num_features, dtype=torch.float64), dist_reduce_fx="sum"
        )
        metric.add_state(f"{prefix}_count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    @classmethod
    def of_metric(cls, metric: Metric, prefix: str) -> GaussianStats:
        """A view over the metric's current state tensors (re-read after each sync or reset)."""
        return cls(
            getattr(metric, f"{prefix}_sum"), getattr(metric, f"{prefix}_outer"), getattr(metric, f"{prefix}_count"), prefix
        )

    # -- accumulation -----------------------------------------------------------------------------

    @property
    def num_features(self) -> int:
        return self.total.numel()

    @property
    def num_samples(self) -> int:
        return int(self.count.item())

    def update(self, features: Tensor) -> None:
        """Add samples ``(N, D)`` (any float dtype; accumulated in float64)."""
        if features.ndim != 2 or features.shape[1] != self.num_features:
            raise ValueError(f"{self.name}: expected features (N, {self.num_features}), got {tuple(features.shape)}")
        features = features.detach().to(device=self.total.device, dtype=torch.float64)
        bad = ~torch.isfinite(features).all(dim=1)
        if bool(bad.any()):  # one NaN row would turn the whole distance into NaN at the end of the run
            raise ValueError(
                f"{self.name}: {int(bad.sum())} of {features.shape[0]} feature rows hold NaN or inf; check the "
                "inputs (a diverged generator's NaN pixels) before they reach the detector"
            )
        self.total += features.sum(dim=0)
        self.outer += features.T @ features
        self.count += features.shape[0]

    def merge(self, other: GaussianStats) -> GaussianStats:
        """Statistics of both sample sets (what a cross-process ``sum`` reduction gives)."""
        return GaussianStats(self.total + other.total, self.outer + other.outer, self.count + other.count, self.name)

    def mean_cov(self, min_samples: int | None = None) -> tuple[Tensor, Tensor]:
        """Mean ``(D,)`` and unbiased covariance ``(D, D)``, float64.

        Args:
            min_samples: the fewest samples accepted. ``None`` means ``D + 1``: a covariance
                estimated from ``N`` samples has rank at most ``N - 1``, so ``D``-dim features need
                ``D + 1`` samples for a non-singular one. A lower value (>= 2) accepts a singular
                covariance: the distance still evaluates but is a biased, noisy estimate (smoke tests).
        """
        needed = self.num_features + 1 if min_samples is None else max(2, int(min_samples))
        count = self.num_samples
        if count < needed:
            raise NotEnoughSamplesError(
                f"{self.name}: {count} samples of {self.num_features}-d features give a singular covariance "
                f"(rank <= N - 1); at least {needed} samples are needed"
            )
        mean = self.total / count
        cov = (self.outer - count * torch.outer(mean, mean)) / (count - 1)
        return mean, (cov + cov.T) / 2
