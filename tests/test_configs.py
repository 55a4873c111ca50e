"""Every YAML under configs/ parses against the code (LightningCLI, nothing instantiated)."""

from pathlib import Path

import pytest

from drivelaw.commands.lightning import DriveLawCLI

CONFIGS = Path(__file__).parents[1] / "configs"
STAGES = sorted(p for p in CONFIGS.glob("stage*.yaml"))
ABLATIONS = sorted((CONFIGS / "ablations").glob("*.yaml"))
OVERLAYS = sorted(p for p in CONFIGS.rglob("*.yaml") if p not in STAGES and p not in ABLATIONS)
STAGE_OVERLAYS = [p for p in OVERLAYS if p.read_text().startswith("# overlays:")]
"""Overlays of some stages only (``tiny_planner.yaml``); the rest overlay every stage."""
OVERLAYS = [p for p in OVERLAYS if p not in STAGE_OVERLAYS]


def overlaid_stages(ablation: Path) -> list[str]:
    """An ablation's first line names the stages it overlays: ``# overlays: stage3``."""
    first = ablation.read_text().splitlines()[0]
    assert first.startswith("# overlays:"), f"{ablation.name} must start with '# overlays: stageN ...'"
    return first.split(":", 1)[1].split()


class ParseOnly(DriveLawCLI):
    def instantiate_classes(self) -> None:  # parse and type-check, build nothing
        pass


def parse(*files, extra=()):
    args = [arg for f in files for arg in ("--config", str(f))] + list(extra)
    return ParseOnly(args=args, run=False).config


def test_there_are_stage_and_ablation_configs():
    assert {p.name for p in STAGES} >= {"stage1.yaml", "stage2.yaml", "stage3.yaml"}
    names = {p.stem for p in ABLATIONS}
    assert {"representation_bev", "representation_vlm", "denoise_step_5", "reinjection_off", "without_stage1"} <= names
    assert {"baseline_constant_velocity", "baseline_constant_velocity_navsim", "baseline_ego_status_mlp"} <= names


def test_the_navsim_constant_velocity_baseline_replaces_the_planner():
    config = parse(CONFIGS / "stage3.yaml", CONFIGS / "ablations" / "baseline_constant_velocity_navsim.yaml")
    assert config["model"]["class_path"] == "drivelaw.lit.baselines.BaselinePlanner"
    assert config["model"]["init_args"]["kind"] == "constant_velocity_navsim"


@pytest.mark.parametrize("stage", STAGES, ids=lambda p: p.name)
def test_stage_config_parses_with_the_papers_values(stage):
    config = parse(stage)
    model = config["model"]["init_args"]
    assert config["trainer"]["max_steps"] > 0
    if stage.name in ("stage1.yaml", "stage2.yaml"):
        assert model["optimizer"]["init_args"]["lr"] == 1e-5
        assert model["optimizer"]["init_args"]["weight_decay"] == 0.05
        assert config["data"]["init_args"]["batch_size"] == 4
        assert config["trainer"]["max_steps"] == 30000
        assert model["vae_tiling"] and model["gradient_checkpointing"]  # the released inference tiles; 121 / 25 frames need recompute
    if stage.name == "stage3.yaml":
        assert model["gradient_checkpointing"]  # the Video DiT's video loss: 147k tokens per rank at batch 24
        assert model["optimizer"]["init_args"]["lr"] == 3e-5
        assert model["optimizer"]["init_args"]["weight_decay"] == 1e-5
        assert (model["action_steps"], model["denoise_step"]) == (5, 1)
        assert config["data"]["init_args"]["batch_size"] * 8 == 192  # per rank, on 8 GPUs
        assert tuple(model["optimizer"]["init_args"]["betas"]) == (0.9, 0.95)  # the released code's
        assert config["trainer"]["max_steps"] == 44000
        data = config["data"]["init_args"]
        assert (data["history_frames"], data["future_poses"], data["future_rate_hz"]) == (4, 8, 2.0)


