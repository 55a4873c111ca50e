"""Stage 0: the VAE's losses, its LightningModule (GAN on and off), latent statistics, export, and
the presets held against LTX-Video 0.9.1's configs."""

import json

import lightning as L
import pytest
import torch
from diffusers import AutoencoderKLLTXVideo, LTXVideoTransformer3DModel
from transformers import T5Config

from drivelaw.lit.vae import VideoAutoencoder, psnr
from drivelaw.models.presets import video_preset
from drivelaw.models.vae_losses import (
    PairedDiscriminator,
    detail_psnr,
    detail_weighted_l1,
    haar_dwt3d,
    hinge_discriminator_loss,
    local_contrast,
    video_dwt_loss,
)

# ---------------------------------------------------------------------------------------------
# LTX-Video 0.9.1's configs as its folders hold them (vae/config.json, transformer/config.json,
# text_encoder/config.json of google/t5-v1_1-xxl), written out here, not imported from the code.
# ---------------------------------------------------------------------------------------------

LTX_091_VAE_CONFIG = {
    "in_channels": 3, "out_channels": 3, "latent_channels": 128,
    "block_out_channels": [128, 256, 512, 512], "decoder_block_out_channels": [256, 512, 1024],
    "layers_per_block": [4, 3, 3, 3, 4], "decoder_layers_per_block": [5, 6, 7, 8],
    "spatio_temporal_scaling": [True, True, True, False], "decoder_spatio_temporal_scaling": [True, True, True],
    "decoder_inject_noise": [True, True, True, False], "upsample_residual": [True, True, True],
    "upsample_factor": [2, 2, 2], "timestep_conditioning": True, "patch_size": 4, "patch_size_t": 1,
    "resnet_norm_eps": 1e-6, "scaling_factor": 1.0, "encoder_causal": True, "decoder_causal": False,
    "down_block_types": ["LTXVideoDownBlock3D"] * 4, "downsample_type": ["conv"] * 4,
}  # fmt: skip
LTX_091_TRANSFORMER_CONFIG = {
    "in_channels": 128, "out_channels": 128, "patch_size": 1, "patch_size_t": 1, "num_attention_heads": 32,
    "attention_head_dim": 64, "cross_attention_dim": 2048, "num_layers": 28, "activation_fn": "gelu-approximate",
    "qk_norm": "rms_norm_across_heads", "norm_elementwise_affine": False, "norm_eps": 1e-6, "caption_channels": 4096,
    "attention_bias": True, "attention_out_bias": True,
}  # fmt: skip
T5_XXL_ENCODER_CONFIG = {
    "d_model": 4096, "d_kv": 64, "d_ff": 10240, "num_layers": 24, "num_heads": 64,
    "relative_attention_num_buckets": 32, "relative_attention_max_distance": 128, "dropout_rate": 0.1,
    "layer_norm_epsilon": 1e-6, "feed_forward_proj": "gated-gelu", "dense_act_fn": "gelu_new", "is_gated_act": True,
}  # fmt: skip


def built_config(model_class, kwargs: dict) -> dict:
    with torch.device("meta"):
        model = model_class(**kwargs)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dict(model.config).items()}


def test_paper_vae_preset_is_ltx_091():
    config = built_config(AutoencoderKLLTXVideo, video_preset("paper").vae)
    for key, value in LTX_091_VAE_CONFIG.items():
        assert config[key] == value, key
    with torch.device("meta"):
        vae = AutoencoderKLLTXVideo(**video_preset("paper").vae)
    assert vae.latents_mean.shape == vae.latents_std.shape == (128,)
    assert vae.spatial_compression_ratio == 32 and vae.temporal_compression_ratio == 8
    assert 9.0e8 < sum(p.numel() for p in vae.parameters()) < 9.7e8  # 0.9.1's ~935M (issue: 371M before)


def test_paper_transformer_preset_is_ltx_091():
    config = built_config(LTXVideoTransformer3DModel, video_preset("paper").transformer)
    for key, value in LTX_091_TRANSFORMER_CONFIG.items():
        assert config[key] == value, key


