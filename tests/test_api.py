"""``drivelaw.api``: the notebook facade gives what the CLI gives."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from drivelaw import api
from drivelaw.commands.main import main
from drivelaw.errors import ConfigError

CONFIGS = Path(__file__).parents[1] / "configs"
STAGE3 = (CONFIGS / "stage3.yaml", CONFIGS / "tiny.yaml")
QUICK = ["--model.init_args.vae=null", "--model.init_args.video_checkpoint=none"]  # random tiny VAE and DiT
TINY = [*(part for config in STAGE3 for part in ("--config", str(config))), *QUICK]


@pytest.fixture(scope="module")
def planner_run(tmp_path_factory):
    """A tiny stage-3 planner trained 3 steps, and the plans ``drivelaw predict`` wrote for it."""
    root = tmp_path_factory.mktemp("planner")
    common = [*TINY, f"--trainer.default_root_dir={root}"]
    assert main(["fit", *common, "--trainer.max_steps=3", "--trainer.limit_val_batches=0"]) == 0
    checkpoint = api.newest_checkpoint(root / "stage3")
    assert main(["predict", *common, f"--ckpt_path={checkpoint}", "--data.init_args.predict_split=val"]) == 0
    predicted = json.loads(next(root.rglob("trajectories.json")).read_text())["trajectories"]
    return checkpoint, predicted


def test_a_checkpoint_plans_what_drivelaw_predict_wrote(planner_run):
    checkpoint, predicted = planner_run
    planner = api.DriveLaW.from_checkpoint(checkpoint)
    assert type(planner.model).__name__ == "ChainedPlanner" and planner.model.hparams.video_checkpoint == "none"
    seen = 0
    for batch in planner.batches("val"):
        plans = planner.plan(batch)
        for key, plan in zip(batch["key"], plans):
            np.testing.assert_allclose(plan.numpy(), predicted[key]["plan"], atol=1e-4)
            seen += 1
        single = planner.plan({k: v[:1] for k, v in batch.items()})  # keyed noise: any batch size, the same plan
        torch.testing.assert_close(single[0], plans[0])
    assert seen == len(predicted) > 0


def test_weights_load_into_a_model_built_from_the_config(planner_run):
    checkpoint, _ = planner_run
    loaded = api.DriveLaW.from_checkpoint(checkpoint)
    built = api.DriveLaW.from_config(*STAGE3, overrides=QUICK, checkpoint=checkpoint)
    batch = next(built.batches("val"))
    torch.testing.assert_close(built.plan(batch), loaded.plan(batch))
    maps = built.feature_maps(batch)
    features = built.features(batch)
    assert [m.shape[0] for m in maps] == [f.shape[0] for f in features]
    for grid, tokens in zip(maps, features):
        torch.testing.assert_close(grid.flatten(1, 3), tokens)  # the grid is a reshape of the tokens
    later = built.features(batch, denoise_step=10)
    assert not torch.allclose(later[0], features[0]) and built.model.features.denoise_step == 1
    torch.testing.assert_close(built.features(batch)[0], features[0])
    with pytest.raises(ConfigError, match="must be in 1..30"):
        built.features(batch, denoise_step=31)


def test_an_example_is_the_planning_view_of_a_clip(planner_run):
    checkpoint, predicted = planner_run
    planner = api.DriveLaW.from_checkpoint(checkpoint)
    clip = next(api.open_clips(planner.shards("val"), limit=1))
    example = planner.example(clip)
    assert example["key"] == [clip.key] and example["history"].shape[:3] == (1, 3, 4)
    image = api.draw_batch_bev(example, 0, planner.plan(example)[0].numpy())
    assert image.dtype == np.uint8 and image.ndim == 3 and image.std() > 0


def test_generation_with_reinjection_returns_its_masks_and_differs():
    world = api.DriveLaW.from_config(CONFIGS / "stage2.yaml", CONFIGS / "tiny.yaml",
                                     overrides=["--model.init_args.vae=null", "--model.init_args.init_checkpoint=none"])  # fmt: skip
    batch = next(world.batches("val", limit=1))
    plain = world.generate(batch, steps=4, seed=1)
    again = world.generate(batch, steps=4, seed=1)
    reinjected = world.generate(batch, reinjection=True, steps=4, seed=1)
    torch.testing.assert_close(plain["video"], again["video"])
    assert "pixel_masks" not in plain and len(reinjected["pixel_masks"]) == 3
    assert reinjected["pixel_masks"][0].shape == (batch["video"].shape[0], 1, *batch["video"].shape[2:])
    assert not torch.allclose(plain["video"], reinjected["video"])
    assert world.model.sampling_hooks == []  # the hook is removed again
    grid = api.frames_grid(plain["video"][0], columns=5)
    assert grid.dtype == np.uint8 and grid.shape[2] == 3
    with pytest.raises(ConfigError, match="has no plan"):
        world.plan(batch)


def test_token_grid_and_pca_rgb():
    tokens = torch.arange(2 * 4 * 8 * 5, dtype=torch.float32).reshape(2 * 4 * 8, 5)
    grid = api.token_grid(tokens, frames=2, aspect=2.0)
    assert grid.shape == (2, 4, 8, 5) and torch.equal(grid[1, 2, 3], tokens[32 + 2 * 8 + 3])
    rng = np.random.default_rng(0)
    features = torch.from_numpy(rng.normal(size=(3, 4, 8, 16)) * np.linspace(10, 0.1, 16)).float()
    rgb = api.pca_rgb(features)
    assert rgb.shape == (3, 4, 8, 3) and rgb.min() == 0 and rgb.max() == 1
    # the first component follows the feature of largest variance
    assert abs(np.corrcoef(rgb[..., 0].ravel(), features[..., 0].numpy().ravel())[0, 1]) > 0.9


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU"))])
def test_pca_rgb_takes_features_on_any_device_and_with_grad(device):
    features = torch.randn(2, 3, 4, 6, device=device, requires_grad=True)
    rgb = api.pca_rgb(features)
    assert isinstance(rgb, np.ndarray) and rgb.shape == (2, 3, 4, 3)


def test_a_trainable_baselines_plan_is_plain_numbers():
    from drivelaw.lit.baselines import BaselinePlanner

    planner = api.DriveLaW(BaselinePlanner(kind="ego_status_mlp", hidden_dim=8))
    plan = planner.plan({"ego_status": torch.zeros(2, 8)})
    assert plan.shape == (2, 8, 3) and not plan.requires_grad
    assert plan[0].numpy().shape == (8, 3)  # as the api docstring and notebook 04 use it


def test_bad_checkpoints_are_named(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        api.DriveLaW.from_checkpoint(tmp_path / "missing.ckpt")
    torch.save({"state_dict": {}, "hyper_parameters": {"_class_path": "mypackage.Model"}}, tmp_path / "other.ckpt")
    with pytest.raises(ConfigError, match="not a drivelaw class"):
        api.DriveLaW.from_checkpoint(tmp_path / "other.ckpt")