def test_stage3_takes_the_released_trainers_recipe_where_the_paper_is_silent_but_not_the_tiny_chain():
    """Warm-up, EMA, prompt dropout and action flow times of run_training_videodrive.py and its
    video_model_infer_navsim.yaml; tiny_planner.yaml keeps the recipe its figures were measured with."""
    config = parse(CONFIGS / "stage3.yaml")
    model = config["model"]["init_args"]
    warmup = model["lr_scheduler"]
    assert warmup["class_path"] == "torch.optim.lr_scheduler.LinearLR"
    assert (warmup["init_args"]["start_factor"], warmup["init_args"]["end_factor"], warmup["init_args"]["total_iters"]) == (1e-3, 1.0, 1000)
    assert model["ema"] == {"decay": 0.999, "min_decay": 0.0, "update_after_step": 3000, "use_ema_warmup": True,
                            "inv_gamma": 0.5, "power": 0.75}  # fmt: skip
    assert (model["prompt_dropout"], model["action_time_sampling"]) == (0.06, "logit_normal")
    assert (model["action_time_logit_mean"], model["action_time_logit_std"]) == (0.586, 1.0)
    assert config["trainer"]["gradient_clip_val"] == 1.0
    tiny = parse(CONFIGS / "stage3.yaml", CONFIGS / "tiny.yaml", CONFIGS / "tiny_planner.yaml")["model"]["init_args"]
    assert (tiny["ema"], tiny["prompt_dropout"], tiny["action_time_sampling"]) == (None, 0.0, "uniform")
    assert tiny["lr_scheduler"]["class_path"] == "torch.optim.lr_scheduler.CosineAnnealingLR"
    assert tiny["kinematic_residual"] and not tiny["ego_prior"]
    # the ego prior's overlay, stacked after it, replaces the kinematic residual (the two are refused together)
    prior = parse(CONFIGS / "stage3.yaml", CONFIGS / "tiny.yaml", CONFIGS / "tiny_planner.yaml", CONFIGS / "ablations" / "ego_prior.yaml")
    assert prior["model"]["init_args"]["ego_prior"] and not prior["model"]["init_args"]["kinematic_residual"]


def test_the_nuscenes_overlay_scores_every_keyframe_anchor_at_3_s():
    from drivelaw.metrics.planning.protocols import HORIZONS_S, horizon_indices

    data = parse(CONFIGS / "stage3.yaml", CONFIGS / "nuscenes_eval.yaml")["data"]["init_args"]
    assert (data["future_poses"], data["future_rate_hz"]) == (6, 2.0)  # 3 s at 2 Hz
    assert (data["eval_anchors"], data["anchor_rate_hz"], data["prompt_future_s"]) == ("all", 2.0, 4.0)
    assert data["agent_categories"] == ["vehicle.", "human."]  # the boxes ST-P3 / UniAD / VAD count for collision
    assert horizon_indices(HORIZONS_S, 1 / data["future_rate_hz"], data["future_poses"]) == [1, 3, 5]


@pytest.mark.parametrize("stage", ["stage1", "stage2"])
def test_video_stages_decay_the_rate_linearly_to_a_tenth_but_not_on_the_tiny_overlay(stage):
    """The released trainer's LinearLR (1.0 -> 0.1 over the run); the tiny overlay's 200-step runs,
    whose figures the tests assert, keep their constant rate."""
    config = parse(CONFIGS / f"{stage}.yaml")
    scheduler = config["model"]["init_args"]["lr_scheduler"]
    assert scheduler["class_path"] == "torch.optim.lr_scheduler.LinearLR"
    assert (scheduler["init_args"]["start_factor"], scheduler["init_args"]["end_factor"]) == (1.0, 0.1)
    assert scheduler["init_args"]["total_iters"] == config["trainer"]["max_steps"] == 30000
    assert parse(CONFIGS / f"{stage}.yaml", CONFIGS / "tiny.yaml")["model"]["init_args"]["lr_scheduler"] is None


@pytest.mark.parametrize("stage", ["stage1", "stage2"])
def test_video_stages_decode_hybridly_with_the_papers_noise_scale_t1(stage):
    """z_t1 = (1 - t1) z0 + t1 eps (paper eq. 2): no separate noise scale (LTX's 0.025) is set."""
    model = parse(CONFIGS / f"{stage}.yaml")["model"]["init_args"]
    assert (model["hybrid_t1"], model["hybrid_noise_scale"]) == (0.05, None)


def test_stage_sizes_match_the_paper():
    stage1 = parse(CONFIGS / "stage1.yaml")["data"]["init_args"]
    stage2 = parse(CONFIGS / "stage2.yaml")["data"]["init_args"]
    assert (stage1["width"], stage1["height"], stage1["num_frames"]) == (736, 352, 121)
    assert (stage2["width"], stage2["height"], stage2["num_frames"]) == (1280, 704, 25)


