"""drivelaw's official DriveLaW-Act expert against the official implementation's own outputs.

The fixture (tests/fixtures/README.md) holds a small random expert in the official state-dict format
and what the official code computed with it; no official code runs here.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch

from drivelaw.models.official_action import (
    OfficialActionConfig,
    OfficialActionExpert,
    linear_quadratic_sigmas,
    official_denormalize,
    official_plan,
)

FIXTURE = Path(__file__).parent / "fixtures" / "official_action_tiny.pt"


@pytest.fixture(scope="module")
def official():
    return torch.load(FIXTURE, weights_only=True)


@pytest.fixture(scope="module")
def expert(official):
    config = official["config"]
    model = OfficialActionExpert(OfficialActionConfig(
        depth=config["num_layers"], heads=config["action_num_attention_heads"], head_dim=config["action_attention_head_dim"],
        video_width=config["video_width"],
    ))
    result = model.load_state_dict(official["state_dict"], strict=True)  # raises on any missing or unexpected key
    assert not result.missing_keys and not result.unexpected_keys
    return model.eval()


def test_the_official_state_dict_loads_key_for_key(official, expert):
    assert set(expert.state_dict()) == set(official["state_dict"]) and len(official["state_dict"]) == 96
    for name, tensor in expert.state_dict().items():
        assert tensor.shape == official["state_dict"][name].shape, name


def test_one_forward_pass_is_the_officials(official, expert):
    with torch.no_grad():
        out = expert(official["noise"], official["timesteps"], official["ego_status"], official["video_blocks"])
    torch.testing.assert_close(out, official["forward"], atol=1e-5, rtol=0)


def test_the_ten_step_plan_is_the_officials(official, expert):
    sigmas = linear_quadratic_sigmas(10)
    torch.testing.assert_close(sigmas * 1000, official["scheduler_timesteps"], atol=1e-3, rtol=0)
    plan = official_plan(expert, official["ego_status"], official["video_blocks"], official["noise"], steps=10)
    torch.testing.assert_close(plan, official["plan"], atol=1e-5, rtol=0)


def test_the_released_sizes_and_the_denormalization():
    released = OfficialActionExpert()
    count = sum(p.numel() for p in released.parameters())
    assert released.config.width == 512 and len(released.action_blocks) == 28
    assert len(released.state_dict()) == 721  # the released file's action_* keys
    assert round(count / 1e5) == 1313, count  # 131.3M, as the official model counts
    corners = official_denormalize(torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    torch.testing.assert_close(corners, torch.tensor([[-1.57, -19.68, -1.67], [65.17, 22.32, 1.86]]))


def test_video_blocks_must_match_the_action_blocks(official, expert):
    with pytest.raises(ValueError, match="2 video block outputs for 3 action blocks"):
        expert(official["noise"], official["timesteps"], official["ego_status"], official["video_blocks"][:2])


def test_a_chained_planner_trains_and_plans_with_the_official_expert():
    from drivelaw.lit.planner import ChainedPlanner

    model = ChainedPlanner(preset="tiny", video_mode="frozen", action_arch="official", action_steps=10, sampling_steps=10)
    assert isinstance(model.action_dit, OfficialActionExpert) and len(model.action_dit.action_blocks) == 4  # one per DiT block
    assert not any(key.startswith("normalizer.") for key in model.state_dict())  # a fixed range, nothing fitted
    generator = torch.Generator().manual_seed(0)
    batch = {
        "key": ["a", "b", "c"],
        "features": [torch.randn(3, 10, 64, generator=generator) for _ in range(4)],
        "ego_status": torch.tensor([[8.0, 0, 0, 0, 0, 1, 0, 0]] * 3),
        "trajectory": torch.stack([torch.arange(1, 9).float() * 4, torch.zeros(8), torch.zeros(8)], -1).expand(3, 8, 3),
    }
    loss = model.action_loss(batch, batch["features"], generator)
    loss.backward()
    assert torch.isfinite(loss) and model.action_dit.action_blocks[0].attn2.to_k.weight.grad is not None
    plan = model.plan(batch)
    assert plan.shape == (3, 8, 3) and torch.isfinite(plan).all()
    assert (plan[..., 0] >= -1.57 - 1e-4).all() and (plan[..., 0] <= 65.17 + 1e-4).all()  # the official range, clamped
    torch.testing.assert_close(model.plan({**batch, "key": ["b"], "features": [f[1:2] for f in batch["features"]],
                                           "ego_status": batch["ego_status"][1:2]}), plan[1:2])  # noise per key


def test_official_arch_refuses_feature_norm():
    from drivelaw.errors import ConfigError
    from drivelaw.lit.planner import ChainedPlanner

    with pytest.raises(ConfigError, match="feature_norm: false"):
        ChainedPlanner(preset="tiny", video_mode="frozen", action_arch="official", feature_norm=True)


@pytest.fixture(scope="module")
def released_folders(tmp_path_factory):
    """A tiny release in the official layout: a DriveLaW-Video pipeline folder (vae, transformer, text
    encoder, tokenizer) and a DriveLaW-Act folder whose transformer file holds the stock keys plus action_* keys."""
    from safetensors.torch import save_file

    from drivelaw.models.build import build_video_models

    root = tmp_path_factory.mktemp("release")
    video, act = root / "DriveLaW-Video", root / "DriveLaW-Act"
    models = build_video_models("tiny", None, seed=0)
    models.vae.vae.save_pretrained(video / "vae")
    models.dit.transformer.save_pretrained(video / "transformer")
    models.text.encoder.save_pretrained(video / "text_encoder")
    models.text.tokenizer.save_pretrained(video / "tokenizer")
    torch.manual_seed(1)
    config = models.dit.transformer.config
    expert = OfficialActionExpert(OfficialActionConfig(depth=config.num_layers, heads=4, head_dim=16,
                                                       video_width=config.num_attention_heads * config.attention_head_dim))
    fine_tuned = {k: v + 0.01 for k, v in models.dit.transformer.state_dict().items()}  # stage 3 moved the DiT too
    (act / "transformer").mkdir(parents=True)
    (act / "transformer" / "config.json").write_text((video / "transformer" / "config.json").read_text())
    save_file({**fine_tuned, **expert.state_dict()}, act / "transformer" / "diffusion_pytorch_model.safetensors")
    return video, act, fine_tuned, expert.state_dict()


def test_import_official_turns_the_release_into_a_planner_checkpoint(released_folders, tmp_path, capsys):
    from drivelaw.commands.main import main
    from drivelaw.lit.planner import ChainedPlanner
    from drivelaw.models.planning_policy import load_planning_policy

    video, act, fine_tuned, action = released_folders
    out = tmp_path / "official.ckpt"
    assert main(["import-official", "--video", str(video), "--act", str(act), "--out", str(out), "--preset", "tiny"]) == 0
    assert f"{len(fine_tuned)} Video DiT keys and {len(action)} action-expert keys" in capsys.readouterr().out

    policy = load_planning_policy(out)  # what drivelaw navsim plan and the NAVSIM agent load
    from drivelaw.diffusion.schedules import LinearQuadraticSchedule

    # The official agent's video schedule: 10 linear-quadratic levels on 0.9.5's unshifted scheduler.
    assert policy.features.sampler.schedule == LinearQuadraticSchedule() and policy.features.sampling_steps == 10
    torch.testing.assert_close(policy.action_dit.state_dict()["action_proj_out.weight"], action["action_proj_out.weight"])
    name = "transformer_blocks.0.attn1.to_q.weight"
    torch.testing.assert_close(policy.features.dit.transformer.state_dict()[name], fine_tuned[name])  # Act's DiT, not Video's
    # A transformer folder itself (the official trainer's step_<N>_ema/, its EMA copy) imports the same.
    assert main(["import-official", "--video", str(video), "--act", str(act / "transformer"), "--out", str(tmp_path / "ema.ckpt"),
                 "--preset", "tiny"]) == 0
    # Its config.json is not needed (the DiT layout is --video's), and the weights file itself will do.
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "diffusion_pytorch_model.safetensors").symlink_to(act / "transformer" / "diffusion_pytorch_model.safetensors")
    for source in (bare, bare / "diffusion_pytorch_model.safetensors"):
        assert main(["import-official", "--video", str(video), "--act", str(source), "--out", str(tmp_path / "bare.ckpt"),
                     "--preset", "tiny"]) == 0
        torch.testing.assert_close(load_planning_policy(tmp_path / "bare.ckpt").action_dit.state_dict()["action_proj_out.weight"],
                                   action["action_proj_out.weight"])
    planner = ChainedPlanner.load_from_checkpoint(out, map_location="cpu", weights_only=True).eval()  # drivelaw test / predict
    batch = {"key": ["k"], "history": torch.zeros(1, 3, 4, 64, 128), "prompt": ["a road"], "ego_status": torch.tensor([[5.0, 0, 0, 0, 0, 1, 0, 0]])}
    torch.testing.assert_close(planner.plan(batch), policy.plan(batch))


def test_import_official_stores_the_constant_prompt_and_official_sampling_warns_without_it(released_folders, tmp_path, capsys):
    import drivelaw.integrations.navsim as adapter
    from drivelaw.commands.main import main
    from drivelaw.models.planning_policy import load_planning_policy

    video, act, _, _ = released_folders
    args = ["import-official", "--video", str(video), "--act", str(act), "--preset", "tiny"]
    (tmp_path / "prompt.txt").write_text("a stand-in prompt, trailing space \n")
    assert main([*args, "--out", str(tmp_path / "file.ckpt"), "--constant-prompt-file", str(tmp_path / "prompt.txt")]) == 0
    assert main([*args, "--out", str(tmp_path / "text.ckpt"), "--constant-prompt", "a stand-in prompt, trailing space "]) == 0
    for name in ("file.ckpt", "text.ckpt"):
        assert torch.load(tmp_path / name, weights_only=True)["hyper_parameters"]["constant_prompt"] == "a stand-in prompt, trailing space "
        assert load_planning_policy(tmp_path / name).features.constant_prompt == "a stand-in prompt, trailing space "
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "none.ckpt")]) == 0
    assert "no --constant-prompt" in capsys.readouterr().out
    agent = adapter.DriveLawAgent(str(tmp_path / "none.ckpt"), device="cpu", width=128, height=64, official_sampling=True, seed=42)
    with pytest.warns(UserWarning, match=r"no constant_prompt.*--constant-prompt.*videodrive_agent\.py, VideoDriveAgent\.forward_test"):
        agent.initialize()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        adapter.DriveLawAgent(str(tmp_path / "text.ckpt"), device="cpu", width=128, height=64, official_sampling=True).initialize()
    assert not [w for w in caught if "constant_prompt" in str(w.message)]


def test_a_checkpoint_whose_pretrained_folder_moved_loads_with_the_override(released_folders, tmp_path):
    import drivelaw.integrations.navsim as adapter
    from drivelaw.commands.main import main
    from drivelaw.models.planning_policy import load_planning_policy

    video, act, _, action = released_folders
    out = tmp_path / "official.ckpt"
    assert main(["import-official", "--video", str(video), "--act", str(act), "--out", str(out), "--preset", "tiny"]) == 0
    state = torch.load(out, weights_only=True)
    state["hyper_parameters"]["pretrained"] = str(tmp_path / "other-machine" / "DriveLaW-Video")  # written elsewhere
    torch.save(state, out)
    with pytest.raises(FileNotFoundError, match="not a folder on this machine.*--pretrained"):
        load_planning_policy(out)
    policy = load_planning_policy(out, pretrained=video)
    torch.testing.assert_close(policy.action_dit.state_dict()["action_proj_out.weight"], action["action_proj_out.weight"])
    agent = adapter.DriveLawAgent(str(out), device="cpu", width=128, height=64, pretrained=str(video))
    agent.initialize()
    assert agent.planner is not None


def test_import_official_names_what_does_not_fit(released_folders, tmp_path, capsys):
    from safetensors.torch import load_file, save_file

    from drivelaw.commands.main import main

    video, act, _, _ = released_folders
    broken = tmp_path / "act"
    (broken / "transformer").mkdir(parents=True)
    (broken / "transformer" / "config.json").write_text((act / "transformer" / "config.json").read_text())
    state = load_file(act / "transformer" / "diffusion_pytorch_model.safetensors")
    del state["action_blocks.1.ff.w3.weight"]
    save_file(state, broken / "transformer" / "diffusion_pytorch_model.safetensors")
    args = ["import-official", "--video", str(video), "--out", str(tmp_path / "x.ckpt"), "--preset", "tiny"]
    assert main([*args, "--act", str(broken)]) == 2
    assert "missing 1 (e.g. ['action_blocks.1.ff.w3.weight'])" in capsys.readouterr().err
    assert main([*args, "--act", str(video)]) == 2  # a plain LTX transformer
    assert "no action_* keys" in capsys.readouterr().err
    assert main([*args, "--act", str(tmp_path / "nowhere")]) == 2
    assert "expected layout" in capsys.readouterr().err


def test_the_ltx_095_preset_is_the_095_config():
    from diffusers import AutoencoderKLLTXVideo

    from drivelaw.diffusion.schedules import LTX_VIDEO_095, FlowSchedule
    from drivelaw.models.presets import ltx_version, video_preset

    # diffusers' scripts/convert_ltx_to_diffusers.py, get_vae_config("0.9.5")
    expected = {
        "block_out_channels": (128, 256, 512, 1024, 2048), "layers_per_block": (4, 6, 6, 2, 2),
        "decoder_layers_per_block": (5, 5, 5, 5), "decoder_inject_noise": (False, False, False, False),
        "downsample_type": ("spatial", "temporal", "spatiotemporal", "spatiotemporal"),
        "spatio_temporal_scaling": (True, True, True, True), "timestep_conditioning": True, "patch_size": 4,
    }
    config = video_preset("paper-0.9.5").vae
    assert {key: config[key] for key in expected} == expected
    with torch.device("meta"):
        vae = AutoencoderKLLTXVideo(**config)
    assert (vae.spatial_compression_ratio, vae.temporal_compression_ratio) == (32, 8)
    assert ltx_version(dict(vae.config)) == "0.9.5" and ltx_version(video_preset("paper").vae) == "0.9.1"
    assert FlowSchedule.from_folder(None, "paper-0.9.5") == LTX_VIDEO_095 and not LTX_VIDEO_095.use_dynamic_shifting


def test_import_official_refuses_a_video_folder_of_another_ltx_version(released_folders, tmp_path, capsys):
    from drivelaw.commands.main import main

    video, act, _, _ = released_folders  # the tiny folders have the 0.9.1 layout
    assert main(["import-official", "--video", str(video), "--act", str(act), "--out", str(tmp_path / "x.ckpt")]) == 2
    assert "LTX-Video 0.9.1 VAE layout; DriveLaW-Video fine-tunes LTX-Video 0.9.5" in capsys.readouterr().err


VIDEO_FIXTURE = Path(__file__).parent / "fixtures" / "official_video_tiny.pt"


def test_the_official_video_pass_is_drivelaws_video_dit_at_history_rate_one():
    """The official transformer's video half is the stock diffusers LTX transformer, and its RoPE
    coordinates (f, 32 h, 32 w), without fps scaling, are drivelaw's at fps = 8 x 1 Hz."""
    from diffusers import LTXVideoTransformer3DModel

    from drivelaw.models.video_dit import VideoDiT
    from drivelaw.models.video_features import capture_blocks

    official = torch.load(VIDEO_FIXTURE, weights_only=True)
    config = {k: v for k, v in official["config"].items() if not k.startswith("action_")}
    transformer = LTXVideoTransformer3DModel(**config).eval()
    video_state = {k: v for k, v in official["state_dict"].items() if not k.startswith("action_")}
    transformer.load_state_dict(video_state, strict=True)  # the official video half loads into diffusers' class as is
    dit = VideoDiT(transformer, spatial_compression=32, temporal_compression=8)
    latents = official["latents"]  # (B, C, 6, h, w): 4 clean history latent frames, 2 future noise frames
    batch, _, frames, height, width = latents.shape
    sigma = (torch.arange(frames) >= official["history_frames"]).float()[None, :, None, None].expand(batch, frames, height, width)
    history_rate_hz = 1.0  # what import-official sets: latent frame f at f / 20 in RoPE, as the official video_coords
    with torch.no_grad(), capture_blocks(dit, range(len(dit.blocks))) as captured:
        velocity = dit(latents, sigma, official["prompt_embeds"], official["prompt_mask"], fps=8 * history_rate_hz)
    for index, expected in enumerate(official["video_blocks"]):
        torch.testing.assert_close(captured[index], expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(velocity.flatten(2).transpose(1, 2), official["video"], atol=1e-5, rtol=0)

    expert_config = OfficialActionConfig(depth=config["num_layers"], heads=official["config"]["action_num_attention_heads"],
                                         head_dim=official["config"]["action_attention_head_dim"], video_width=32)
    expert = OfficialActionExpert(expert_config).eval()
    expert.load_state_dict({k: v for k, v in official["state_dict"].items() if k.startswith("action_")}, strict=True)
    with torch.no_grad():
        action = expert(official["actions"], official["action_timestep"], official["ego_status"], [captured[i] for i in range(3)])
    torch.testing.assert_close(action, official["action"], atol=1e-5, rtol=0)


def test_a_constant_prompt_replaces_the_batch_prompts():
    from drivelaw.lit.planner import ChainedPlanner

    batch = {"key": ["a", "b"], "history": torch.zeros(2, 3, 4, 64, 128), "ego_status": torch.zeros(2, 8),
             "prompt": ["turning left at high speed", "a standstill"]}
    constant = ChainedPlanner(preset="tiny", video_mode="frozen", constant_prompt="a road", sampling_steps=10)
    varying = ChainedPlanner(preset="tiny", video_mode="frozen", sampling_steps=10)
    same = {**batch, "prompt": ["a road", "a road"]}
    torch.testing.assert_close(constant.compute_features(batch, keyed=True)[0], varying.compute_features(same, keyed=True)[0])
    assert not torch.allclose(varying.compute_features(batch, keyed=True)[0], varying.compute_features(same, keyed=True)[0])


PIPELINE_FIXTURE = Path(__file__).parent / "fixtures" / "official_pipeline_tiny.pt"


def test_the_official_navsim_inference_end_to_end(tmp_path):
    """The official pipeline's NAVSIM call (frames -> VAE posterior samples -> one Video DiT pass ->
    10 action steps), run on tiny random components, reproduced by drivelaw from the same weights in
    the official layout, through ``drivelaw import-official`` and the checkpoint loader."""
    from diffusers import LTXVideoTransformer3DModel
    from safetensors.torch import save_file

    from drivelaw.commands.main import main
    from drivelaw.models.build import build_video_models
    from drivelaw.models.fingerprint import model_fingerprint
    from drivelaw.models.planning_policy import load_planning_policy, official_sample_policy

    official = torch.load(PIPELINE_FIXTURE, weights_only=True)
    models = build_video_models("tiny", None, seed=0)  # the fixture ran with these tiny VAE and T5 (saved from here)
    assert (model_fingerprint(models.vae), model_fingerprint(models.text)) == ("c4a5d9984710c3bf", "8a37b8bb0fe788aa"), (
        "the tiny random VAE / T5 differ from the ones the fixture was made with (another torch or diffusers)"
    )
    # The release's layout: a DriveLaW-Video pipeline folder and a DriveLaW-Act transformer file (stock + action_* keys).
    video, act = tmp_path / "DriveLaW-Video", tmp_path / "DriveLaW-Act"
    models.vae.vae.save_pretrained(video / "vae")
    models.text.encoder.save_pretrained(video / "text_encoder")
    models.text.tokenizer.save_pretrained(video / "tokenizer")
    stock_config = {k: v for k, v in official["config"].items() if not k.startswith("action_")}
    transformer = LTXVideoTransformer3DModel(**stock_config)
    transformer.load_state_dict({k: v for k, v in official["state_dict"].items() if not k.startswith("action_")}, strict=True)
    transformer.save_pretrained(video / "transformer")
    (act / "transformer").mkdir(parents=True)
    (act / "transformer" / "config.json").write_text((video / "transformer" / "config.json").read_text())
    save_file(dict(official["state_dict"]), act / "transformer" / "diffusion_pytorch_model.safetensors")
    out = tmp_path / "official.ckpt"
    assert main(["import-official", "--video", str(video), "--act", str(act), "--out", str(out), "--preset", "tiny"]) == 0

    policy = load_planning_policy(out)
    frames = official["frames"]  # uint8 (T, H, W, 3), the 4 conditioning frames at the model's size
    batch = {"history": frames.permute(3, 0, 1, 2)[None].float() / 127.5 - 1, "ego_status": official["ego_status"],
             "prompt": [official["prompt"]]}
    actions = official_sample_policy(policy, batch, official["seed"], official["noise_seed"], clip=None)
    torch.testing.assert_close(actions, official["actions"], atol=1e-5, rtol=0)

@pytest.mark.filterwarnings("ignore:official_sampling.*no constant_prompt")  # the tiny release has no prompt to give
def test_the_agent_plans_imported_weights_with_the_official_draws(released_folders, tmp_path):
    from types import SimpleNamespace as NS

    import numpy as np

    import drivelaw.integrations.navsim as adapter
    from drivelaw.commands.main import main
    from drivelaw.models.planning_policy import official_sample_policy

    video, act, _, _ = released_folders
    out = tmp_path / "official.ckpt"
    assert main(["import-official", "--video", str(video), "--act", str(act), "--out", str(out), "--preset", "tiny"]) == 0
    rng = np.random.default_rng(0)
    statuses = [NS(ego_pose=np.array([6.0 * t, 0, 0], np.float32), ego_velocity=np.array([6.0, 0], np.float32),
                   ego_acceleration=np.zeros(2, np.float32), driving_command=np.array([0, 1, 0, 0])) for t in (-1.5, -1, -0.5, 0)]
    cameras = [NS(cam_f0=NS(image=rng.integers(0, 256, (270, 480, 3), dtype=np.uint8))) for _ in statuses]
    agent_input = NS(ego_statuses=statuses, cameras=cameras, lidars=[None] * 4)
    agent = adapter.DriveLawAgent(str(out), device="cpu", width=128, height=64, official_sampling=True, seed=42)
    agent.initialize()
    poses = agent.compute_trajectory(agent_input).poses
    batch = adapter.agent_input_to_batch(agent_input, 128, 64, official_frames=True)  # stretched, as the official agent
    expected = agent.planner.normalizer.denormalize(official_sample_policy(agent.planner, batch, 42, 42))[0].numpy()
    np.testing.assert_allclose(poses, expected, atol=1e-5)
    assert (poses[:, 0] >= -1.57 - 1e-4).all() and (poses[:, 0] <= 65.17 + 1e-4).all()
    with pytest.raises(ValueError, match="official_sampling needs an action_arch: official"):
        from helpers import save_tiny_planner_checkpoint

        adapter.DriveLawAgent(str(save_tiny_planner_checkpoint(tmp_path / "paper.ckpt")), device="cpu", official_sampling=True).initialize()


@pytest.mark.filterwarnings("ignore:official_sampling.*no constant_prompt")  # the tiny release has no prompt to give
def test_navsim_plan_with_the_official_draws(released_folders, tmp_path):
    from drivelaw.commands.main import main
    from drivelaw.integrations.navsim import load_plans_json
    from test_convert_navsim import TEST_LOG, write_log

    video, act, _, _ = released_folders
    out = tmp_path / "official.ckpt"
    assert main(["import-official", "--video", str(video), "--act", str(act), "--out", str(out), "--preset", "tiny"]) == 0
    state = torch.load(out, weights_only=True)
    state["datamodule_hyper_parameters"].update(width=128, height=64)  # CPU-sized frames for the test
    torch.save(state, out)
    write_log(tmp_path / "openscene", "test", TEST_LOG, 6)
    root = tmp_path / "openscene"
    args = ["navsim", "plan", "--ckpt", str(out), "--logs", str(root / "navsim_logs" / "test"), "--sensors",
            str(root / "sensor_blobs" / "test"), "--trust-pickle", "--device", "cpu", "--official-sampling"]
    assert main([*args, "--out", str(tmp_path / "a.json"), "--batch-size", "4"]) == 1  # frames 0-2 lack history
    plans = load_plans_json(tmp_path / "a.json")
    assert len(plans) == 3  # frames 3, 4, 5
    assert main([*args, "--out", str(tmp_path / "b.json")]) == 1
    for token, poses in load_plans_json(tmp_path / "b.json").items():  # one token a call: the batch size does not matter
        torch.testing.assert_close(torch.from_numpy(poses), torch.from_numpy(plans[token]))


def test_the_official_frame_preprocessing_stretches_and_round_trips_through_uint8():
    import numpy as np

    from drivelaw.data.frame_resize import official_frames

    frames = np.full((2, 270, 480, 3), (90, 120, 200), np.uint8)  # a bluish scene
    frames[:, :, :4] = (255, 0, 0)  # a red band at the left edge
    out = official_frames(frames, 128, 64)
    assert out.shape == (3, 2, 64, 128)
    assert out[0, :, :, 0].min() > 0.9 and out[1, :, :, 0].max() < -0.9  # stretched, not cropped: the edge stays
    reddish = official_frames(frames[..., ::-1].copy(), 128, 64)  # red mean > blue mean: the official code swaps to "RGB"
    torch.testing.assert_close(reddish, out)
    pixels = (out + 1) / 2 * 255
    torch.testing.assert_close(pixels, pixels.round(), atol=1e-3, rtol=0)  # 8-bit values, as the PIL round trip leaves them


def test_the_official_per_frame_vae_encoding_at_the_095_layout():
    """The official pipeline's per-frame encoding (posterior sampled from a generator, normalized with
    the VAE's latents_mean / latents_std) on a small random 0.9.5-layout VAE, reproduced by
    ``VideoDiTFeatures.encode_history``."""
    from diffusers import AutoencoderKLLTXVideo

    from drivelaw.models.build import build_video_models
    from drivelaw.models.presets import ltx_version
    from drivelaw.models.vae import VideoVAE
    from drivelaw.models.video_features import VideoDiTFeatures

    official = torch.load(Path(__file__).parent / "fixtures" / "official_vae095_tiny.pt", weights_only=True)
    assert ltx_version(official["config"]) == "0.9.5"
    vae = AutoencoderKLLTXVideo(**official["config"]).eval()
    vae.load_state_dict(official["state_dict"], strict=True)
    models = build_video_models("tiny", None, seed=0)
    source = VideoDiTFeatures(VideoVAE(vae), models.dit, models.text)
    latents = source.encode_history(official["frames"], generator=torch.Generator().manual_seed(official["seed"]))
    torch.testing.assert_close(latents, official["latents"], atol=1e-5, rtol=0)
    mean = source.encode_history(official["frames"])  # the posterior mean: drivelaw's default
    assert (mean - official["latents"]).abs().max() > 1e-3

    # Above the 512-pixel tiles, with the VAE's tiling on as the official agent sets it.
    from drivelaw.models.planning_policy import official_vae_tiling

    big = torch.rand(official["tiled_frames_shape"], generator=torch.Generator().manual_seed(official["tiled_frames_seed"])) * 2 - 1
    assert abs(float(big.double().sum()) - official["tiled_frames_sum"]) < 1e-3, "torch's seeded draws changed"
    with official_vae_tiling(source.vae):
        tiled = source.encode_history(big, generator=torch.Generator().manual_seed(official["seed"]))
    assert not source.vae.vae.use_tiling  # restored
    torch.testing.assert_close(tiled, official["tiled_latents"], atol=1e-5, rtol=0)


def test_the_official_frame_preprocessing_is_the_official_agents():
    """The official feature builder's stretch, its agent's PIL round trip and the pipeline's
    VideoProcessor, run on 4 small 16:9 frames at 1344 x 768 (a strided sample and the sum stored)."""
    from drivelaw.data.frame_resize import official_frames

    official = torch.load(Path(__file__).parent / "fixtures" / "official_frames.pt", weights_only=True)
    width, height = official["size"]
    out = official_frames(official["frames"], width, height)  # (3, T, 768, 1344)
    stride = official["stride"]
    # Equal but for rounding ties: with another thread count the resize lands a few pixels on the
    # other side of an 8-bit step (2 / 255 in [-1, 1]; one thread: 1 of the 48384 sampled, about 50
    # of all 12.4 million).
    step = 2 / 255
    difference = (out[:, :, ::stride, ::stride] - official["sample"]).abs()
    assert difference.max() <= step + 1e-6 and (difference > 1e-6).sum() <= 2
    assert abs(float(out.double().sum()) - official["sum"]) < 1e-2 + step * 1e-5 * out.numel()  # 1e-5: 124 ties
