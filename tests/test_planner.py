"""DriveLaW-Act on the tiny presets: plan shapes, gradient isolation, baselines, one training step."""

import pytest
import torch

from drivelaw.lit.baselines import BaselinePlanner
from drivelaw.lit.planner import ChainedPlanner

from helpers import tiny_planner, tiny_planning_batch


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    return tiny_planning_batch(tmp_path_factory.mktemp("plan"))


planner = tiny_planner


def test_plan_is_b_by_8_by_3_and_finite(batch):
    model = planner().eval()
    plan = model.plan(batch, generator=torch.Generator().manual_seed(0))
    assert plan.shape == (2, 8, 3) and torch.isfinite(plan).all()


def test_features_come_from_the_chosen_blocks_at_the_chosen_step(batch):
    model = planner(feature_blocks=[0, 2], denoise_step=3, feature_pool=2).eval()
    features = model.compute_features(batch, torch.Generator().manual_seed(0))
    # 4 history + 8 future latent frames; 64x32 -> 4x2 latent grid (16x), pooled 2x2 -> 2x1
    assert [f.shape for f in features] == [torch.Size([2, 12 * 2, 64])] * 2
    assert model.action_dit.feature_dims == (64, 64)


@pytest.mark.parametrize("sampling_schedule, denoise_step", [("scheduler", 3), ("linear_quadratic", 3), ("linear_quadratic", 10)])
def test_features_are_taken_at_the_generation_schedules_level_for_the_step(batch, sampling_schedule, denoise_step):
    from drivelaw.diffusion.schedules import LTX_VIDEO_091, linear_quadratic_sigmas

    model = planner(denoise_step=denoise_step, sampling_schedule=sampling_schedule).eval()
    seen = []
    handle = model.features.dit.register_forward_pre_hook(lambda _m, args: seen.append(args[1].clone()))
    model.compute_features(batch, torch.Generator().manual_seed(0))
    handle.remove()
    tokens = (4 + 8) * 2 * 4  # history + future latent frames on a 2x4 latent grid (64x32)
    if sampling_schedule == "scheduler":  # the schedule video generation uses for that many tokens
        expected = LTX_VIDEO_091.sigmas(10, tokens)
    else:  # the official feature loop's: 10 linear-quadratic levels, the same for any token count
        expected = linear_quadratic_sigmas(10)
        torch.testing.assert_close(expected[[0, 4, 9]], torch.tensor([1.0, 0.98, 0.347]), atol=1e-6, rtol=0)
    assert len(seen) == denoise_step  # the Euler steps before it, then the pass whose features are read
    for index, sigma in enumerate(seen):
        assert torch.all(sigma[:, :4] == 0)  # history frames stay clean
        torch.testing.assert_close(sigma[:, 4:], torch.full_like(sigma[:, 4:], float(expected[index])))
    assert model.features.feature_sigma((12, 2, 4)) == pytest.approx(float(expected[denoise_step - 1]))
    # what feature shards and the test report record
    assert model.features.last_feature_sigma == pytest.approx(float(expected[denoise_step - 1]))
    assert model.feature_sigma() == model.features.last_feature_sigma


def test_the_test_report_records_the_features_noise_level(batch):
    model = planner(denoise_step=10, sampling_schedule="linear_quadratic").eval()
    logged = {}
    model.log_dict = lambda values, **kwargs: logged.update(values)
    model._evaluate(batch, "test")
    assert float(logged["test/feature_sigma"]) == pytest.approx(0.347, abs=1e-6)


