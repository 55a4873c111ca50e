"""Frechet distance: agreement with an independent scipy computation, closed forms, sample counts."""

import numpy as np
import pytest
import torch
from torch import nn

from drivelaw.metrics.frechet import GaussianStats, NotEnoughSamplesError, frechet_distance
from drivelaw.metrics.frechet_metric import FrechetFeatureMetric

scipy_linalg = pytest.importorskip("scipy.linalg")


def scipy_frechet(features1: np.ndarray, features2: np.ndarray) -> float:
    """The classic pytorch-fid/TF formula with scipy's (non-symmetric) sqrtm, float64."""
    mu1, mu2 = features1.mean(0), features2.mean(0)
    sigma1, sigma2 = np.cov(features1, rowvar=False), np.cov(features2, rowvar=False)
    root = scipy_linalg.sqrtm(sigma1 @ sigma2)
    return float(((mu1 - mu2) ** 2).sum() + np.trace(sigma1 + sigma2 - 2 * root.real))


def random_features(seed: int, count: int, dim: int, shift: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    mixing = rng.normal(size=(dim, dim)) / np.sqrt(dim)
    return rng.normal(size=(count, dim)) @ mixing + shift


def stats_of(features: np.ndarray, batches: int = 3) -> GaussianStats:
    stats = GaussianStats.empty(features.shape[1])
    for chunk in np.array_split(features, batches):
        stats.update(torch.from_numpy(chunk).float())
    return stats


def test_matches_scipy_sqrtm_on_random_features():
    first, second = random_features(0, 300, 24), random_features(1, 250, 24, shift=0.3)
    first, second = first.astype(np.float32).astype(np.float64), second.astype(np.float32).astype(np.float64)
    mu1, sigma1 = stats_of(first).mean_cov()
    mu2, sigma2 = stats_of(second).mean_cov()
    np.testing.assert_allclose(sigma1.numpy(), np.cov(first, rowvar=False), rtol=1e-9, atol=1e-12)
    ours = frechet_distance(mu1, sigma1, mu2, sigma2)
    assert ours == pytest.approx(scipy_frechet(first, second), rel=1e-6)


def test_identical_sets_give_zero():
    features = random_features(2, 200, 16)
    mu, sigma = stats_of(features).mean_cov()
    assert abs(frechet_distance(mu, sigma, mu, sigma)) < 1e-9 * float(sigma.trace())


def test_identical_rank_deficient_sets_give_zero():
    # 5 samples of 64-d features: the covariance has rank 4; the result must still be ~0.
    mu, sigma = stats_of(random_features(8, 5, 64), batches=1).mean_cov(min_samples=2)
    assert abs(frechet_distance(mu, sigma, mu, sigma)) < 1e-10 * float(sigma.trace())


def test_diagonal_gaussians_closed_form():
    mu1, mu2 = np.array([0.0, 1.0, -2.0]), np.array([0.5, 1.0, 1.0])
    s1, s2 = np.array([1.0, 4.0, 0.25]), np.array([9.0, 1.0, 0.25])
    expected = ((mu1 - mu2) ** 2).sum() + (s1 + s2 - 2 * np.sqrt(s1 * s2)).sum()
    assert frechet_distance(mu1, np.diag(s1), mu2, np.diag(s2)) == pytest.approx(expected, rel=1e-12)
    assert frechet_distance(torch.tensor(mu1), torch.diag(torch.tensor(s1)), mu1, np.diag(s1)) == pytest.approx(0.0, abs=1e-12)


def test_too_few_samples_names_the_count_needed():
    stats = stats_of(random_features(3, 10, 16))
    with pytest.raises(NotEnoughSamplesError, match="at least 17 samples"):
        stats.mean_cov()
    mean, cov = stats.mean_cov(min_samples=2)  # accepted, singular
    assert mean.shape == (16,) and cov.shape == (16, 16) and cov.dtype == torch.float64


def test_shape_errors():
    with pytest.raises(ValueError, match="means"):
        frechet_distance(np.zeros(3), np.eye(3), np.zeros(4), np.eye(4))
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        GaussianStats.empty(5).update(torch.zeros(2, 4))


def test_merge_equals_union():
    first, second = random_features(4, 40, 6), random_features(5, 30, 6)
    merged = stats_of(first).merge(stats_of(second)).mean_cov()
    union = stats_of(np.vstack([first, second])).mean_cov()
    for a, b in zip(merged, union):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.filterwarnings("ignore:The ``compute`` method")
def test_feature_metric_streams_and_matches_function():
    real, fake = random_features(6, 120, 8), random_features(7, 90, 8, shift=1.0)
    metric = FrechetFeatureMetric(nn.Identity(), num_features=8, verbose=False)
    for chunk in np.array_split(real, 4):
        metric.update(torch.from_numpy(chunk), real=True)
    for chunk in np.array_split(fake, 3):
        metric.update(torch.from_numpy(chunk), real=False)
    assert metric.compute() == pytest.approx(scipy_frechet(real, fake), rel=1e-6)
    assert metric.real_stats.num_samples == 120 and metric.real_sum.dtype == torch.float64
    metric.reset()
    with pytest.raises(NotEnoughSamplesError, match="real: 0 samples"):
        metric.compute()


def test_non_finite_features_are_refused_with_the_count():
    features = torch.zeros(3, 4, dtype=torch.float64)
    features[1, 2] = float("nan")
    with pytest.raises(ValueError, match="real: 1 of 3 feature rows hold NaN or inf"):
        GaussianStats.empty(4, name="real").update(features)



def test_a_single_sample_never_gives_a_covariance():
    stats = stats_of(random_features(8, 1, 3), batches=1)
    with pytest.raises(NotEnoughSamplesError, match="1 samples of 3-d features .* at least 2 samples"):
        stats.mean_cov(min_samples=1)  # N - 1 = 0: the unbiased covariance is undefined, whatever min_samples says
