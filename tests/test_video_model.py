"""The video world model on the tiny preset: shapes end to end, clean conditioning, reinjection,
hybrid decoding, export round trip, start-up errors."""

import lightning as L
import pytest
import torch
from diffusers import AutoencoderKLLTXVideo, LTXVideoTransformer3DModel

from drivelaw.callbacks import NoiseReinjection
from drivelaw.commands.export import export_checkpoint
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
    assert latents.shape == (2, 64, 3, 4, 8)  # 17 frames -> 1 + 16/8 latent frames; the tiny VAE is 16x in space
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


def test_prompt_cache_is_bounded_in_bytes_as_well_as_in_prompts(model):
    """At T5-XXL size an entry is 2 MiB; 4096 of them would be 8 GiB on every rank: ``cache_bytes`` stops it."""
    from drivelaw.models.text import PromptEncoder

    text = PromptEncoder(model.text.encoder, model.text.tokenizer, max_tokens=model.text.max_tokens)
    entry = text.max_tokens * (text.hidden_size * 4 + 8)  # float32 embedding row + int64 mask row
    assert text.cache_bytes == 2**30 and 2**30 // (128 * (4096 * 4 + 8)) == 511  # paper: ~512 prompts, not 4096
    text.cache_bytes = 2 * entry
    embeds, _ = text(["moving at low speed", "turning left", "steady motion"])
    assert list(text._cache) == ["turning left", "steady motion"] and text._cached_bytes == 2 * entry
    again, _ = text(["steady motion"])
    torch.testing.assert_close(again[0], embeds[2], rtol=0, atol=0)
    text(["moving at low speed"])  # back in, the least recently used goes
    assert list(text._cache) == ["steady motion", "moving at low speed"] and text._cached_bytes == 2 * entry


@pytest.mark.parametrize("noise_scale, expected", [(None, 0.05), (0.025, 0.025)])  # the paper's (the stages'), LTX's
def test_hybrid_decoding_noises_raw_latents_and_conditions_diffusers_decoder_on_t1(noise_scale, expected):
    model = tiny_model(hybrid_t1=0.05, hybrid_noise_scale=noise_scale).eval()
    seen = []
    # Record what reaches diffusers' decoder itself (no drivelaw wrapper replaced).
    handle = model.vae.vae.decoder.register_forward_pre_hook(lambda _m, args: seen.append((args[0].clone(), args[1])))
    batch = video_batch(batch_size=1)
    out = model.generate(batch, generator=torch.Generator().manual_seed(0))
    handle.remove()
    assert out["video"].shape == (1, 3, 17, 64, 128)
    (raw_noised, temb), = seen
    assert temb is not None and torch.allclose(temb, torch.full((1,), 0.05))
    # All latent frames, the clean conditioning ones too, are mixed with the noise in raw space:
    # (1 - s) z0 + s eps, s = t1 unless hybrid_noise_scale says otherwise.
    raw_clean = model.vae.denormalize(out["latents"])
    difference = (raw_noised - (1 - expected) * raw_clean)
    assert difference.abs().mean() > 1e-3 and torch.all(difference[:, :, :2].abs().flatten(1).mean(1) > 1e-3)
    torch.testing.assert_close(difference.std(), torch.tensor(expected), rtol=0.2, atol=0.0)


def test_plain_decoding_is_clean_at_timestep_zero(model):
    latents = model.vae.encode(video_batch(batch_size=1)["video"])
    expected = model.vae.vae.decode(model.vae.denormalize(latents), temb=torch.zeros(1)).sample.clamp(-1, 1)
    assert torch.equal(model.vae.decode(latents), expected)


def test_hybrid_decoding_is_refused_without_a_timestep_conditioned_vae(tmp_path):
    from drivelaw.models.presets import video_preset

    config = {**video_preset("tiny").vae, "timestep_conditioning": False}
    AutoencoderKLLTXVideo(**config).save_pretrained(tmp_path / "vae")
    with pytest.raises(ValueError, match="hybrid_t1=0.05 needs a timestep-conditioned VAE.*hybrid_t1: null"):
        tiny_model(vae=str(tmp_path / "vae"), hybrid_t1=0.05)
    plain = tiny_model(vae=str(tmp_path / "vae")).eval()
    with pytest.raises(ValueError, match="timestep-conditioned"):
        plain.vae.decode(plain.vae.encode(video_batch(batch_size=1)["video"]), timestep=0.05)


