"""The released DriveLaW-Video inference's settings (diffusers' ``LTXConditionPipeline`` as its
``infer.py`` calls it) on tiny random models: guidance against a negative prompt, conditioning
noise, the anchor frame, RoPE frame positions and rate, the prompt length and T5 mask."""

import pytest
import torch

from drivelaw.diffusion import FlowEulerSampler, conditioning_frame_mask
from drivelaw.diffusion.anchor import AnchorFrame, anchored
from drivelaw.lit.video import VideoWorldModel
from drivelaw.models.fingerprint import model_fingerprint
from drivelaw.models.text import PromptEncoder

NEGATIVE = "blurry, jittery"


def one_clip(frames=17, seed=0) -> dict:
    generator = torch.Generator().manual_seed(seed)
    return {
        "video": torch.rand(1, 3, frames, 32, 64, generator=generator) * 2 - 1,  # 2 x 4 latent tokens a frame
        "prompt": ["moving at low speed"],
        "key": ["k0"],
        "fps": 8.0,
    }


class RecordingDiT(torch.nn.Module):
    """The model's Video DiT, recording each call's prompt embeddings, fps, frame positions and output."""

    def __init__(self, dit):
        super().__init__()
        self.inner, self.calls = dit, []
        self.temporal_compression = dit.temporal_compression

    def forward(self, latents, sigma, embeds, mask, fps, frame_positions=None):
        out = self.inner(latents, sigma, embeds, mask, fps, frame_positions=frame_positions)
        self.calls.append({"embeds": embeds, "fps": fps, "positions": frame_positions, "frames": latents.shape[2], "out": out})
        return out


@pytest.fixture(scope="module")
def guided_model():
    model = VideoWorldModel(preset="tiny", history_frames=9, sampling_steps=1, guidance_scale=3.0, negative_prompt=NEGATIVE)
    model.dit = RecordingDiT(model.dit)
    return model.eval()


def test_guidance_uses_the_negative_prompts_embedding_and_combines_as_cfg(guided_model):
    model, batch = guided_model, one_clip()
    del batch["video"]
    batch["latents"] = clean = torch.randn(1, 64, 3, 2, 4, generator=torch.Generator().manual_seed(4))  # as cached
    model.dit.calls.clear()
    out = model.generate(batch, decode=False, generator=torch.Generator().manual_seed(3))
    calls = model.text.encoder_calls
    uncond, cond = model.dit.calls  # one step: the negative pass, then the prompt's
    assert torch.equal(uncond["embeds"], model.text([NEGATIVE])[0])
    assert model.text.encoder_calls == calls  # generate cached the negative prompt's T5 states
    assert torch.equal(cond["embeds"], model.text(batch["prompt"])[0])
    # x_0 = eps + (s_1 - s_0) (v_u + 3 (v_c - v_u)) on the generated tokens; the conditioning ones stay clean.
    noise = torch.randn(clean.shape, generator=torch.Generator().manual_seed(3))
    s0, s1 = model.sampler.sigma_values
    velocity = uncond["out"] + 3.0 * (cond["out"] - uncond["out"])
    history = model.history_latent_frames
    torch.testing.assert_close(out["latents"][:, :, history:], (noise + (s1 - s0) * velocity)[:, :, history:])
    assert torch.equal(out["latents"][:, :, :history], clean[:, :, :history])


def test_conditioning_noise_is_clean_plus_scale_times_sigma_squared_eps_per_step():
    sampler = FlowEulerSampler(2)
    clean = torch.randn(1, 4, 3, 2, 2)
    mask = conditioning_frame_mask((1, 3, 2, 2), 1, clean.device)
    seen = []

    def denoise(latents, sigma):
        seen.append((latents.clone(), sigma.clone()))
        return torch.zeros_like(latents)

    start = torch.randn(clean.shape)
    result = sampler.sample(denoise, start, clean, mask, generator=torch.Generator().manual_seed(7), conditioning_noise_scale=0.15)
    replay = torch.Generator().manual_seed(7)
    for (latents, sigma), level in zip(seen, sampler.sigma_values):
        eps = torch.randn(clean.shape, generator=replay)  # one draw per step, in step order
        torch.testing.assert_close(latents[:, :, :1], clean[:, :, :1] + 0.15 * level**2 * eps[:, :, :1])
        assert (sigma[:, :1] == 0).all() and (sigma[:, 1:] == level).all()  # still labelled clean
    assert torch.equal(result.latents[:, :, :1], clean[:, :, :1])  # returned clean
    untouched = torch.Generator().manual_seed(7)
    sampler.sample(denoise, start, clean, mask, generator=untouched, conditioning_noise_scale=0.0)
    assert torch.equal(untouched.get_state(), torch.Generator().manual_seed(7).get_state())  # scale 0: no draw