@pytest.mark.parametrize("stage", STAGES, ids=lambda p: p.name)
@pytest.mark.parametrize("overlay", OVERLAYS, ids=lambda p: str(p.relative_to(CONFIGS)))
def test_overlays_compose_on_every_stage(stage, overlay):
    parse(stage, overlay)


@pytest.mark.parametrize("overlay", STAGE_OVERLAYS, ids=lambda p: p.name)
def test_stage_overlays_compose_after_tiny_on_their_stages(overlay):
    for stage in overlaid_stages(overlay):
        parse(CONFIGS / f"{stage}.yaml", CONFIGS / "tiny.yaml", overlay)


@pytest.mark.parametrize("ablation", ABLATIONS, ids=lambda p: p.name)
def test_every_ablation_parses_on_its_stage_alone_and_on_tiny(ablation):
    for stage in overlaid_stages(ablation):
        parse(CONFIGS / f"{stage}.yaml", ablation)
        parse(CONFIGS / f"{stage}.yaml", CONFIGS / "tiny.yaml", ablation)


def test_ablations_hold_only_what_changes():
    for ablation in ABLATIONS:
        assert len(ablation.read_text().splitlines()) < 25, f"{ablation.name} should only hold what changes"


def test_sweep_style_overrides_parse():
    config = parse(CONFIGS / "stage2.yaml", CONFIGS / "tiny.yaml", extra=["--model.init_args.guidance_scale=3.0", "--model.init_args.hybrid_t1=0.05"])
    assert config["model"]["init_args"]["guidance_scale"] == 3.0
    assert config["model"]["init_args"]["preset"] == "tiny"


WEIGHTS_OVERLAY = """
trainer:
  callbacks:
    - class_path: drivelaw.callbacks.VideoMetricsReport
      init_args: {i3d_weights: /weights/i3d.pt, inception_weights: /weights/inception.pth}
    - class_path: drivelaw.callbacks.NoiseReinjection
"""


def reinjection_in_effect(config):
    """The hook the model samples with once every NoiseReinjection of ``config`` is installed in list order."""
    from types import SimpleNamespace

    from drivelaw.callbacks import NoiseReinjection

    model = SimpleNamespace(sampling_hooks=[], vae=None)
    for callback in config["trainer"]["callbacks"]:
        if callback.class_path.endswith("NoiseReinjection"):
            NoiseReinjection(**dict(callback.get("init_args") or {})).install(model)
    (hook,) = model.sampling_hooks
    return hook.steps, hook.x0_estimate, hook.recipe


@pytest.mark.parametrize("stage", ["stage1", "stage2"])
@pytest.mark.parametrize("overlay, effect", [("reinjection_on", (3, "paper", "paper")), ("reinjection_off", (0, "paper", "paper")),
                                             ("reinjection_official_x0", (3, "official", "paper")),
                                             ("reinjection_official", (3, "official", "official"))])  # fmt: skip
def test_reinjection_rows_change_only_the_reinjection(stage, overlay, effect, tmp_path):
    """The noise_reinjection sweep ranks on test/fvd: a row's overlay must keep the metric weights
    the user gave (here in an overlay stacked before it) and change nothing but the reinjection."""
    weights = tmp_path / "weights.yaml"
    weights.write_text(WEIGHTS_OVERLAY)
    config = parse(CONFIGS / f"{stage}.yaml", weights, CONFIGS / "ablations" / f"{overlay}.yaml")
    (report,) = [c for c in config["trainer"]["callbacks"] if c.class_path.endswith("VideoMetricsReport")]
    assert (report.init_args.i3d_weights, report.init_args.inception_weights) == ("/weights/i3d.pt", "/weights/inception.pth")
    assert reinjection_in_effect(config) == effect
    stage_only = parse(CONFIGS / f"{stage}.yaml")["trainer"]["callbacks"]
    overlaid = parse(CONFIGS / f"{stage}.yaml", CONFIGS / "ablations" / f"{overlay}.yaml")["trainer"]["callbacks"]
    assert overlaid[: len(stage_only)] == stage_only and all(c.class_path.endswith("NoiseReinjection") for c in overlaid[len(stage_only) :])


def test_without_stage1_writes_beside_stage2_not_into_it():
    config = parse(CONFIGS / "stage2.yaml", CONFIGS / "ablations" / "without_stage1.yaml")
    assert config["stage"] == "stage2_without_stage1" and config["model"]["init_args"]["init_checkpoint"] == "none"