def test_tiled_vae_matches_untiled_away_from_the_tile_overlap(model):
    """A frame wider than diffusers' 512-pixel tile: tiled and untiled agree outside the 448-512 overlap
    (exactly) and closely inside it; the VAE's own setting comes back after the block."""
    vae = model.vae
    coarse = torch.rand(1, 3, 1, 1, 40, generator=torch.Generator().manual_seed(0))
    video = torch.nn.functional.interpolate(coarse, size=(1, 16, 640), mode="trilinear") * 2 - 1  # (1, 3, 1, 16, 640)
    latents = vae.encode(video)
    decode = lambda: vae.decode(latents, timestep=0.05, generator=torch.Generator().manual_seed(1))  # noqa: E731
    plain = decode()
    with vae.tiled():
        assert vae.vae.use_tiling
        tiled, tiled_latents = decode(), vae.encode(video)
    assert not vae.vae.use_tiling
    assert tiled.shape == plain.shape == video.shape and tiled_latents.shape == latents.shape == (1, 64, 1, 1, 40)
    far = torch.cat([torch.arange(0, 300), torch.arange(560, 640)])  # pixel columns away from the overlap
    torch.testing.assert_close(tiled[..., far], plain[..., far], rtol=0, atol=1e-5)
    assert (tiled - plain).abs().max() > 1e-3  # the tiles did run
    assert (tiled - plain).pow(2).mean().sqrt() < 0.1 * plain.std()
    assert (tiled_latents - latents).pow(2).mean().sqrt() < 0.1 * latents.std()


def test_vae_tiling_is_on_while_generating_and_off_for_the_loss():
    model = VideoWorldModel(preset="tiny", history_frames=1, sampling_steps=1, vae_tiling=True).eval()
    seen = []
    for part in (model.vae.vae.encoder, model.vae.vae.decoder):
        part.register_forward_pre_hook(lambda module, _: seen.append((module is model.vae.vae.encoder, model.vae.vae.use_tiling)))
    batch = video_batch(batch_size=1, frames=9, height=32, width=64)
    model.generate(batch, generator=torch.Generator().manual_seed(0))
    model.flow_loss(batch, generator=torch.Generator().manual_seed(0))
    assert seen == [(True, True), (False, True), (True, False)] and not model.vae.vae.use_tiling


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


