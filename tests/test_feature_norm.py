"""The planner's per-token, per-channel feature standardization (``feature_norm``)."""

import lightning as L
import pytest
import torch

from drivelaw.data import PlanningDataModule
from drivelaw.lit.planner import ChainedPlanner
from drivelaw.models.feature_norm import FeatureNormalizer

from helpers import write_clip_shards


def levels(batch=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    # a large per-token constant with a small variation on it: what a weak VAE's latents look like
    constant = torch.randn(1, 6, 4, generator=g) * 10
    return [constant + 0.1 * torch.randn(batch, 6, 4, generator=g), torch.randn(batch, 3, 2, generator=g) * 5 + 2]


def test_fitted_features_are_standardized_per_token_and_channel():
    features = levels()
    normalizer = FeatureNormalizer(2).fit([[f[:32] for f in features], [f[32:] for f in features]])  # two batches
    for level in normalizer.normalize(features):
        assert torch.allclose(level.mean(0), torch.zeros(level.shape[1:]), atol=1e-4)
        assert torch.allclose(level.std(0, unbiased=False), torch.ones(level.shape[1:]), atol=1e-3)
    assert all(level.abs().max() < 1e-4 for level in normalizer.normalize(normalizer.blank(features)))


def test_unfitted_or_mismatched_features_are_refused():
    normalizer = FeatureNormalizer(2)
    with pytest.raises(RuntimeError, match="not fitted"):
        normalizer.normalize(levels())
    normalizer.fit([levels()])
    with pytest.raises(ValueError, match=r"level 0 has tokens x channels \(5, 4\)"):
        normalizer.normalize([torch.zeros(2, 5, 4), torch.zeros(2, 3, 2)])


def test_statistics_load_into_a_fresh_normalizer():
    fitted = FeatureNormalizer(2).fit([levels()])
    fresh = FeatureNormalizer(2)
    fresh.load_state_dict(fitted.state_dict())
    features = levels(seed=1)
    assert bool(fresh.fitted)
    assert all(torch.equal(a, b) for a, b in zip(fresh.normalize(features), fitted.normalize(features)))


def test_the_planner_fits_them_at_fit_start_and_keeps_them_in_its_checkpoint(tmp_path):
    shards = write_clip_shards(tmp_path / "clips", shards=1, per_shard=4, num_frames=49, width=64, height=32)
    data = PlanningDataModule(width=64, height=32, train_shards=shards, batch_size=2, num_workers=0)
    model = ChainedPlanner(preset="tiny", video_mode="frozen", sampling_steps=10, normalizer_batches=2, feature_norm=True)
    trainer = L.Trainer(max_steps=2, accelerator="cpu", logger=False, enable_checkpointing=False, limit_val_batches=0,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
    trainer.fit(model, datamodule=data)
    assert bool(model.feature_normalizer.fitted)
    tokens, channels = model.feature_normalizer.mean_0.shape
    assert tokens > 0 and channels == model.features.feature_dims[0]
    trainer.save_checkpoint(tmp_path / "planner.ckpt")
    loaded = ChainedPlanner.load_from_checkpoint(tmp_path / "planner.ckpt", weights_only=False)
    assert torch.equal(loaded.feature_normalizer.std_0, model.feature_normalizer.std_0)
    batch = next(iter(data.train_dataloader()))
    model.eval(), loaded.eval()
    assert torch.equal(loaded.plan(batch), model.plan(batch))


def test_without_it_the_features_reach_the_action_dit_unchanged():
    model = ChainedPlanner(preset="tiny", video_mode="frozen", sampling_steps=10)
    features = [torch.randn(2, 5, 64) for _ in model.features.feature_dims]
    assert model.feature_normalizer is None
    assert model.scene_features(features) is features
    assert all(torch.equal(b, torch.zeros_like(f)) for b, f in zip(model.blank_features(features), features))
