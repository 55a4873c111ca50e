"""The video world model on the tiny preset: shapes end to end, clean conditioning, reinjection,
hybrid decoding, export round trip, start-up errors."""

import pytest
import torch
from diffusers import AutoencoderKLLTXVideo, LTXVideoTransformer3DModel

from drivelaw.callbacks import NoiseReinjection
from drivelaw.export import export_video_model
from drivelaw.lit.video import VideoWorldModel
from drivelaw.models.build import build_video_models
from drivelaw.models.video_dit import VideoDiT


def tiny_model(**kwargs) -> VideoWorldModel:
    return VideoWorldModel(preset="tiny", history_frames=9, sampling_steps=4, **kwargs)


def video_batch(batch_size=2, frames=17, height=64, width=128, seed=0) -> dict:
    generator = torch.Generator().manual_seed(seed)
    return {
        "video": torch.rand(batch_size, 3, frames, height, width, generator=generator) * 2 - 1,
        "prompt": ["moving at low speed", "turning left"][:batch_size],
        "key": [f"k{i}" for i in range(batch_size)],
        "fps": 8.0,
    }


@pytest.fixture(scope="module")
def model():
    return tiny_model().eval()


def test_shapes_through_vae_dit_sampler_decoder(model):
    batch = video_batch()
    latents = model.vae.encode(batch["video"])
    assert latents.shape == (2, 16, 3, 2, 4)  # 17 frames -> 1 + 16/8 latent frames, 32x spatial
    out = model.generate(batch, generator=torch.Generator().manual_seed(0))
    assert out["latents"].shape == latents.shape
    assert out["video"].shape == batch["video"].shape
    assert torch.isfinite(out["video"]).all() and out["video"].abs().max() <= 1.0
    assert out["dit_calls"] == 4


def test_conditioning_tokens_are_untouched_by_sampling(model):
    batch = video_batch()
    clean = model.vae.encode(batch["video"])
    out = model.generate(batch, decode=False, generator=torch.Generator().manual_seed(1))
    history = model.history_latent_frames
    assert history == 2  # 9 pixel frames: latent frame 0 and the group of frames 1..8
    assert torch.equal(out["latents"][:, :, :history], clean[:, :, :history])
    assert not torch.allclose(out["latents"][:, :, history:], clean[:, :, history:])


def test_training_loss_is_finite_and_backpropagates_only_into_the_dit(model):
    model.train()
    loss = model.flow_loss(video_batch(), generator=torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.dit.parameters())
    assert all(p.grad is None for p in model.vae.parameters())
    assert all(p.grad is None for p in model.text.parameters())
    model.zero_grad(set_to_none=True)
    model.eval()


def test_prompt_embeddings_are_cached_per_prompt(model):
    calls = model.text.encoder_calls
    model.text(["a new prompt", "a new prompt", "another"])
    model.text(["another", "a new prompt"])
    assert model.text.encoder_calls == calls + 1


def test_hybrid_decoding_calls_the_decoder_with_t1():
    model = tiny_model(hybrid_t1=0.05).eval()
    seen = []
    original = model.vae.decode

    def recording_decode(latents, timestep=None):
        seen.append(timestep)
        return original(latents, timestep)

    model.vae.decode = recording_decode
    out = model.generate(video_batch(batch_size=1), generator=torch.Generator().manual_seed(0))
    assert seen == [0.05]
    assert out["sigma_end"] == 0.05
    assert out["video"].shape == (1, 3, 17, 64, 128)


@pytest.mark.parametrize("x0_from, extra_calls", [("extra_pass", 3), ("previous_step", 1)])
def test_noise_reinjection_callback_installs_a_hook_that_costs_what_it_says(x0_from, extra_calls):
    model = tiny_model().eval()
    callback = NoiseReinjection(steps=3, x0_from=x0_from)
    callback.on_predict_start(None, model)
    assert len(model.sampling_hooks) == 1
    out = model.generate(video_batch(batch_size=1), generator=torch.Generator().manual_seed(0))
    assert out["dit_calls"] == 4 + extra_calls
    assert callback.hook.last_mask_fraction is not None
    callback.on_predict_end(None, model)
    assert model.sampling_hooks == []