def test_paper_text_encoder_preset_is_t5_v1_1_xxl():
    config = T5Config(vocab_size=32128, **video_preset("paper").text_encoder).to_dict()
    for key, value in T5_XXL_ENCODER_CONFIG.items():
        assert config[key] == value, key
    assert video_preset("paper").max_prompt_tokens == 128


def test_tiny_vae_keeps_the_091_structure():
    tiny, paper = video_preset("tiny").vae, video_preset("paper").vae
    structural = ("spatio_temporal_scaling", "decoder_spatio_temporal_scaling", "decoder_inject_noise", "upsample_residual",
                  "upsample_factor", "timestep_conditioning", "encoder_causal", "decoder_causal")  # fmt: skip
    assert all(tiny[key] == paper[key] for key in structural)
    # 2x2 patches instead of 4x4: 16x in space, so a 128x64 frame keeps an 8x4 latent grid (presets.py)
    assert (tiny["patch_size"], paper["patch_size"]) == (2, 4) and tiny["patch_size_t"] == paper["patch_size_t"]


# ---------------------------------------------------------------------------------------------
# losses
# ---------------------------------------------------------------------------------------------


def test_haar_dwt3d_is_orthonormal_and_has_eight_bands():
    video = torch.randn(2, 3, 8, 16, 32, generator=torch.Generator().manual_seed(0))
    bands = haar_dwt3d(video)
    assert bands.shape == (2, 8, 3, 4, 8, 16)
    torch.testing.assert_close(bands.pow(2).sum(), video.pow(2).sum())  # energy preserved
    flat = torch.ones(1, 3, 8, 16, 32)
    assert haar_dwt3d(flat)[:, 1:].abs().max() < 1e-6  # a constant clip has no high band
    assert haar_dwt3d(torch.randn(1, 3, 9, 17, 31)).shape == (1, 8, 3, 5, 9, 16)  # odd sizes padded


def test_dwt_loss_weighs_high_bands_like_the_low_band():
    target = torch.zeros(1, 3, 8, 16, 16)
    checker = torch.zeros_like(target)
    checker[..., ::2, :] = 0.1  # a row-wise high-frequency error only
    offset = torch.full_like(target, 0.1 / 2**0.5)  # a low-frequency error of the same energy... roughly
    assert video_dwt_loss(checker, target) > 0 and video_dwt_loss(target, target) == 0
    assert video_dwt_loss(checker, target) > 0.5 * video_dwt_loss(offset, target)


def scene_with_a_lamp() -> torch.Tensor:
    """A flat grey clip ``(1, 3, 2, 32, 32)`` with one bright 2x2 "lamp": 4 detailed pixels of 1024."""
    clip = torch.zeros(1, 3, 2, 32, 32)
    clip[..., 10:12, 20:22] = 1.0
    return clip


def test_detail_weighted_l1_weighs_an_object_above_the_background():
    target = scene_with_a_lamp()
    lamp_lost = torch.zeros_like(target)  # the object painted as background
    background_off = target.clone()
    background_off[..., 16:, :16] += 4 / 256  # the same total L1 error, spread over 256 flat pixels
    assert detail_weighted_l1(lamp_lost, target, 0.0).item() == pytest.approx(detail_weighted_l1(background_off, target, 0.0).item(), rel=1e-4)
    assert detail_weighted_l1(lamp_lost, target, 4.0) > 2 * detail_weighted_l1(background_off, target, 4.0)
    assert detail_weighted_l1(target, target, 4.0) == 0


def test_local_contrast_is_the_distance_from_the_mean_of_the_replicate_padded_window():
    video = torch.rand(2, 3, 4, 20, 36, generator=torch.Generator().manual_seed(0)) * 2 - 1
    frames = video.transpose(1, 2).reshape(8, 3, 20, 36)
    window_mean = torch.nn.functional.avg_pool2d(torch.nn.functional.pad(frames, (4, 4, 4, 4), mode="replicate"), 9, stride=1)
    expected = (frames - window_mean).abs().sum(dim=1, keepdim=True).reshape(2, 4, 1, 20, 36).transpose(1, 2)
    torch.testing.assert_close(local_contrast(video), expected, rtol=0, atol=1e-5)
    assert local_contrast(torch.full((1, 3, 2, 16, 16), 0.3)).abs().max() < 1e-6  # flat: zero


