"""``recipe: official`` noise reinjection against a re-statement of the released inference's arithmetic
(``_apply_noise_reinjection`` and the denoising loop of the release's ``pipeline_ltx_condition.py``),
on the tiny preset with the released generation options; and the paper recipe's mask arithmetic."""

import pytest
import torch
import torch.nn.functional as F

from drivelaw.callbacks import NoiseReinjection
from drivelaw.diffusion import (
    FlowEulerSampler,
    ReinjectionHook,
    conditioning_frame_mask,
    high_frequency_mask,
    to_latent_mask,
)
from drivelaw.lit.video import VideoWorldModel


def release_response(frames):
    """The release's ``Hf = |conv2d(gray, K, padding=1)|`` of each frame: ``(B, T, H, W)``."""
    gray = 0.299 * frames[:, 0] + 0.587 * frames[:, 1] + 0.114 * frames[:, 2]  # (B, T, H, W)
    kernel = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]]).view(1, 1, 3, 3)
    return torch.stack([
        torch.stack([F.conv2d(gray[b, f][None, None], kernel, padding=1)[0, 0].abs() for f in range(gray.shape[1])])
        for b in range(gray.shape[0])
    ])  # fmt: skip


def release_pixel_mask(frames, beta):
    """The release's ``_compute_high_frequency_mask``: per frame, ``Hf > beta * torch.std(Hf)``: ``(B, T, H, W)``."""
    response = release_response(frames)
    return torch.stack([
        torch.stack([(frame > beta * torch.std(frame)).float() for frame in sample]) for sample in response
    ])  # fmt: skip


def release_latent_mask(pixel_mask, latent_shape):
    """``F.interpolate(mask[:, None], size=(F, h, w), mode="nearest")``, then ``> 0.5``: ``(B, 1, F, h, w)``."""
    return (F.interpolate(pixel_mask[:, None], size=latent_shape, mode="nearest") > 0.5).float()


def one_clip():
    generator = torch.Generator().manual_seed(0)
    video = torch.rand(1, 3, 9, 32, 64, generator=generator) * 2 - 1  # 2 latent frames of 2 x 4 tokens
    return {"video": video, "prompt": ["moving at low speed"], "key": ["k0"], "fps": 8.0}


def test_official_recipe_reproduces_the_released_reinjection_step_with_the_released_options():
    """One reinjected step with the anchor frame, conditioning noise 0.15, RoPE at max(0, 8f - 7) / 25 and
    guidance 3: the x0 pass runs on the sampled tokens alone, all at the step's level, x0 = x_s + s v; the
    noise lands on the history tokens too and the step's pass sees it. The random draws are replayed in
    drivelaw's order (the release draws in another; README "Official weights")."""
    model = VideoWorldModel(
        preset="tiny", history_frames=1, sampling_steps=1, guidance_scale=3.0, conditioning_noise_scale=0.15,
        anchor_frame=True, rope_frame_position="first", rope_fps=25.0, seed=5,
    ).eval()
    batch, beta, strength = one_clip(), 1.0, 0.3
    hook = ReinjectionHook(lambda latents: model.vae.decode(latents), beta, strength, steps=1, recipe="official")
    ours = model.generate(batch, hooks=[hook], decode=False, generator=torch.Generator().manual_seed(2))["latents"]

    # The release's loop, written out.
    with torch.no_grad():
        clean, embeds, prompt_mask = model.encode_batch(batch)  # (1, C, 2, 2, 4): history, then one generated frame
        negative, negative_mask = model.text([""])
        anchor = model.vae.encode(batch["video"][:, :, :1])  # (1, C, 1, 2, 4): the last history frame alone
        positions = torch.tensor([0.0, 1.0])  # max(0, 8f - 7)

        def velocity(tokens, levels, frame_positions):  # v_u + 3 (v_c - v_u)
            v_uncond = model.dit(tokens, levels, negative, negative_mask, 25.0, frame_positions=frame_positions)
            v_cond = model.dit(tokens, levels, embeds, prompt_mask, 25.0, frame_positions=frame_positions)
            return v_uncond + 3.0 * (v_cond - v_uncond)

        replay = torch.Generator().manual_seed(2)
        latents = torch.randn(clean.shape, generator=replay)
        history = torch.tensor([True, False]).view(1, 1, 2, 1, 1)  # latent frame 0
        levels = model.sampler.sigma_values
        for s, s_next in zip(levels[:-1], levels[1:]):
            conditioning_noise = torch.randn(clean.shape, generator=replay)
            latents = torch.where(history, clean + 0.15 * s**2 * conditioning_noise, latents)
            # _apply_noise_reinjection: main latents only, timestep t everywhere, x0 = L + (t / 1000) noise_pred.
            x0 = latents + s * velocity(latents, torch.full((1, 2, 2, 4), s), positions)
            mask = release_latent_mask(release_pixel_mask(model.vae.decode(x0), beta), (2, 2, 4))
            latents = latents + strength * mask * torch.randn(clean.shape, generator=replay)  # history too
            shown_anchor = anchor + 0.15 * s**2 * torch.randn(anchor.shape, generator=replay)
            step_levels = torch.tensor([0.0, s, 0.0]).view(1, 3, 1, 1).expand(1, 3, 2, 4)  # history, generated, anchor
            v = velocity(torch.cat([latents, shown_anchor], dim=2), step_levels, torch.tensor([0.0, 1.0, 1.0]))
            latents = torch.where(history, latents, latents + (s_next - s) * v[:, :, :2])
    torch.testing.assert_close(ours[:, :, 1:], latents[:, :, 1:], atol=1e-5, rtol=1e-5)
    assert torch.equal(ours[:, :, :1], clean[:, :, :1])  # drivelaw returns the clean history
    assert 0 < hook.last_mask_fraction < 1  # some tokens, history ones among the candidates, were reinjected