def test_the_anchor_frame_is_an_extra_clean_noised_frame_at_its_pixel_position():
    anchor_latents = torch.randn(1, 4, 1, 2, 2)
    anchor = AnchorFrame(anchor_latents, position=9, noise_scale=0.15, generator=torch.Generator().manual_seed(1))
    calls = []

    def denoise(tokens, levels, positions):
        calls.append((tokens.clone(), levels.clone(), positions.clone()))
        return tokens * 2

    run = anchored(denoise, anchor, torch.tensor([0.0, 1.0, 9.0]))
    latents, sigma = torch.randn(1, 4, 3, 2, 2), torch.full((1, 3, 2, 2), 0.5)
    torch.testing.assert_close(run(latents, sigma), latents * 2)  # the anchor's velocity is dropped
    run(latents, sigma)  # guidance's second pass at the same level sees the same anchor
    run(latents, torch.full((1, 3, 2, 2), 0.2))
    (tokens, levels, positions), same, later = calls
    eps = torch.randn(anchor_latents.shape, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(tokens[:, :, 3:], anchor_latents + 0.15 * 0.25 * eps)
    assert torch.equal(same[0], tokens) and not torch.equal(later[0][:, :, 3:], tokens[:, :, 3:])
    assert (levels[:, 3] == 0).all() and (levels[:, :3] == 0.5).all()
    assert positions.tolist() == [0.0, 1.0, 9.0, 9.0]


def test_posterior_samples_conditioning_noise_and_anchor_reach_the_dit_in_one_generation():
    model = VideoWorldModel(
        preset="tiny", history_frames=9, sampling_steps=1, conditioning_noise_scale=0.15, anchor_frame=True,
        rope_frame_position="first", rope_fps=25.0, prompt_tokens=64, prompt_mask_in_encoder=True, conditioning_latents="sample",
    ).eval()
    model.dit = RecordingDiT(model.dit)
    batch = one_clip()
    out = model.generate(batch, decode=False, generator=torch.Generator().manual_seed(0))
    (call,) = model.dit.calls
    assert out["latents"].shape == (1, 64, 3, 2, 4) and out["dit_calls"] == 1
    assert call["fps"] == 25.0 and call["frames"] == 4  # 3 latent frames + the anchor
    assert call["positions"].tolist() == [0.0, 1.0, 9.0, 9.0]  # max(0, 8f - 7), then the anchor at frame 9
    assert call["embeds"].shape[1] == 64
    # The posterior sample is generate's first draw from its generator, and comes back clean.
    sample = model.vae.encode(batch["video"], generator=torch.Generator().manual_seed(0))[:, :, :2]
    assert torch.equal(out["latents"][:, :, :2], sample)
    cached = {"latents": out["latents"], "prompt": batch["prompt"], "key": ["k"], "fps": 8.0}
    with pytest.raises(ValueError, match="conditioning_latents: sample encodes the conditioning frames itself"):
        model.generate(cached, decode=False)


def test_a_clip_generated_with_its_own_generator_does_not_depend_on_its_batch():
    """Every draw of a generation (posterior sample, anchor and conditioning noise, initial noise,
    noised decoding) comes from the clip's own generator when given one per clip: predict and
    VideoMetricsReport give a clip the same frames at any batch size, on any rank."""
    from drivelaw.diffusion.keyed_noise import keyed_generators

    model = VideoWorldModel(
        preset="tiny", history_frames=9, sampling_steps=2, conditioning_noise_scale=0.15, anchor_frame=True,
        conditioning_latents="sample", hybrid_t1=0.05,
    ).eval()  # fmt: skip
    clips = [one_clip(seed=seed) for seed in (0, 1)]
    pair = {"video": torch.cat([clip["video"] for clip in clips]), "prompt": ["moving at low speed"] * 2, "key": ["a", "b"], "fps": 8.0}
    together = model.generate(pair, generator=keyed_generators(pair["key"], "predict"))["video"]
    for index, key in enumerate(pair["key"]):
        alone = {**clips[index], "key": [key]}
        torch.testing.assert_close(model.generate(alone, generator=keyed_generators([key], "predict"))["video"], together[index : index + 1])
    other = model.generate(pair, generator=keyed_generators(["b", "a"], "predict"))["video"]  # the keys choose the noise
    assert not torch.allclose(other, together, atol=1e-3)


def test_t5_with_the_padding_mask_makes_the_prompt_length_matter_only_by_truncation(guided_model):
    text = guided_model.text
    prompt = ["moving at low speed"]
    masked = [PromptEncoder(text.encoder, text.tokenizer, max_tokens=n, mask_in_encoder=True)(prompt)[0] for n in (32, 64)]
    plain = [PromptEncoder(text.encoder, text.tokenizer, max_tokens=n)(prompt)[0] for n in (32, 64)]
    real = len(text.tokenizer(prompt).input_ids[0])  # the prompt's own tokens, </s> included
    torch.testing.assert_close(masked[0][:, :real], masked[1][:, :real])
    assert not torch.allclose(plain[0][:, :real], plain[1][:, :real])  # unmasked, the padding reaches the real tokens
    assert masked[1].shape == (1, 64, text.hidden_size)
    with_mask = PromptEncoder(text.encoder, text.tokenizer, max_tokens=text.max_tokens, mask_in_encoder=True)
    as_before = PromptEncoder(text.encoder, text.tokenizer, max_tokens=text.max_tokens)
    assert model_fingerprint(as_before) == model_fingerprint(text)  # caches written before the option still match
    assert model_fingerprint(with_mask) != model_fingerprint(text)


def test_dit_frame_positions_on_ltx_grid_equal_ltx_own_coordinates(guided_model):
    dit = guided_model.dit.inner
    latents, sigma = torch.randn(1, 64, 3, 2, 2), torch.rand(1, 3, 2, 2)
    embeds, mask = torch.randn(1, 8, 32), torch.ones(1, 8)
    grid = dit(latents, sigma, embeds, mask, 8.0)
    assert torch.equal(dit(latents, sigma, embeds, mask, 8.0, frame_positions=torch.tensor([0.0, 8.0, 16.0])), grid)
    assert not torch.allclose(dit(latents, sigma, embeds, mask, 8.0, frame_positions=torch.tensor([0.0, 1.0, 9.0])), grid)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"guidance_scale": -1.0}, "guidance_scale must be >= 0"),
        ({"negative_prompt": NEGATIVE}, "negative_prompt 'blurry, jittery' is used only by classifier-free guidance"),
        ({"conditioning_noise_scale": -0.15}, "conditioning_noise_scale must be >= 0"),
        ({"rope_fps": 0.0}, "rope_fps must be > 0 Hz"),
        ({"prompt_tokens": 0}, "prompt_tokens must be >= 1"),
    ],
)
def test_bad_generation_values_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        VideoWorldModel(preset="tiny", **kwargs)