@pytest.mark.parametrize("overlay", ["baseline_constant_velocity", "baseline_constant_velocity_navsim"])
def test_a_constant_velocity_baseline_fit_ends_at_its_one_step(overlay):
    """`drivelaw fit` of a baseline with nothing to train (`sweeps/ego_prior.yaml` fits every row,
    then tests it) under stage3.yaml's trainer: it must count its step and stop, clipping and all.
    Under manual optimization the step count never moved and the fit ran forever."""
    import lightning as L

    from drivelaw.lit.baselines import BaselinePlanner

    config = parse(CONFIGS / "stage3.yaml", CONFIGS / "tiny.yaml", CONFIGS / "ablations" / f"{overlay}.yaml")
    trainer_config = {k: config["trainer"][k] for k in ("max_steps", "gradient_clip_val", "accelerator", "devices")}
    assert trainer_config["max_steps"] == 1 and trainer_config["gradient_clip_val"] == 1.0
    # max_epochs: a fit that never counts its step fails here instead of running forever
    trainer = L.Trainer(**trainer_config, max_epochs=3, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False)  # fmt: skip
    batches = [{"key": ["clip"]}] * 4
    trainer.fit(BaselinePlanner(kind=config["model"]["init_args"]["kind"]), train_dataloaders=batches)
    assert trainer.global_step == 1 and trainer.fit_loop.epoch_loop.batch_progress.total.completed == 1


def test_the_denoise_step_rows_read_distinct_noise_levels():
    """Table 6's rows on the official feature schedule (10 linear-quadratic steps) at stage 3's token
    count, not three near-equal levels of the 30-step shifted schedule (about 1.0 / 0.987 / 0.964)."""
    from drivelaw.diffusion.schedules import FlowSchedule, build_sampling_schedule

    sigmas = []
    for step in (1, 5, 10):
        config = parse(CONFIGS / "stage3.yaml", CONFIGS / "ablations" / f"denoise_step_{step}.yaml")
        model, data = config["model"]["init_args"], config["data"]["init_args"]
        assert model["denoise_step"] == step
        schedule = build_sampling_schedule(model["sampling_schedule"], FlowSchedule.from_folder(None, model["preset"]),
                                           model["sampling_shift"])  # fmt: skip
        tokens = (data["history_frames"] + model["future_latent_frames"]) * (data["height"] // 32) * (data["width"] // 32)
        sigmas.append(float(schedule.sigmas(model["sampling_steps"], tokens)[step - 1]))
    assert sigmas == pytest.approx([1.0, 0.98, 0.347], abs=1e-6)


def test_the_official_stage3_recipe_has_no_video_loss_and_decodes_no_future_frames():
    config = parse(CONFIGS / "stage3.yaml", CONFIGS / "ablations" / "video_mode_official.yaml")
    model, data = config["model"]["init_args"], config["data"]["init_args"]
    assert (model["video_mode"], model["video_loss_weight"], data["with_future_frames"]) == ("joint", 0.0, False)


def test_the_official_video_recipe_states_the_condition_pipelines_defaults():
    """infer.py passes none of these, so LTXConditionPipeline's own defaults are the released values."""
    import inspect

    from diffusers import LTXConditionPipeline

    defaults = {k: p.default for k, p in inspect.signature(LTXConditionPipeline.__call__).parameters.items()}
    config = parse(CONFIGS / "stage2.yaml", CONFIGS / "official" / "video_predict.yaml")
    model, data = config["model"]["init_args"], config["data"]["init_args"]
    assert model["guidance_scale"] == defaults["guidance_scale"] == 3
    assert model["conditioning_noise_scale"] == defaults["image_cond_noise_scale"] == 0.15
    assert model["rope_fps"] == defaults["frame_rate"] == 25
    assert model["prompt_tokens"] == defaults["max_sequence_length"] == 256
    assert model["hybrid_t1"] is None and defaults["decode_timestep"] == 0.0
    assert (model["anchor_frame"], model["rope_frame_position"], model["sampling_schedule"]) == (True, "first", "linear_quadratic")
    assert (data["num_frames"], data["width"], data["height"], data["history_frames"]) == (33, 1280, 704, 9)
    reinjection = [c for c in config["trainer"]["callbacks"] if c["class_path"].endswith("NoiseReinjection")][-1]["init_args"]
    assert (reinjection["strength"], reinjection["steps"], reinjection["recipe"]) == (0.3, 3, "official")
    assert reinjection_in_effect(config) == (3, "official", "official")  # the release's whole step