def test_a_hook_writing_conditioning_is_seen_by_its_step_and_kept_until_conditioning_noise_replaces_it():
    clean = torch.randn(1, 4, 3, 2, 2)
    history = conditioning_frame_mask((1, 3, 2, 2), 1, clean.device)  # (1, 3, 2, 2): latent frame 0

    class PlusOne:
        writes_conditioning = True

        def __call__(self, state):
            return state.latents + 1.0 if state.index == 0 else None

    def run(hook, scale):
        seen = []

        def denoise(latents, sigma):
            seen.append(latents[:, :, :1].clone())
            return torch.zeros_like(latents)

        result = FlowEulerSampler(2).sample(denoise, torch.randn(clean.shape), clean, history, hooks=[hook],
                                            generator=torch.Generator().manual_seed(0), conditioning_noise_scale=scale)
        assert torch.equal(result.latents[:, :, :1], clean[:, :, :1])  # returned clean either way
        return seen

    step0, step1 = run(PlusOne(), 0.0)
    assert torch.equal(step0, clean[:, :, :1] + 1) and torch.equal(step1, clean[:, :, :1] + 1)  # no noise: kept
    step0, step1 = run(PlusOne(), 0.15)
    eps = torch.randn(clean.shape, generator=torch.Generator().manual_seed(0))[:, :, :1]  # step 0's draw
    torch.testing.assert_close(step0, clean[:, :, :1] + 0.15 * eps + 1)  # level 1: clean + 0.15 eps, + the hook's
    assert (step1 - clean[:, :, :1]).abs().max() < 0.15 * 5  # replaced by step 1's conditioning noise
    PlusOne.writes_conditioning = False
    step0, _ = run(PlusOne(), 0.0)
    assert torch.equal(step0, clean[:, :, :1])  # other hooks' writes are reset, as before


def test_official_mask_arithmetic_is_the_releases_and_the_paper_recipe_keeps_its_own():
    frames = torch.full((1, 3, 9, 16, 16), 0.5)  # flat: no detail anywhere
    assert not high_frequency_mask(frames, 1.0).any()  # replicate padding: std 0, nothing marked
    official = high_frequency_mask(frames, 1.0, recipe="official")[0, 0]  # zero padding: the border is an edge
    assert official[:, 0].all() and official[:, -1].all() and not official[:, 1:-1, 1:-1].any()
    frames = torch.rand(2, 3, 9, 16, 16, generator=torch.Generator().manual_seed(1)) * 2 - 1
    pixel = high_frequency_mask(frames, 1.0, recipe="official")  # (2, 1, 9, 16, 16)
    assert torch.equal(pixel[:, 0].float(), release_pixel_mask(frames, 1.0))
    # A threshold between beta * the population std and beta * torch.std's sample std: the median response
    # is marked by the former only, and the official recipe leaves it out, as the release does.
    response = release_response(frames[:1, :, :1])[0, 0]  # (16, 16)
    median = response.flatten().median()
    beta = float(median / ((response.std() + response.std(correction=0)) / 2))
    official = high_frequency_mask(frames[:1, :, :1], beta, recipe="official")[0, 0, 0]
    assert torch.equal(official.float(), release_pixel_mask(frames[:1, :, :1], beta)[0, 0])
    assert not official[response == median].any() and (response == median).any()
    assert torch.equal(to_latent_mask(pixel, (3, 4, 4), recipe="official"), release_latent_mask(pixel[:, 0].float(), (3, 4, 4)))
    # 9 pixel frames in 3 latent frames: the release reads pixel frames floor(3j) = 0, 3, 6; the paper
    # recipe the newest frame each latent frame encodes, 0, 4, 8.
    only = lambda index: (torch.arange(9) == index).view(1, 1, 9, 1, 1).expand(1, 1, 9, 16, 16)  # noqa: E731
    assert to_latent_mask(only(6), (3, 4, 4), recipe="official")[0, 0, :, 0, 0].tolist() == [0.0, 0.0, 1.0]
    assert to_latent_mask(only(6), (3, 4, 4))[0, 0, :, 0, 0].tolist() == [0.0, 0.0, 0.0]
    assert to_latent_mask(only(8), (3, 4, 4))[0, 0, :, 0, 0].tolist() == [0.0, 0.0, 1.0]


@pytest.mark.parametrize("kwargs, message", [
    ({"recipe": "release"}, "recipe must be 'paper' or 'official', got 'release'"),
    ({"recipe": "official", "x0_from": "previous_step"}, "set x0_from: extra_pass, or recipe: paper"),
    ({"x0_estimate": "minus"}, "x0_estimate must be 'paper' or 'official'"),
])  # fmt: skip
def test_bad_recipe_values_are_refused_when_the_callback_is_built(kwargs, message):
    with pytest.raises(ValueError, match=message):
        NoiseReinjection(**kwargs)


def test_x0_estimate_defaults_to_the_recipes():
    decode = lambda latents: latents  # noqa: E731
    assert ReinjectionHook(decode).x0_estimate == "paper"
    assert ReinjectionHook(decode, recipe="official").x0_estimate == "official"
    assert ReinjectionHook(decode, x0_estimate="official").recipe == "paper"  # the sign ablation alone