def saved_checkpoint(model, path):
    import lightning as L

    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(model)
    trainer.save_checkpoint(path)
    return path


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A tiny model with "trained" DiT weights, its checkpoint and its export folder."""
    folder = tmp_path_factory.mktemp("export")
    model = tiny_model(seed=3)
    with torch.no_grad():
        for parameter in model.dit.parameters():
            parameter.add_(0.01 * torch.randn_like(parameter))  # "trained" weights, not the init
    checkpoint = saved_checkpoint(model, folder / "model.ckpt")
    assert not [k for k in torch.load(checkpoint, weights_only=True)["state_dict"] if k.startswith("vae.")]
    export_checkpoint(checkpoint, folder / "pipeline")
    return model.eval(), folder / "pipeline"


def test_export_is_a_complete_ltx_pipeline_folder(exported):
    _, out = exported
    index = (out / "model_index.json").read_text()
    for part in ("scheduler", "transformer", "vae", "text_encoder", "tokenizer"):
        assert f'"{part}"' in index and (out / part).is_dir()
    assert (out / "transformer" / "diffusion_pytorch_model.safetensors").is_file()


def test_export_round_trip_matches_the_lightning_module(exported):
    model, out = exported
    transformer = LTXVideoTransformer3DModel.from_pretrained(out / "transformer")
    vae = AutoencoderKLLTXVideo.from_pretrained(out / "vae")
    exported_dit = VideoDiT(transformer, vae.spatial_compression_ratio, vae.temporal_compression_ratio).eval()  # RoPE scale
    batch = video_batch(batch_size=1)
    latents = model.vae.encode(batch["video"])
    sigma = torch.rand(1, *latents.shape[2:], generator=torch.Generator().manual_seed(0))
    embeds, mask = model.text(batch["prompt"])
    with torch.no_grad():
        expected = model.dit(latents, sigma, embeds, mask, 8.0)
        # Same weights, same ops; a float ulp apart at most (CPU kernels may pick another order).
        torch.testing.assert_close(exported_dit(latents, sigma, embeds, mask, 8.0), expected, atol=1e-5, rtol=1e-5)
        raw = model.vae.denormalize(latents)
        torch.testing.assert_close(vae.decode(raw, temb=torch.zeros(1)).sample.clamp(-1, 1), model.vae.decode(latents), atol=1e-5, rtol=1e-5)


def test_export_loads_and_runs_in_ltx_pipeline(exported):
    from diffusers import LTXPipeline

    _, out = exported
    pipeline = LTXPipeline.from_pretrained(out)
    video = pipeline(
        prompt="moving at low speed", num_inference_steps=2, height=64, width=128, num_frames=9,
        output_type="pt", generator=torch.Generator().manual_seed(0),
    ).frames
    assert video.shape == (1, 9, 3, 64, 128) and torch.isfinite(video).all()


def test_export_works_as_a_pretrained_folder(exported):
    model, out = exported
    again = VideoWorldModel(preset="tiny", pretrained=str(out), history_frames=9, sampling_steps=4).eval()
    batch = video_batch(batch_size=1)
    first = model.generate(batch, decode=False, generator=torch.Generator().manual_seed(0))["latents"]
    second = again.generate(batch, decode=False, generator=torch.Generator().manual_seed(0))["latents"]
    torch.testing.assert_close(first, second)
    assert again.schedule == model.schedule


def test_sampler_and_dit_match_ltx_pipeline_latents_with_the_091_scheduler(exported):
    """Text-to-video with no conditioning frames: our sampler + DiT against LTXPipeline(output_type="latent")."""
    from diffusers import FlowMatchEulerDiscreteScheduler, LTXPipeline

    from drivelaw.diffusion.flow import conditioning_frame_mask  # noqa: F401 (documents what is absent here)
    from drivelaw.models.video_dit import latents_to_tokens, tokens_to_latents

    model, out = exported
    pipeline = LTXPipeline.from_pretrained(out)
    # LTX-Video 0.9.1's scheduler_config.json (diffusers' conversion script).
    pipeline.scheduler = FlowMatchEulerDiscreteScheduler(
        use_dynamic_shifting=True, base_shift=0.95, max_shift=2.05, base_image_seq_len=1024, max_image_seq_len=4096,
        shift_terminal=0.1,
    )
    frames, height, width, steps = 17, 64, 128, 6
    noise = torch.randn(1, 64, 3, 4, 8, generator=torch.Generator().manual_seed(1))
    prompt = "moving at low speed"
    theirs = pipeline(
        prompt=prompt, num_inference_steps=steps, height=height, width=width, num_frames=frames, frame_rate=8,
        guidance_scale=1.0, latents=latents_to_tokens(noise), output_type="latent",
    ).frames  # (1, N, C)
    embeds, mask = model.text([prompt])
    model.sampler.set_timesteps(steps, num_tokens=noise[0, 0].numel())
    ours = model.sampler.sample(lambda x, s: model.dit(x, s, embeds, mask, 8.0), noise.clone()).latents
    torch.testing.assert_close(ours, tokens_to_latents(theirs, 3, 4, 8), atol=1e-5, rtol=1e-5)


def test_missing_pretrained_folder_names_the_path_and_the_layout(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.*vae/, transformer/, text_encoder/, tokenizer/"):
        VideoWorldModel(preset="tiny", pretrained=str(tmp_path / "nowhere"))
    (tmp_path / "half" / "vae").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="lacks transformer/, text_encoder/, tokenizer/"):
        build_video_models("tiny", pretrained=str(tmp_path / "half"))


def test_the_linear_quadratic_schedule_is_what_the_video_model_samples_on():
    from drivelaw.diffusion.schedules import LinearQuadraticSchedule

    default = tiny_model()
    official = tiny_model(sampling_schedule="linear_quadratic")
    tokens = 3 * 2 * 4  # 3 latent frames on a 2x4 grid
    for model in (default, official):
        model.sampler.set_timesteps(30, num_tokens=tokens, shift=model.hparams.sampling_shift)
    assert official.sampler.sigma_values == LinearQuadraticSchedule().sigmas(30, tokens, dtype=torch.float64).tolist()
    assert official.sampler.sigma_values[:3] == pytest.approx([1.0, 0.99833, 0.99667], abs=1e-5)
    from drivelaw.diffusion.schedules import LTX_VIDEO_091

    # the default is unchanged: LTX-Video 0.9.1's shifted, stretched levels (no folder: the preset's)
    assert default.sampler.sigma_values == LTX_VIDEO_091.sigmas(30, tokens, dtype=torch.float64).tolist()
    assert official.sampler.sigma_values != default.sampler.sigma_values
    assert official.schedule == default.schedule  # the scheduler config an export writes stays the folder's
    with pytest.raises(ValueError, match="never shifted"):
        tiny_model(sampling_schedule="linear_quadratic", sampling_shift=2.0)


def test_bad_model_values_are_refused():
    with pytest.raises(ValueError, match="hybrid_t1"):
        tiny_model(hybrid_t1=1.5)
    with pytest.raises(ValueError, match="unknown video preset 'huge'"):
        VideoWorldModel(preset="huge")


@pytest.mark.parametrize("history_frames", [4, 3, 8, 10])
def test_history_frames_between_whole_latent_frames_are_refused(history_frames):
    """4 frames would keep latent frame 0 (frame 0) clean and noise frames 1-3 in latent frame 1."""
    with pytest.raises(ValueError, match=rf"history_frames={history_frames} .*choose one of 1, 9, 17, 25, \.\.\. \(1 \+ 8k\)"):
        VideoWorldModel(preset="tiny", history_frames=history_frames)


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
    for _ in range(2):
        with torch.no_grad():
            for parameter in model.dit.parameters():
                parameter.add_(1.0)
        model.update_ema()  # the first update copies, the second averages
    assert model.sampling_dit is model.ema.module
    raw, ema = next(model.dit.parameters()), next(model.ema.module.parameters())
    torch.testing.assert_close(raw - ema, torch.full_like(raw, 0.5))


class SaveAfterStep(L.Callback):
    """Saves a checkpoint where ModelCheckpoint saves one: a callback's ``on_train_batch_end``, which
    Lightning runs before the module's."""

    def __init__(self, path) -> None:
        self.path = path

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        trainer.save_checkpoint(self.path)


