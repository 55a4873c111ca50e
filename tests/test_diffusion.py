"""Flow math, schedules, the Euler sampler and noise reinjection (CPU, fast)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drivelaw.diffusion import (
    LTX_VIDEO_091,
    PLAIN,
    FlowEulerSampler,
    FlowSchedule,
    LinearQuadraticSchedule,
    ReinjectionHook,
    StepState,
    add_noise,
    flow_matching_loss,
    guided,
    high_frequency_mask,
    noise_from_velocity,
    sample_token_sigmas,
    to_latent_mask,
    velocity_target,
    x0_from_velocity,
)

# Tiny latent grid: 3 latent frames <-> 17 pixel frames (causal 8x), 4x4 latents <-> 32x32 pixels.
BATCH, CHANNELS, LATENT_FRAMES, LATENT_SIZE = 2, 3, 3, 4
TEMPORAL_RATIO, SPATIAL_RATIO = 8, 8
PIXEL_FRAMES = 1 + TEMPORAL_RATIO * (LATENT_FRAMES - 1)
PIXEL_SIZE = SPATIAL_RATIO * LATENT_SIZE
LATENT_SHAPE = (BATCH, CHANNELS, LATENT_FRAMES, LATENT_SIZE, LATENT_SIZE)


def make_generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def oracle_denoiser(x0: torch.Tensor, calls: list | None = None):
    """A denoiser that knows the clean latents: ``v = eps_hat - x0`` with ``eps_hat = (x - (1 - s) x0) / s``."""

    def denoise(latents: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        if calls is not None:
            calls.append(sigma.clone())
        s = sigma.unsqueeze(1)  # (B, 1, F, h, w)
        eps_hat = (latents - (1 - s) * x0) / s.clamp_min(1e-12)
        return torch.where(s > 0, eps_hat - x0, torch.zeros_like(latents))

    return denoise


def conditioning_mask(clean_frames: int = 1) -> torch.Tensor:
    """Bool ``(B, F, h, w)``, True on the first ``clean_frames`` latent frames."""
    mask = torch.zeros(BATCH, LATENT_FRAMES, LATENT_SIZE, LATENT_SIZE, dtype=torch.bool)
    mask[:, :clean_frames] = True
    return mask


# --------------------------------------------------------------------------------------------------
# flow.py
# --------------------------------------------------------------------------------------------------


def test_add_noise_round_trip_and_velocity_sign():
    g = make_generator()
    x0, eps = torch.randn(LATENT_SHAPE, generator=g), torch.randn(LATENT_SHAPE, generator=g)
    sigma = torch.rand(BATCH, LATENT_FRAMES, LATENT_SIZE, LATENT_SIZE, generator=g)
    x_s = add_noise(x0, eps, sigma)
    v = velocity_target(x0, eps)
    torch.testing.assert_close(v, eps - x0)
    torch.testing.assert_close(x0_from_velocity(x_s, v, sigma), x0)
    torch.testing.assert_close(noise_from_velocity(x_s, v, sigma), eps)
    # Scalars and (B,) sigmas broadcast too; s = 0 is clean, s = 1 is noise.
    torch.testing.assert_close(add_noise(x0, eps, 0.0), x0)
    torch.testing.assert_close(add_noise(x0, eps, torch.ones(BATCH)), eps)


@pytest.mark.parametrize("clean_frames", [1, torch.tensor([0, 2])])
def test_token_sigmas_keep_conditioning_frames_clean(clean_frames):
    batch_shape = (BATCH, LATENT_FRAMES, LATENT_SIZE, LATENT_SIZE)
    sigma, loss_mask = sample_token_sigmas(batch_shape, clean_frames, generator=make_generator())
    counts = clean_frames.tolist() if isinstance(clean_frames, torch.Tensor) else [clean_frames] * BATCH
    for b, count in enumerate(counts):
        assert torch.equal(sigma[b, :count], torch.zeros_like(sigma[b, :count]))
        assert torch.equal(loss_mask[b, :count], torch.zeros_like(loss_mask[b, :count]))
        noisy = sigma[b, count:]
        assert torch.all(loss_mask[b, count:] == 1)
        assert noisy.min() >= 0 and noisy.max() <= 1
        assert noisy.unique().numel() > 1  # token-wise, not one level per frame or sample


def test_loss_ignores_masked_tokens():
    g = make_generator()
    _, loss_mask = sample_token_sigmas((BATCH, LATENT_FRAMES, LATENT_SIZE, LATENT_SIZE), 1, generator=g)
    target, pred = torch.randn(LATENT_SHAPE, generator=g), torch.randn(LATENT_SHAPE, generator=g)
    loss = flow_matching_loss(pred, target, loss_mask)
    changed = pred.clone()
    changed[:, :, 0] += 100.0  # the conditioning frame
    torch.testing.assert_close(flow_matching_loss(changed, target, loss_mask), loss)
    expected = (pred - target)[:, :, 1:].pow(2).mean()
    torch.testing.assert_close(loss, expected)
    assert flow_matching_loss(target, target, loss_mask) == 0


# --------------------------------------------------------------------------------------------------
# schedules.py
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("schedule", [PLAIN, LTX_VIDEO_091, FlowSchedule(use_dynamic_shifting=False, shift=3.0)])
@pytest.mark.parametrize("num_tokens", [64, 4400])
def test_schedule_runs_from_one_to_zero_monotone(schedule, num_tokens):
    sigmas = schedule.sigmas(10, num_tokens)
    assert sigmas.shape == (11,)
    assert sigmas[0].item() == 1.0 and sigmas[-1].item() == 0.0
    assert torch.all(sigmas[1:] < sigmas[:-1])
    if schedule.shift_terminal is not None:
        assert sigmas[-2].item() == pytest.approx(schedule.shift_terminal)


def test_shift_keeps_more_steps_at_high_noise():
    plain = PLAIN.sigmas(20, 1024)
    shifted = FlowSchedule(use_dynamic_shifting=False, shift=3.0, shift_terminal=None).sigmas(20, 1024)
    assert (shifted > 0.5).sum() > (plain > 0.5).sum()
    assert torch.all(shifted[1:-1] > plain[1:-1])


@pytest.mark.parametrize("num_tokens, num_steps", [(40 * 22 * 5, 30), (4 * 2 * 4, 10), (1024, 8)])
def test_schedule_matches_diffusers_scheduler_with_ltx_091_config(num_tokens, num_steps):
    from diffusers import FlowMatchEulerDiscreteScheduler
    from diffusers.pipelines.ltx.pipeline_ltx import calculate_shift

    # LTX-Video 0.9.1's scheduler/scheduler_config.json, as diffusers' conversion script writes it.
    config = dict(use_dynamic_shifting=True, base_shift=0.95, max_shift=2.05, base_image_seq_len=1024,
                  max_image_seq_len=4096, shift_terminal=0.1)
    scheduler = FlowMatchEulerDiscreteScheduler(**config)
    mu = calculate_shift(num_tokens, 1024, 4096, 0.95, 2.05)
    scheduler.set_timesteps(sigmas=np.linspace(1.0, 1.0 / num_steps, num_steps), mu=mu)
    assert FlowSchedule.from_config(dict(scheduler.config)) == LTX_VIDEO_091
    torch.testing.assert_close(LTX_VIDEO_091.sigmas(num_steps, num_tokens), scheduler.sigmas, atol=1e-6, rtol=0)
    assert LTX_VIDEO_091.shift_for(num_tokens) == pytest.approx(math.exp(mu))


def test_schedule_is_read_from_the_model_folder(tmp_path):
    import json

    assert FlowSchedule.from_folder(None) == LTX_VIDEO_091
    assert FlowSchedule.from_folder(tmp_path) == LTX_VIDEO_091  # no scheduler/: LTX-Video 0.9.1's values
    (tmp_path / "scheduler").mkdir()
    (tmp_path / "scheduler" / "scheduler_config.json").write_text(json.dumps(
        {"_class_name": "FlowMatchEulerDiscreteScheduler", "use_dynamic_shifting": False, "shift": 3.0, "shift_terminal": None}
    ))
    assert FlowSchedule.from_folder(tmp_path) == FlowSchedule(use_dynamic_shifting=False, shift=3.0, shift_terminal=None)
    (tmp_path / "scheduler" / "scheduler_config.json").write_text(json.dumps({"use_karras_sigmas": True}))
    with pytest.raises(ValueError, match="use_karras_sigmas"):
        FlowSchedule.from_folder(tmp_path)


@pytest.mark.parametrize("num_steps", [30, 10, 7])
def test_linear_quadratic_levels_are_ltx_condition_pipelines_on_the_095_scheduler(num_steps):
    from diffusers import FlowMatchEulerDiscreteScheduler
    from diffusers.pipelines.ltx.pipeline_ltx_condition import linear_quadratic_schedule

    from drivelaw.diffusion.schedules import LTX_VIDEO_095

    # What LTXConditionPipeline (and the official DriveLaW pipelines) do: its linear-quadratic sigmas
    # as timesteps on LTX-Video 0.9.5's scheduler, which leaves them unshifted.
    scheduler = FlowMatchEulerDiscreteScheduler(**LTX_VIDEO_095.to_config())
    scheduler.set_timesteps(timesteps=(linear_quadratic_schedule(num_steps) * 1000).tolist())
    levels = LinearQuadraticSchedule().sigmas(num_steps, num_tokens=6144)
    torch.testing.assert_close(levels, scheduler.sigmas, atol=1e-6, rtol=0)
    assert levels[0] == 1.0 and levels[-1] == 0.0 and torch.all(levels[1:] < levels[:-1])
    assert (levels > 0.9751).sum() == num_steps // 2  # half the steps above 1 - threshold_noise, the next at it
    # The same levels for any token count, unlike LTX-Video 0.9.1's shifted and stretched schedule.
    torch.testing.assert_close(LinearQuadraticSchedule().sigmas(num_steps, 64), levels)
    if num_steps == 30:
        torch.testing.assert_close(levels[:3], torch.tensor([1.0, 0.99833, 0.99667]), atol=1e-5, rtol=0)


def test_linear_quadratic_levels_refuse_a_shift():
    from drivelaw.diffusion.schedules import build_sampling_schedule

    assert build_sampling_schedule("scheduler", LTX_VIDEO_091) is LTX_VIDEO_091
    assert build_sampling_schedule("linear_quadratic", LTX_VIDEO_091) == LinearQuadraticSchedule()
    with pytest.raises(ValueError, match="sampling_shift=3.0 .*never shifted"):
        build_sampling_schedule("linear_quadratic", LTX_VIDEO_091, shift=3.0)
    with pytest.raises(ValueError, match="sampling_schedule must be"):
        build_sampling_schedule("karras", LTX_VIDEO_091)


# --------------------------------------------------------------------------------------------------
# sampler.py
# --------------------------------------------------------------------------------------------------


def test_sampler_recovers_x0_and_keeps_conditioning_bit_exact():
    g = make_generator()
    x0 = torch.randn(LATENT_SHAPE, generator=g)
    clean_mask = conditioning_mask(1)
    latents = torch.randn(LATENT_SHAPE, generator=g)
    calls: list[torch.Tensor] = []
    sampler = FlowEulerSampler(num_steps=6, shift=2.0)
    result = sampler.sample(oracle_denoiser(x0, calls), latents, clean_latents=x0, clean_mask=clean_mask)

    torch.testing.assert_close(result.latents, x0, atol=1e-5, rtol=1e-5)
    assert torch.equal(result.latents[:, :, 0], x0[:, :, 0])
    assert result.velocities_evaluated == 6 == len(calls)
    # The denoiser sees sigma 0 on conditioning tokens and the schedule's level elsewhere.
    for sigma_seen, level in zip(calls, sampler.sigmas[:-1]):
        assert torch.all(sigma_seen[:, 0] == 0)
        assert torch.allclose(sigma_seen[:, 1:], level)


def test_conditioning_stays_exact_even_if_denoiser_moves_it():
    g = make_generator()
    clean = torch.randn(LATENT_SHAPE, generator=g)
    latents = torch.randn(LATENT_SHAPE, generator=g)
    result = FlowEulerSampler(num_steps=4).sample(
        lambda x, s: torch.randn(x.shape, generator=g),
        latents,
        clean_latents=clean,
        clean_mask=conditioning_mask(2),
    )
    assert torch.equal(result.latents[:, :, :2], clean[:, :, :2])


def test_hooks_are_called_once_per_step_and_their_latents_are_used():
    seen: list[tuple[int, float, bool]] = []
    marker = 123.0

    def recording_hook(state: StepState):
        seen.append((state.index, state.sigma, state.previous_velocity is not None))
        assert state.num_steps == 5
        if state.index == 2:
            return torch.full_like(state.latents, marker)
        return None

    denoise_inputs: list[torch.Tensor] = []

    def denoise(latents, sigma):
        denoise_inputs.append(latents.clone())
        return torch.zeros_like(latents)

    clean_mask = conditioning_mask(1)
    clean = torch.zeros(LATENT_SHAPE)
    sampler = FlowEulerSampler(num_steps=5)
    result = sampler.sample(denoise, torch.randn(LATENT_SHAPE), clean, clean_mask, hooks=[recording_hook])

    assert [index for index, _, _ in seen] == [0, 1, 2, 3, 4]
    assert [sigma for _, sigma, _ in seen] == pytest.approx(sampler.sigmas[:-1].tolist())
    assert [has_previous for _, _, has_previous in seen] == [False, True, True, True, True]
    # The hook's latents reach the denoiser, with the conditioning frame reset afterwards.
    assert torch.all(denoise_inputs[2][:, :, 1:] == marker)
    assert torch.equal(denoise_inputs[2][:, :, 0], clean[:, :, 0])
    assert torch.all(result.latents[:, :, 1:] == marker)  # zero velocity keeps them
    assert result.velocities_evaluated == 5


def test_hook_denoise_calls_are_counted():
    def hook(state: StepState):
        state.denoise(state.latents, state.token_sigma())
        return None

    result = FlowEulerSampler(num_steps=4).sample(
        lambda x, s: torch.zeros_like(x), torch.randn(LATENT_SHAPE), hooks=[hook]
    )
    assert result.velocities_evaluated == 8


def test_guided_scales():
    latents, sigma = torch.randn(LATENT_SHAPE), torch.rand(BATCH, LATENT_FRAMES, LATENT_SIZE, LATENT_SIZE)

    def cond(x, s):
        return x + 1.0

    def uncond(x, s):
        return x - 1.0

    assert guided(cond, uncond, 1.0) is cond
    torch.testing.assert_close(guided(cond, uncond, 0.0)(latents, sigma), uncond(latents, sigma))
    torch.testing.assert_close(guided(cond, uncond, 3.0)(latents, sigma), latents + 5.0)


# --------------------------------------------------------------------------------------------------
# reinjection.py
# --------------------------------------------------------------------------------------------------


def edge_scene(size: int = 64) -> torch.Tensor:
    """RGB ``(1, 3, 1, size, size)``: a smooth gradient sky on top, a sharp vertical edge below."""
    image = torch.zeros(size, size)
    half = size // 2
    image[:half] = torch.linspace(0.6, 0.4, half).view(-1, 1)  # smooth sky
    image[half:, :half] = -0.8  # dark road on the left
    image[half:, half:] = 0.8  # bright wall on the right
    return image.expand(1, 3, 1, size, size).clone()


def test_high_frequency_mask_marks_the_edge_not_the_sky():
    size = 64
    mask = high_frequency_mask(edge_scene(size), beta=1.0)
    assert mask.shape == (1, 1, 1, size, size) and mask.dtype == torch.bool
    image_mask = mask[0, 0, 0]
    half = size // 2
    # The Laplacian's 3x3 support lets the horizon touch the last sky row; the rest is untouched.
    assert not image_mask[: half - 1].any()
    assert image_mask[half + 1 :, half - 1 : half + 1].all()  # both sides of the edge
    assert not image_mask[half + 1 :, : half - 2].any() and not image_mask[half + 1 :, half + 2 :].any()


def test_high_frequency_mask_is_per_frame_and_flat_frames_mark_nothing():
    scene = edge_scene(32)
    frames = torch.cat([scene, torch.zeros_like(scene), 0.01 * scene], dim=2)  # (1, 3, 3, H, W)
    mask = high_frequency_mask(frames, beta=1.0)
    assert not mask[:, :, 1].any()
    # The threshold scales with each frame's own response, so a faint copy gets the same mask.
    assert torch.equal(mask[:, :, 0], mask[:, :, 2])


def test_to_latent_mask_folds_causal_frames():
    pixel_mask = torch.zeros(BATCH, 1, PIXEL_FRAMES, PIXEL_SIZE, PIXEL_SIZE, dtype=torch.bool)
    pixel_mask[:, :, [0, 8, 16]] = True
    latent_grid = (LATENT_FRAMES, LATENT_SIZE, LATENT_SIZE)
    latent_mask = to_latent_mask(pixel_mask, latent_grid)
    assert latent_mask.shape == (BATCH, 1, LATENT_FRAMES, LATENT_SIZE, LATENT_SIZE)
    assert latent_mask.dtype == torch.float32 and torch.all(latent_mask == 1)
    assert torch.all(to_latent_mask(~pixel_mask, latent_grid) == 0)

    # Spatially nearest: the top-left pixel of each 8x8 block decides.
    spatial = torch.zeros(1, 1, 1, PIXEL_SIZE, PIXEL_SIZE, dtype=torch.bool)
    spatial[..., SPATIAL_RATIO, 2 * SPATIAL_RATIO] = True
    spatial[..., 1, 1] = True  # not a block corner: dropped
    expected = torch.zeros(1, 1, 1, LATENT_SIZE, LATENT_SIZE)
    expected[..., 1, 2] = 1
    assert torch.equal(to_latent_mask(spatial, (1, LATENT_SIZE, LATENT_SIZE)), expected)


class EdgeDecoder:
    """Decodes any latents to the same frames: a vertical edge at pixel column 16 from pixel frame 8 on."""

    def __init__(self):
        self.calls = 0

    def __call__(self, latents: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        frames = torch.zeros(latents.shape[0], 3, PIXEL_FRAMES, PIXEL_SIZE, PIXEL_SIZE)
        frames[:, :, 8:, :, PIXEL_SIZE // 2 :] = 0.9
        return frames


def expected_edge_tokens() -> torch.Tensor:
    """Latent tokens the EdgeDecoder's mask reaches: (B, 1, F, h, w) bool."""
    frames = EdgeDecoder()(torch.zeros(LATENT_SHAPE))
    return to_latent_mask(high_frequency_mask(frames, 1.0), (LATENT_FRAMES, LATENT_SIZE, LATENT_SIZE)).bool()


