"""The ego prior: its kinematic plan, its standardization, and the planner that refines it."""

import lightning as L
import pytest
import torch

from drivelaw.data import PlanningDataModule
from drivelaw.lit.baselines import BaselinePlanner
from drivelaw.lit.planner import ChainedPlanner
from drivelaw.models.ego_prior import EgoPrior, KinematicPrior, kinematic_plan
from drivelaw.models.planning_policy import euler_plan, load_planning_policy

from helpers import write_clip_shards


def ego(velocity, accel, command=1) -> torch.Tensor:
    onehot = torch.zeros(4)
    onehot[command] = 1.0
    return torch.cat([torch.tensor([*velocity, *accel], dtype=torch.float32), onehot])[None]


def test_kinematic_plan_keeps_the_velocity_and_brakes_to_a_standstill():
    cruise = kinematic_plan(ego((8.0, 0.0), (1.5, 0.0)), horizon=8, dt=0.5)[0]  # speeding up is not extrapolated
    torch.testing.assert_close(cruise[:, 0], 8.0 * 0.5 * torch.arange(1, 9.0))
    assert torch.all(cruise[:, 1:] == 0)
    braking = kinematic_plan(ego((8.0, 0.0), (-4.0, 0.0)), horizon=8, dt=0.5)[0]  # stops after 2 s, 8 m on
    torch.testing.assert_close(braking[:, 0], torch.tensor([3.5, 6.0, 7.5, 8.0, 8.0, 8.0, 8.0, 8.0]))
    sideways = kinematic_plan(ego((0.0, 2.0), (0.0, 0.0)), horizon=2, dt=0.5)[0]
    torch.testing.assert_close(sideways[:, :2], torch.tensor([[0.0, 1.0], [0.0, 2.0]]))


def test_the_prior_standardizes_velocity_and_acceleration_only_and_must_be_fitted():
    prior = EgoPrior(hidden_dim=16)
    status = torch.cat([torch.randn(64, 4) * torch.tensor([5.0, 0.5, 1.0, 0.2]) + 3.0, torch.eye(4)[torch.randint(4, (64,))]], -1)
    with pytest.raises(RuntimeError, match="not fitted"):
        prior(status)
    standardized = prior.fit(status).standardize(status)
    torch.testing.assert_close(standardized[:, :4].mean(0), torch.zeros(4), atol=1e-5, rtol=0)
    torch.testing.assert_close(standardized[:, :4].std(0, correction=0), torch.ones(4), atol=1e-5, rtol=0)
    assert torch.equal(standardized[:, 4:], status[:, 4:])
    assert {"ego_mean", "ego_std", "fitted"} <= set(prior.state_dict())


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    return write_clip_shards(tmp_path_factory.mktemp("ego-prior"), shards=1, per_shard=4, num_frames=49, width=64, height=32)


def datamodule(clips, setup: bool = False) -> PlanningDataModule:
    dm = PlanningDataModule(width=64, height=32, train_shards=clips, val_shards=clips, batch_size=2, num_workers=0)
    if setup:
        dm.setup("fit")
    return dm


def first_batch(clips, split: str = "train") -> dict:
    return next(iter(getattr(datamodule(clips, setup=True), f"{split}_dataloader")()))


def fit(model, clips, tmp_path, steps=3) -> L.Trainer:
    trainer = L.Trainer(accelerator="cpu", max_steps=steps, limit_val_batches=0, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path)  # fmt: skip
    trainer.fit(model, datamodule=datamodule(clips))
    return trainer


def prior_planner(**kwargs) -> ChainedPlanner:
    return ChainedPlanner(preset="tiny", representation="pixels", video_mode="frozen", ego_prior=True, normalizer_batches=2,
                          action_noise_scale=0.0, **kwargs)  # fmt: skip


def test_the_planner_plans_the_prior_plus_what_its_flow_adds_and_trains_the_prior_on_its_own_loss(clips, tmp_path):
    model = prior_planner()
    fit(model, clips, tmp_path)
    assert bool(model.ego_prior.fitted) and bool(model.normalizer.fitted)
    batch = first_batch(clips)
    # the normalizer standardizes the flow's target: trajectories minus the prior's kinematic part
    residual = batch["trajectory"] - model.ego_prior.kinematic(batch["ego_status"])
    assert (model.normalizer.normalize(residual).abs() < 10).all()

    model.eval()
    features = model.compute_features(batch, keyed=True)
    with torch.no_grad():
        torch.nn.init.normal_(model.action_dit.final_layer.proj.weight, std=0.5)  # a flow that moves the plan
        flow_only = euler_plan(model.action_dit, model.normalizer, model.scene_features(features), batch["ego_status"], 5, 0.0)
        prior = model.ego_prior(batch["ego_status"])
    torch.testing.assert_close(model.plan(batch, features=features), flow_only + prior)

    # the flow's target is detached from the prior: the prior's gradient is that of its own L1 loss
    model.train().zero_grad()
    model.action_loss(batch, features, torch.Generator().manual_seed(0)).backward()
    together = [p.grad.clone() for p in model.ego_prior.parameters()]
    model.zero_grad()
    model.ego_prior.loss(batch).backward()
    for joint, alone in zip(together, (p.grad for p in model.ego_prior.parameters())):
        torch.testing.assert_close(joint, alone)