def test_detail_psnr_scores_the_object_pixels_only():
    target = scene_with_a_lamp()
    assert detail_psnr(torch.zeros_like(target), target) < 10.0  # the lamp is gone
    blurred_background = target.clone()
    blurred_background[..., 25:, :] += 0.2  # a flat error away from the lamp
    assert detail_psnr(blurred_background, target) > 40.0
    assert torch.isnan(detail_psnr(target, torch.zeros_like(target)))  # no detailed pixel: undefined, not perfect


def test_paired_discriminator_learns_to_tell_the_real_clip():
    torch.manual_seed(0)
    discriminator = PairedDiscriminator(channels=8)
    optimizer = torch.optim.Adam(discriminator.parameters(), lr=1e-3)
    real = torch.rand(4, 3, 5, 16, 16) * 2 - 1
    fake = real.mean(dim=(-1, -2), keepdim=True).expand_as(real)  # blurred "reconstruction"
    losses = []
    for _ in range(30):
        loss = hinge_discriminator_loss(*discriminator.logits_for(real, fake))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


# ---------------------------------------------------------------------------------------------
# the LightningModule
# ---------------------------------------------------------------------------------------------


class ClipBatches(torch.utils.data.IterableDataset):
    def __iter__(self):
        generator = torch.Generator().manual_seed(0)
        for index in range(64):
            base = torch.linspace(-1, 1, 64).view(1, 1, 1, 64).expand(3, 9, 32, 64)
            yield {"video": (base * torch.rand(3, 1, 1, 1, generator=generator)).contiguous(), "key": f"k{index}", "fps": 8.0}


def train(model, steps):
    trainer = L.Trainer(max_steps=steps, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0)  # fmt: skip
    trainer.fit(model, torch.utils.data.DataLoader(ClipBatches(), batch_size=2))
    return trainer


def test_vae_stage_trains_the_vae_and_its_latent_statistics():
    # A short EMA (momentum 0.5): after 12 steps the statistics follow the latest means, not the first.
    model = VideoAutoencoder(
        preset="tiny", optimizer=lambda p: torch.optim.AdamW(p, lr=5e-4), sample_posterior=False, latent_stats_momentum=0.5
    )
    torch.manual_seed(0)  # the noised decoding draws from the global generator: independent of test order
    before = {k: v.clone() for k, v in model.vae.state_dict().items()}
    batch = next(iter(torch.utils.data.DataLoader(ClipBatches(), batch_size=2)))
    first = psnr(model.reconstruct(batch["video"], train=False)["reconstruction"].clamp(-1, 1), batch["video"]).mean()
    train(model, 12)
    after = psnr(model.reconstruct(batch["video"], train=False)["reconstruction"].clamp(-1, 1), batch["video"]).mean()
    assert after > first + 1.0
    assert not torch.equal(before["encoder.conv_in.conv.weight"], model.vae.encoder.conv_in.conv.weight)
    assert not torch.equal(before["latents_mean"], model.vae.latents_mean) and int(model.latent_stats_updates) == 12
    # The statistics are those of the posterior means: normalizing with them gives unit scale.
    means = model.vae.encode(batch["video"]).latent_dist.mode()
    normalized = (means - model.vae.latents_mean.view(1, -1, 1, 1, 1)) / model.vae.latents_std.view(1, -1, 1, 1, 1)
    assert 0.3 < normalized.std().item() < 3.0