@pytest.mark.parametrize("x0_from", ["extra_pass", "previous_step"])
def test_reinjection_changes_only_masked_tokens_in_first_steps(x0_from):
    num_steps, reinjected_steps = 5, 3
    g = make_generator()
    x0 = torch.randn(LATENT_SHAPE, generator=g)
    clean_mask = conditioning_mask(1)
    decoder = EdgeDecoder()
    reinjection = ReinjectionHook(decoder, beta=1.0, strength=0.3, steps=reinjected_steps, x0_from=x0_from)
    changed: list[torch.Tensor] = []

    def watching_hook(state: StepState):
        new = reinjection(state)
        changed.append(torch.zeros(()) if new is None else (new != state.latents).any(dim=1, keepdim=True))
        return new

    expected = expected_edge_tokens() & ~clean_mask.unsqueeze(1)
    assert expected.any() and not expected.all()

    result = FlowEulerSampler(num_steps).sample(
        oracle_denoiser(x0),
        torch.randn(LATENT_SHAPE, generator=g),
        clean_latents=x0,
        clean_mask=clean_mask,
        hooks=[watching_hook],
        generator=make_generator(1),
    )
    assert len(changed) == num_steps
    for index, step_changes in enumerate(changed):
        if index < reinjected_steps:
            assert torch.equal(step_changes, expected), index
        else:
            assert not step_changes.any(), index
    assert decoder.calls == reinjected_steps
    assert reinjection.last_mask_fraction == pytest.approx(
        expected.float().sum().item() / (~clean_mask).sum().item()
    )
    assert torch.equal(result.latents[:, :, 0], x0[:, :, 0])

    extra_calls = reinjected_steps if x0_from == "extra_pass" else 1  # previous_step: step 0 only
    assert result.velocities_evaluated == num_steps + extra_calls