def test_export_round_trip_matches_the_lightning_module(tmp_path):
    import lightning as L

    model = tiny_model(seed=3)
    with torch.no_grad():
        for parameter in model.dit.parameters():
            parameter.add_(0.01 * torch.randn_like(parameter))  # "trained" weights, not the init
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(model)
    checkpoint_path = tmp_path / "model.ckpt"
    trainer.save_checkpoint(checkpoint_path)
    assert not [k for k in torch.load(checkpoint_path, weights_only=True)["state_dict"] if k.startswith("vae.")]

    export_video_model(checkpoint_path, tmp_path / "export")
    transformer = LTXVideoTransformer3DModel.from_pretrained(tmp_path / "export" / "transformer")
    vae = AutoencoderKLLTXVideo.from_pretrained(tmp_path / "export" / "vae")
    exported = VideoDiT(transformer).eval()
    model.eval()

    batch = video_batch(batch_size=1)
    latents = model.vae.encode(batch["video"])
    sigma = torch.rand(1, *latents.shape[2:], generator=torch.Generator().manual_seed(0))
    embeds, mask = model.text(batch["prompt"])
    with torch.no_grad():
        expected = model.dit(latents, sigma, embeds, mask, 8.0)
        assert torch.equal(exported(latents, sigma, embeds, mask, 8.0), expected)
        assert torch.equal(vae.decode(latents, temb=torch.zeros(1)).sample.clamp(-1, 1), model.vae.decode(latents))


def test_missing_pretrained_folder_names_the_path_and_the_layout(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.*vae/, transformer/, text_encoder/, tokenizer/"):
        VideoWorldModel(preset="tiny", pretrained=str(tmp_path / "nowhere"))
    (tmp_path / "half" / "vae").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="lacks transformer/, text_encoder/, tokenizer/"):
        build_video_models("tiny", pretrained=str(tmp_path / "half"))


def test_bad_model_values_are_refused():
    with pytest.raises(ValueError, match="hybrid_t1"):
        tiny_model(hybrid_t1=1.5)
    with pytest.raises(ValueError, match="unknown video preset 'huge'"):
        VideoWorldModel(preset="huge")


def test_history_that_fills_the_clip_is_refused(model):
    wide = VideoWorldModel(preset="tiny", history_frames=17)
    with pytest.raises(ValueError, match="history_frames=17 fill all 3 latent frames"):
        wide.flow_loss(video_batch())


def test_paper_preset_has_the_papers_sizes():
    from drivelaw.models.presets import video_preset

    with torch.device("meta"):
        transformer = LTXVideoTransformer3DModel(**video_preset("paper").transformer)
    parameters = sum(p.numel() for p in transformer.parameters())
    assert len(transformer.transformer_blocks) == 28
    assert transformer.config.num_attention_heads * transformer.config.attention_head_dim == 2048
    assert 1.8e9 < parameters < 2.2e9  # the paper's "2B video DiT"


def test_gradient_checkpointing_gives_the_same_gradients():
    batch = video_batch(batch_size=1)
    grads = []
    for checkpointing in (False, True):
        model = tiny_model(gradient_checkpointing=checkpointing, seed=5)
        model.train()
        loss = model.flow_loss(batch, generator=torch.Generator().manual_seed(0))
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in model.dit.parameters() if p.grad is not None]))
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-4, atol=1e-6)


def test_ema_follows_the_dit_and_is_used_for_sampling():
    model = tiny_model(ema_decay=0.5)
    for step in range(2):
        with torch.no_grad():
            for parameter in model.dit.parameters():
                parameter.add_(1.0)
        model.on_train_batch_end(None, None, step)  # first update copies, the second averages
    assert model.sampling_dit is model.ema.module
    raw, ema = next(model.dit.parameters()), next(model.ema.module.parameters())
    torch.testing.assert_close(raw - ema, torch.full_like(raw, 0.5))