def test_generation_matches_ltx_condition_pipeline_as_the_release_calls_it(monkeypatch):
    """infer.py's call on tiny random parts: 9 history frames at index 0 plus the last one as an image at
    index 9, guidance 3 against a negative prompt, 256 tokens with T5 masked, frame_rate 25, linear-quadratic
    levels, latents out. Not compared here: the posterior draws and the conditioning noise (their random
    draws come in another order; both are tested above), so the pipeline encodes the posterior mean."""
    import numpy as np
    from diffusers import FlowMatchEulerDiscreteScheduler, LTXConditionPipeline
    from diffusers.pipelines.ltx import pipeline_ltx_condition
    from diffusers.pipelines.ltx.pipeline_ltx_condition import LTXVideoCondition
    from PIL import Image

    model = VideoWorldModel(
        preset="tiny", history_frames=9, sampling_steps=2, sampling_schedule="linear_quadratic", guidance_scale=3.0,
        negative_prompt=NEGATIVE, anchor_frame=True, rope_frame_position="first", rope_fps=25.0, prompt_tokens=256,
        prompt_mask_in_encoder=True, seed=5,
    ).eval()
    pixels = np.random.default_rng(0).integers(0, 256, (17, 32, 64, 3), dtype=np.uint8)  # exact in PIL and as floats
    batch = {"video": torch.from_numpy(pixels).permute(3, 0, 1, 2)[None].float() / 127.5 - 1, "prompt": ["turning left"],
             "key": ["k"], "fps": 8.0}
    ours = model.generate(batch, decode=False, generator=torch.Generator().manual_seed(2))["latents"]

    monkeypatch.setattr(pipeline_ltx_condition, "retrieve_latents", lambda encoded, generator=None: encoded.latent_dist.mode())
    pipeline = LTXConditionPipeline(
        scheduler=FlowMatchEulerDiscreteScheduler(), vae=model.vae.vae, text_encoder=model.text.encoder,
        tokenizer=model.text.tokenizer, transformer=model.dit.transformer,
    )
    frames = [Image.fromarray(frame) for frame in pixels[:9]]
    theirs = pipeline(
        conditions=[LTXVideoCondition(video=frames, frame_index=0), LTXVideoCondition(image=frames[-1], frame_index=9)],
        prompt="turning left", negative_prompt=NEGATIVE, height=32, width=64, num_frames=17, num_inference_steps=2,
        image_cond_noise_scale=0.0, generator=torch.Generator().manual_seed(2), output_type="latent",
    ).frames  # (1, C, F, h, w); guidance 3, frame_rate 25, 256 tokens: the pipeline's defaults
    torch.testing.assert_close(ours, theirs, atol=2e-5, rtol=1e-5)