def test_previous_step_estimate_equals_previous_clean_prediction():
    """``x_k - s_k v_{k-1}`` is the clean estimate the previous step made at ``s_{k-1}``."""
    g = make_generator()
    x_prev, v_prev = torch.randn(LATENT_SHAPE, generator=g), torch.randn(LATENT_SHAPE, generator=g)
    sigma_prev, sigma = 0.9, 0.7
    x_k = x_prev + (sigma - sigma_prev) * v_prev
    state = StepState(
        index=1,
        num_steps=3,
        sigma=sigma,
        sigma_next=0.4,
        latents=x_k,
        clean_mask=None,
        denoise=lambda x, s: pytest.fail("previous_step must not call the denoiser after step 0"),
        previous_velocity=v_prev,
        generator=None,
    )
    estimate = ReinjectionHook(EdgeDecoder(), x0_from="previous_step").estimate_x0(state)
    torch.testing.assert_close(estimate, x0_from_velocity(x_prev, v_prev, sigma_prev))


def test_the_official_x0_estimate_is_one_minus_two_s_x0_plus_two_s_eps():
    """The released code's ``x_s + s v``: with ``x_s = (1 - s) x0 + s eps`` and ``v = eps - x0``."""
    g = make_generator()
    x0, eps, sigma = torch.randn(LATENT_SHAPE, generator=g), torch.randn(LATENT_SHAPE, generator=g), 0.8
    x_s, v = (1 - sigma) * x0 + sigma * eps, eps - x0
    state = StepState(index=0, num_steps=3, sigma=sigma, sigma_next=0.5, latents=x_s, clean_mask=None,
                      denoise=lambda x, s: v, previous_velocity=None, generator=None)
    torch.testing.assert_close(ReinjectionHook(EdgeDecoder()).estimate_x0(state), x0)
    official = ReinjectionHook(EdgeDecoder(), x0_estimate="official").estimate_x0(state)
    torch.testing.assert_close(official, (1 - 2 * sigma) * x0 + 2 * sigma * eps)
    with pytest.raises(ValueError, match="x0_estimate"):
        ReinjectionHook(EdgeDecoder(), x0_estimate="minus")