def test_evaluation_plans_and_losses_do_not_depend_on_the_batch(batch):
    model = planner().eval()
    together = model.plan(batch)
    halves = [{k: (v[rows] if isinstance(v, (torch.Tensor, list)) else v) for k, v in batch.items()} for rows in (slice(0, 1), slice(1, 2))]
    alone = model.plan(halves[0])
    torch.testing.assert_close(together[:1], alone, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(together[0], together[1])
    # val/test action loss: noise per sample key, so a batch's loss is its samples' mean, on any batch or rank layout
    logged = []
    model.log_dict = lambda values, **kwargs: logged.append(float(values["val/action_loss"]))
    for part in (batch, *halves):
        model._evaluate(part, "val")
    assert logged[0] == pytest.approx((logged[1] + logged[2]) / 2, rel=1e-5)


def dit_gradients(model, batch):
    # adaLN-Zero starts with closed gates, which would block any gradient into the features:
    # open them as a trained planner has them.
    with torch.no_grad():
        for parameter in model.action_dit.parameters():
            parameter.add_(0.02 * torch.randn_like(parameter))
    model.train()
    loss = model.action_loss(batch, model.compute_features(batch))
    loss.backward()
    return [p.grad for p in model.features.dit.parameters()]


def test_isolated_mode_stops_the_action_loss_at_the_features(batch):
    grads = dit_gradients(planner("isolated"), batch)
    assert all(g is None or g.abs().sum() == 0 for g in grads)


def test_joint_mode_lets_the_action_loss_reach_the_dit(batch):
    grads = dit_gradients(planner("joint"), batch)
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def test_isolated_mode_trains_the_dit_on_its_own_video_loss(batch):
    model = planner("isolated")
    model.train()
    loss = model.training_step(batch, 0)
    loss.backward()
    assert torch.isfinite(loss)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.features.dit.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.action_dit.parameters())


def test_gradient_checkpointing_of_the_video_dit_gives_the_same_training_gradients(batch):
    models = [planner("isolated", gradient_checkpointing=flag) for flag in (False, True)]  # one seed: the same weights
    assert [m.features.dit.transformer.gradient_checkpointing for m in models] == [False, True]
    generator = torch.Generator().manual_seed(0)  # one clip's latents, 2 history + 2 future frames (no VAE pass)
    latents = {"prompt": batch["prompt"][:1], "history_latents": torch.randn(1, 64, 2, 2, 4, generator=generator),
               "future_latents": torch.randn(1, 64, 2, 2, 4, generator=generator)}  # fmt: skip
    grads = []
    for model in models:
        model.train()
        model.video_loss(latents, generator=torch.Generator().manual_seed(1)).backward()
        grads.append([p.grad for p in model.features.dit.parameters()])
    assert any(g is not None and g.abs().sum() > 0 for g in grads[0])
    for plain, checkpointed in zip(*grads):
        torch.testing.assert_close(checkpointed, plain, rtol=1e-5, atol=1e-7)


def test_isolated_mode_without_future_frames_says_what_to_set(batch):
    model = planner("isolated")
    model.train()
    without = {k: v for k, v in batch.items() if k != "future"}
    with pytest.raises(ValueError, match="with_future_frames: true"):
        model.training_step(without, 0)