def test_latent_statistics_of_a_loaded_vae_start_from_its_own_and_from_scratch_from_the_first_batch(tmp_path):
    """A fine-tuned VAE keeps the statistics its pretrained DiT expects: its first update is one EMA
    step from them, not a copy of one batch's."""
    from drivelaw.models.build import build_vae

    loaded = build_vae(video_preset("tiny")).vae
    channels = loaded.latents_mean.numel()
    loaded.latents_mean.copy_(torch.linspace(-1.0, 1.0, channels))
    loaded.latents_std.copy_(torch.linspace(0.5, 2.0, channels))
    loaded.save_pretrained(tmp_path / "vae")
    means = torch.randn(2, channels, 2, 2, 4, generator=torch.Generator().manual_seed(0)) * 3 + 5
    per_channel = means.transpose(0, 1).flatten(1)
    batch_mean, batch_std = per_channel.mean(dim=1), per_channel.std(dim=1)

    tuned = VideoAutoencoder(preset="tiny", vae=str(tmp_path / "vae"), latent_stats_momentum=0.9)
    torch.testing.assert_close(tuned.vae.latents_mean, torch.linspace(-1.0, 1.0, channels))  # as loaded
    tuned.update_latent_stats(means)
    torch.testing.assert_close(tuned.vae.latents_mean, 0.9 * torch.linspace(-1.0, 1.0, channels) + 0.1 * batch_mean)
    torch.testing.assert_close(tuned.vae.latents_std, 0.9 * torch.linspace(0.5, 2.0, channels) + 0.1 * batch_std)

    scratch = VideoAutoencoder(preset="tiny", latent_stats_momentum=0.9)
    scratch.update_latent_stats(means)
    torch.testing.assert_close(scratch.vae.latents_mean, batch_mean)
    torch.testing.assert_close(scratch.vae.latents_std, batch_std)


def test_gan_turns_on_at_its_step_and_trains_the_discriminator():
    model = VideoAutoencoder(preset="tiny", gan_weight=0.5, gan_start_step=4, discriminator_channels=8)
    before = [p.clone() for p in model.discriminator.parameters()]
    train(model, 3)
    assert all(torch.equal(a, b) for a, b in zip(before, model.discriminator.parameters()))  # off before its step
    train(model, 5)
    assert not all(torch.equal(a, b) for a, b in zip(before, model.discriminator.parameters()))
    assert VideoAutoencoder(preset="tiny").discriminator is None


def test_decoder_timesteps_follow_the_noise_settings():
    model = VideoAutoencoder(preset="tiny", decode_noise_probability=0.5, max_decode_timestep=0.2)
    t = model.decode_timesteps(4000, torch.Generator().manual_seed(0))
    assert 0.4 < (t > 0).float().mean() < 0.6 and t.max() <= 0.2
    assert model.decode_timesteps(8, None) is not None
    with pytest.raises(ValueError, match="max_decode_timestep"):
        VideoAutoencoder(preset="tiny", max_decode_timestep=1.5)


def test_vae_checkpoint_exports_a_vae_folder_that_stages_take(tmp_path):
    from drivelaw.commands.export import export_checkpoint
    from drivelaw.lit.video import VideoWorldModel

    model = VideoAutoencoder(preset="tiny")
    trainer = train(model, 2)
    trainer.save_checkpoint(tmp_path / "vae.ckpt")
    record = export_checkpoint(tmp_path / "vae.ckpt", tmp_path / "out")
    assert record["kind"] == "vae" and (tmp_path / "out" / "vae" / "config.json").is_file()
    assert json.loads((tmp_path / "out" / "drivelaw_export.json").read_text())["parts"] == ["vae"]
    video = VideoWorldModel(preset="tiny", vae=str(tmp_path / "out" / "vae"), history_frames=9)
    torch.testing.assert_close(video.vae.vae.latents_std, model.vae.latents_std)
    with pytest.raises(FileNotFoundError, match="not a diffusers VAE folder"):
        VideoWorldModel(preset="tiny", vae=str(tmp_path), history_frames=9)


def test_synthetic_vae_is_trained_once_cached_and_survives_cli_instantiation(tmp_path, caplog):
    from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters_context

    from drivelaw.data import SyntheticData
    from drivelaw.lit.vae_cache import RECORD, SyntheticVAE, synthetic_vae_folder

    recipe = SyntheticVAE(
        steps=3, warmup_steps=1, cooldown_steps=1, decode_noise_start_step=1, val_batches=1, batch_size=2,
        data=SyntheticData(train_scenes=4, val_scenes=2, frames=9, width=128, height=64, scenes_per_shard=2, seed=3),
    )
    # As inside LightningCLI building another module: its hyper-parameters must not leak into stage 0.
    with _given_hyperparameters_context({"preset": "tiny", "history_frames": 9}, "lightning.pytorch.cli.instantiate"):
        folder = synthetic_vae_folder("tiny", recipe, cache_dir=tmp_path)
    assert "training the tiny VAE once" in caplog.text
    record = json.loads((folder / RECORD).read_text())
    assert record["steps"] == 3 and record["recipe"]["steps"] == 3 and {"val_psnr_db", "val_detail_psnr_db", "val_object_psnr_db"} <= record.keys()
    assert set(record["val_object_psnr_db"]) == {"objects", "vehicle", "signal", "stop_line"}
    assert AutoencoderKLLTXVideo.from_pretrained(folder).config.latent_channels == video_preset("tiny").vae["latent_channels"]
    caplog.clear()
    assert synthetic_vae_folder("tiny", recipe, cache_dir=tmp_path) == folder  # cached: no second training
    assert "training" not in caplog.text
    assert [p.name for p in (tmp_path / "vae").iterdir() if p.suffix != ".lock"] == [folder.name]  # no temporary folder left