def test_keyed_draws_depend_on_the_sample_and_the_step_not_on_the_batch():
    from drivelaw.diffusion.keyed_noise import KeyedDraws, training_draws

    pair = KeyedDraws(["a", "b"], "train-3")
    assert torch.equal(pair.randn("noise", (2, 3))[1], KeyedDraws(["b"], "train-3").randn("noise", (2, 3))[0])
    assert torch.equal(pair.rand("t", ())[:1], KeyedDraws(["a"], "train-3").rand("t", ()))
    assert not torch.equal(pair.randn("noise", (2, 3)), KeyedDraws(["a", "b"], "train-4").randn("noise", (2, 3)))
    assert not torch.equal(pair.randn("noise", (4,)), pair.randn("other", (4,)))  # each draw its own stream
    assert training_draws("batch", ["a"], 3) is None
    assert training_draws("keyed", ["a", "b"], 3) == pair


def test_token_sigmas_from_given_draws_keep_the_clean_frames_clean():
    uniform = torch.full((2, 3, 1, 1), 0.5)
    sigma, mask = sample_token_sigmas((2, 3, 1, 1), 1, uniform=uniform)
    assert sigma[:, 0].eq(0).all() and sigma[:, 1:].eq(0.5).all() and mask[:, 0].eq(0).all()
    with pytest.raises(ValueError, match="uniform draws of shape"):
        sample_token_sigmas((2, 4, 1, 1), 1, uniform=uniform)