@pytest.mark.parametrize("denoise_step", [1, 2])
def test_the_official_recipe_trains_the_dit_on_the_action_loss_alone_without_a_video_pass(batch, denoise_step):
    """configs/ablations/video_mode_official.yaml: joint, video_loss_weight 0 (the released stage 3).
    Every parameter it trains receives a gradient, as DDP requires: at denoise step 1 the output head
    (after the last block read) is reached by nothing and frozen; from step 2 the Euler steps reach it."""
    model = planner("joint", video_loss_weight=0.0, denoise_step=denoise_step)
    with torch.no_grad():  # open the adaLN-Zero gates, as in dit_gradients
        for parameter in model.action_dit.parameters():
            parameter.add_(0.02 * torch.randn_like(parameter))
    model.train()
    passes = []
    handle = model.features.dit.register_forward_pre_hook(lambda *_: passes.append(1))
    logged = {}
    model.log = lambda name, value, **kwargs: logged.__setitem__(name, value)
    without = {k: v for k, v in batch.items() if k != "future"}  # with_future_frames: false
    loss = model.training_step(without, 0)
    handle.remove()
    assert len(passes) == denoise_step  # the feature pass after its Euler steps only: no video-loss pass
    assert "train/video_loss" not in logged and torch.isfinite(loss)
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.features.dit.parameters())
    unreached = [name for name, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert unreached == []
    head = model.features.dit.transformer.proj_out.weight
    assert head.requires_grad == (denoise_step > 1)
    with pytest.raises(ValueError, match="video_loss_weight=-1.0 must be >= 0"):
        planner("joint", video_loss_weight=-1.0)


def test_frozen_mode_trains_only_the_action_dit(batch):
    model = planner("frozen")
    trainable = {name.split(".")[0] for name, p in model.named_parameters() if p.requires_grad}
    assert trainable == {"action_dit"}


@pytest.mark.parametrize("representation, vlm", [("image", None), ("vlm", None), ("vlm", "tiny-qwen2.5-vl"), ("pixels", None)])
def test_other_representations_feed_the_same_planner(batch, representation, vlm):
    model = planner("frozen", representation=representation, vlm=vlm).eval()
    assert model.plan(batch).shape == (2, 8, 3)


def test_pixel_features_are_the_history_frames_patches(batch):
    model = planner("frozen", representation="pixels", pixel_patch=16)
    history = batch["history"]  # (B, 3, T, 32, 64)
    (tokens,) = model.compute_features(batch)
    frames = history.shape[2]
    assert tokens.shape == (2, frames * 2 * 4, 3 * 16 * 16)
    # token (frame 1, row 1, column 2) of sample 1 holds that square's pixels, channel-major
    square = history[1, :, 1, 16:32, 32:48]
    assert torch.equal(tokens[1, 1 * 8 + 1 * 4 + 2], square.reshape(-1))
    with pytest.raises(ValueError, match="pixel patch=24"):
        planner("frozen", representation="pixels", pixel_patch=24).compute_features(batch)


def test_image_features_cannot_be_trained_jointly():
    with pytest.raises(ValueError, match="representation: video"):
        ChainedPlanner(preset="tiny", representation="image", video_mode="joint")


def test_normalizer_statistics_are_saved_with_the_planner():
    model = planner()
    state = model.state_dict()
    assert {"normalizer.mean", "normalizer.std"} <= set(state)


def test_constant_velocity_baseline_extrapolates(batch):
    plan = BaselinePlanner(kind="constant_velocity").plan(batch)
    torch.testing.assert_close(plan[:, :, 0], batch["trajectory"][:, :, 0], atol=1e-3, rtol=0)  # handmade clips drive straight at 8 m/s


def test_constant_velocity_navsim_baseline_is_selected_by_kind_and_learns_nothing(batch):
    model = BaselinePlanner(kind="constant_velocity_navsim")
    plan = model.plan(batch)
    torch.testing.assert_close(plan[:, :, 0], batch["trajectory"][:, :, 0], atol=1e-3, rtol=0)
    assert torch.all(plan[:, :, 1:] == 0)
    assert model.training_step(batch, 0) is None and not list(model.parameters())  # fit counts one empty step (test_configs)


def test_ego_status_mlp_baseline_trains(batch):
    model = BaselinePlanner(kind="ego_status_mlp", hidden_dim=32)
    loss = model.training_step(batch, 0)
    loss.backward()
    assert torch.isfinite(loss)


def test_random_paper_size_feature_sources_are_refused_unless_allowed():
    from drivelaw.errors import ConfigError

    with pytest.raises(ConfigError, match="image_pretrained.*allow_random_weights"):
        ChainedPlanner(preset="tiny", representation="image", video_mode="frozen", image_backbone="paper")
    model = ChainedPlanner(preset="tiny", representation="image", video_mode="frozen", image_backbone="paper", allow_random_weights=True)
    assert model.random_feature_weights
    tiny = ChainedPlanner(preset="tiny", representation="image", video_mode="frozen")  # follows the preset: tiny
    assert tiny.features.feature_dims == (16, 32, 64, 64) and tiny.random_feature_weights
    assert not ChainedPlanner(preset="tiny", video_mode="frozen").random_feature_weights


@pytest.mark.parametrize("tokens, frames", [("all", 12), ("history", 4), ("future", 8)])
def test_feature_tokens_pick_the_latent_frames(batch, tokens, frames):
    model = planner(feature_tokens=tokens).eval()
    everything = planner().eval()
    features = model.compute_features(batch, keyed=True)
    assert [f.shape for f in features] == [torch.Size([2, frames * 8, 64])] * 4  # 2x4 latent grid per frame
    full = everything.compute_features(batch, keyed=True)[0].unflatten(1, (12, 8))
    start = 4 if tokens == "future" else 0
    torch.testing.assert_close(features[0], full[:, start : start + frames].flatten(1, 2))


def test_action_noise_scale_zero_gives_one_deterministic_plan(batch):
    sampled, deterministic = planner().eval(), planner(action_noise_scale=0.0).eval()
    deterministic.load_state_dict(sampled.state_dict())
    features = sampled.compute_features(batch, torch.Generator().manual_seed(0))
    with torch.no_grad():  # a trained planner's last layer is not zero: give it an output that depends on the noise
        for model in (sampled, deterministic):
            torch.nn.init.normal_(model.action_dit.final_layer.proj.weight, std=0.5)
            torch.nn.init.normal_(model.action_dit.blocks[0].modulation[-1].weight, std=0.1)
        deterministic.load_state_dict(sampled.state_dict())
    def plans(model):
        return [model.plan(batch, features=features, generator=torch.Generator().manual_seed(seed)) for seed in (0, 1)]
    first, second = plans(sampled)
    assert not torch.allclose(first, second)
    first, second = plans(deterministic)
    torch.testing.assert_close(first, second)
    with pytest.raises(ValueError, match="action_noise_scale"):
        planner(action_noise_scale=-1.0)


def test_feature_dropout_blanks_whole_samples_in_training_only():
    model = planner(video_mode="frozen", feature_dropout=0.5)
    features = [torch.randn(64, 5, 64) + 3.0 for _ in model.features.feature_dims]
    dropped = model.train().drop_features(features, torch.Generator().manual_seed(0))
    blank = model.blank_features(features)
    kept = torch.tensor([torch.equal(dropped[0][i], features[0][i]) for i in range(64)])
    blanked = torch.tensor([torch.equal(dropped[0][i], blank[0][i]) for i in range(64)])
    assert (kept ^ blanked).all() and 16 < int(blanked.sum()) < 48  # every sample whole, about half blanked
    for level in range(1, len(features)):  # a sample is blanked at every level or at none
        assert all(torch.equal(dropped[level][i], blank[level][i]) for i in torch.nonzero(blanked).flatten())
    assert all(torch.equal(a, b) for a, b in zip(model.eval().drop_features(features), features))
    with pytest.raises(ValueError, match="feature_dropout"):
        planner(feature_dropout=1.0)


def test_a_planner_of_8_poses_is_evaluated_on_6_by_its_first_6(batch):
    """nuScenes' 3 s (configs/nuscenes_eval.yaml): the plan's first 6 poses are scored, the flow loss
    (which needs the whole horizon) is left out, and the reliance variants are cut alike."""
    model = planner(action_steps=1).eval()
    short = {**batch, "trajectory": batch["trajectory"][:, :6], "agents": batch["agents"][:, :7]}
    with torch.no_grad():
        out = model.test_step(short, 0)
        full = model.test_step(batch, 0)
    assert out["plan"].shape == (2, 6, 3) and "action_loss" not in out and "action_loss" in full
    torch.testing.assert_close(out["plan"], full["plan"][:, :6])  # the same plan (noise per key), cut
    assert all(plan.shape == (2, 6, 3) for plan in out["variants"].values())
    torch.testing.assert_close(out["l2_3s"], full["l2_3s"])  # pose 5 in both