def test_a_checkpoint_with_an_ego_prior_plans_the_same_without_lightning(clips, tmp_path):
    model = prior_planner()
    trainer = fit(model, clips, tmp_path)
    trainer.save_checkpoint(tmp_path / "prior.ckpt")
    policy = load_planning_policy(tmp_path / "prior.ckpt")
    batch = first_batch(clips, "val")
    torch.testing.assert_close(policy.plan(batch), model.eval().plan(batch))
    assert torch.equal(policy.ego_prior.ego_std, model.ego_prior.ego_std)


def test_the_official_action_expert_takes_no_ego_prior():
    from drivelaw.errors import ConfigError

    with pytest.raises(ConfigError, match="ego_prior: false"):
        ChainedPlanner(preset="tiny", representation="pixels", video_mode="frozen", action_arch="official", ego_prior=True)


def kinematic_planner(**kwargs) -> ChainedPlanner:
    return ChainedPlanner(preset="tiny", representation="pixels", video_mode="frozen", kinematic_residual=True, normalizer_batches=2,
                          action_noise_scale=0.0, **kwargs)  # fmt: skip


def test_a_kinematic_residual_planner_plans_the_kinematic_plan_plus_its_flow_and_learns_nothing_else(clips, tmp_path):
    model = kinematic_planner()
    assert model.ego_prior is None and isinstance(model.plan_prior, KinematicPrior)
    assert not list(model.kinematic_prior.parameters()) and not model.kinematic_prior.state_dict()
    trainer = fit(model, clips, tmp_path)
    trainer.save_checkpoint(tmp_path / "kinematic.ckpt")  # plans the same without Lightning
    policy = load_planning_policy(tmp_path / "kinematic.ckpt")
    assert isinstance(policy.ego_prior, KinematicPrior)
    val = first_batch(clips, "val")
    torch.testing.assert_close(policy.plan(val), model.eval().plan(val))
    batch = first_batch(clips)
    kinematic = kinematic_plan(batch["ego_status"], 8, 0.5)
    torch.testing.assert_close(model.kinematic_prior(batch["ego_status"]), kinematic)
    # the normalizer was fitted on the flow's target, the residual: its mean is not the trajectories'
    plain = ChainedPlanner(preset="tiny", representation="pixels", video_mode="frozen", normalizer_batches=2)
    fit(plain, clips, tmp_path / "plain", steps=1)
    assert not torch.allclose(model.normalizer.mean, plain.normalizer.mean)

    model.eval()
    features = model.compute_features(batch, keyed=True)
    with torch.no_grad():
        torch.nn.init.normal_(model.action_dit.final_layer.proj.weight, std=0.5)  # a flow that moves the plan
        flow_only = euler_plan(model.action_dit, model.normalizer, model.scene_features(features), batch["ego_status"], 5, 0.0)
    torch.testing.assert_close(model.plan(batch, features=features), flow_only + kinematic)
    # the training target is the residual: the loss of a batch is that of a plain planner on trajectory - kinematic
    residual = {**batch, "trajectory": batch["trajectory"] - kinematic}
    model.kinematic_prior = None
    without = model.action_loss(residual, features, torch.Generator().manual_seed(0))
    model.kinematic_prior = KinematicPrior(8)
    torch.testing.assert_close(model.action_loss(batch, features, torch.Generator().manual_seed(0)), without)


def test_the_kinematic_residual_is_refused_beside_the_ego_prior_and_the_official_expert():
    from drivelaw.errors import ConfigError

    with pytest.raises(ConfigError, match="kinematic_residual: false"):
        kinematic_planner(ego_prior=True)
    with pytest.raises(ConfigError, match="kinematic_residual: false"):
        ChainedPlanner(preset="tiny", representation="pixels", video_mode="frozen", action_arch="official", kinematic_residual=True)


def test_the_ego_prior_baseline_fits_its_moments_at_fit_start_and_learns(clips, tmp_path):
    model = BaselinePlanner(kind="ego_prior", hidden_dim=32, normalizer_batches=2)
    batch = first_batch(clips)
    model.model.fit(batch["ego_status"])
    before = model.model.loss(batch).item()
    model = BaselinePlanner(kind="ego_prior", hidden_dim=32, normalizer_batches=2)
    fit(model, clips, tmp_path, steps=30)
    assert bool(model.model.fitted)
    assert model.model.loss(batch).item() < before
    assert model.plan(batch).shape == (2, 8, 3)