def test_a_checkpoint_saved_after_a_step_holds_that_steps_ema_update(tmp_path):
    model = tiny_model(ema_decay=0.5)
    batch = video_batch(batch_size=1, height=32, width=64)
    loader = torch.utils.data.DataLoader([batch] * 2, batch_size=None)
    trainer = L.Trainer(
        max_steps=2, accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False,
        enable_checkpointing=False, callbacks=[SaveAfterStep(tmp_path / "last.ckpt")], limit_val_batches=0,
    )
    trainer.fit(model, train_dataloaders=loader)
    state = torch.load(tmp_path / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    assert int(state["ema.n_averaged"]) == 2  # in on_train_batch_end, the step-2 checkpoint held 1


def test_frozen_parts_in_bfloat16_give_float32_outputs_and_nearly_the_same_loss():
    batch = video_batch(batch_size=1, height=32, width=64)  # bfloat16 on a CPU is slow: 1 s here, 25 s at 2 x 128x64
    model, reference = tiny_model(frozen_dtype="bfloat16"), tiny_model()
    assert {p.dtype for p in (*model.vae.parameters(), *model.text.parameters())} == {torch.bfloat16}
    assert {p.dtype for p in model.dit.parameters()} == {torch.float32}  # the trained part keeps its master weights
    losses = [m.flow_loss(batch, generator=torch.Generator().manual_seed(0)).item() for m in (model, reference)]
    assert losses[0] == pytest.approx(losses[1], rel=0.02)
    out = model.generate(batch, steps=2)
    assert out["video"].dtype == out["latents"].dtype == torch.float32 and out["video"].isfinite().all()
    with pytest.raises(ValueError, match="frozen_dtype='half'"):
        tiny_model(frozen_dtype="half")