def test_synthetic_vae_digest_follows_the_world_version(monkeypatch):
    import drivelaw.lit.vae_cache as vae_cache

    recipe = vae_cache.SyntheticVAE()
    before = recipe.digest("tiny")
    monkeypatch.setattr(vae_cache, "WORLD_VERSION", vae_cache.WORLD_VERSION + 1)
    assert recipe.digest("tiny") != before  # a VAE of an older world is retrained, not reused
    assert recipe.digest("paper") != recipe.digest("tiny")


def test_long_synthetic_vae_overlay_trains_from_scratch_on_its_schedule_and_exports(tmp_path):
    """configs/vae_synthetic_long.yaml (the GPU route to a VAE that keeps the objects) runs through
    the CLI: from scratch, SyntheticVAE's losses, lr 3e-4 that falls to a tenth at its milestone."""
    from pathlib import Path

    from drivelaw.commands.main import main

    configs = Path(__file__).parents[1] / "configs"
    root = tmp_path / "runs"
    args = ["fit", *[a for f in ("stage0_vae", "tiny", "vae_synthetic_long") for a in ("--config", str(configs / f"{f}.yaml"))],
            "--trainer.max_steps=3", "--trainer.limit_val_batches=0", "--trainer.enable_progress_bar=false",
            "--model.init_args.lr_scheduler.init_args.milestones=[2]", "--data.init_args.num_workers=0",
            "--data.init_args.width=64", "--data.init_args.height=32", "--data.init_args.synthetic.width=64",
            "--data.init_args.synthetic.height=32", "--data.init_args.synthetic.train_scenes=4",
            "--data.init_args.synthetic.val_scenes=1", "--data.init_args.synthetic.scenes_per_shard=2",
            "--data.init_args.synthetic.workers=1", f"--data.init_args.cache_dir={tmp_path / 'cache'}",
            f"--trainer.default_root_dir={root}"]  # fmt: skip
    assert main(args) == 0
    (checkpoint,) = root.rglob("last.ckpt")
    saved = torch.load(checkpoint, map_location="cpu", weights_only=True)
    hparams = saved["hyper_parameters"]
    assert hparams["vae"] is None and hparams["detail_weight"] == 4.0 and hparams["sample_posterior"] is False
    (scheduler,) = saved["lr_schedulers"]
    assert scheduler["_last_lr"][0] == pytest.approx(3e-5)  # 3e-4, a tenth after step 2
    assert main(["export", "--ckpt", str(checkpoint), "--out", str(tmp_path / "vae")]) == 0
    assert AutoencoderKLLTXVideo.from_pretrained(tmp_path / "vae" / "vae").config.latent_channels == video_preset("tiny").vae["latent_channels"]


def test_a_training_step_is_one_batch_with_the_gan_on():
    """The discriminator's optimizer step does not count as a training step (it did: Lightning counts
    every optimizer's steps in manual optimization, so 6 steps trained 4 batches here)."""
    model = VideoAutoencoder(preset="tiny", gan_weight=0.5, gan_start_step=2, discriminator_channels=8)
    batches = []
    model.on_train_batch_end = lambda outputs, batch, batch_idx: batches.append(model.trainer.global_step)
    trainer = train(model, 6)
    assert trainer.global_step == 6 and batches == [1, 2, 3, 4, 5, 6]
    assert model.gan_active
