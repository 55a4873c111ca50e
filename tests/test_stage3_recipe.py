"""Stage 3's training recipe where the paper is silent (the released trainer's): logit-normal action
flow times, prompt dropout, the EMA of the trained weights, the warm-up; and a resumed run that
continues the schedule and the EMA exactly where the killed one was."""

import functools

import lightning as L
import pytest
import torch
from diffusers.training_utils import EMAModel

from drivelaw.diffusion.flow_times import draw_flow_times
from drivelaw.errors import ConfigError
from drivelaw.lit.lr_schedules import step_schedule
from drivelaw.lit.planner import ChainedPlanner
from drivelaw.lit.planner_ema import PlannerEMA
from drivelaw.models.planning_policy import averaged_planning_state

from helpers import tiny_planner, tiny_planning_batch


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    return tiny_planning_batch(tmp_path_factory.mktemp("recipe"))


planner = tiny_planner


# -- flow times -------------------------------------------------------------------------------


def test_logit_normal_flow_times_are_the_released_trainers_and_reach_the_action_dit(batch):
    times = draw_flow_times(200_000, "logit_normal", 0.586, 1.0, generator=torch.Generator().manual_seed(0))
    assert times.min() > 0 and times.max() < 1
    assert times.mean().item() == pytest.approx(0.619, abs=0.003)  # sigmoid(0.586 + N(0, 1)); uniform: 0.5
    assert torch.logit(times).std().item() == pytest.approx(1.0, abs=0.01)

    model = planner("frozen", action_time_sampling="logit_normal", action_time_logit_mean=0.586).train()
    seen = []
    model.action_dit.register_forward_pre_hook(lambda _module, args: seen.append(args[1]))
    features = [torch.randn(2, 16, dim) for dim in model.features.feature_dims]  # (B, N, C): the loss takes any
    model.action_loss(batch, features, torch.Generator().manual_seed(3))
    expected = torch.sigmoid(0.586 + torch.randn(2, generator=torch.Generator().manual_seed(3)))
    torch.testing.assert_close(seen[0], expected)
    with pytest.raises(ValueError, match="action_time_sampling='beta'"):
        planner("frozen", action_time_sampling="beta")
    with pytest.raises(ValueError, match="action_time_logit_std=0.0"):
        planner("frozen", action_time_sampling="logit_normal", action_time_logit_std=0.0)


# -- prompt dropout ---------------------------------------------------------------------------


def test_prompt_dropout_drops_whole_prompts_for_the_feature_pass_and_the_video_loss_alike(batch):
    model = planner("isolated", prompt_dropout=0.5, dropout_prompt="").train()
    wide = {"key": [f"k{i}" for i in range(40)], "prompt": ["turning left"] * 40}
    torch.manual_seed(0)
    dropped = model.drop_prompts(wide)
    kept_embeds, _ = model.features.text(["turning left"])
    empty_embeds, empty_mask = model.features.text([""])
    is_empty = torch.tensor([torch.equal(e, empty_embeds[0]) for e in dropped["prompt_embeds"]])
    is_kept = torch.tensor([torch.equal(e, kept_embeds[0]) for e in dropped["prompt_embeds"]])
    assert (is_empty ^ is_kept).all() and 8 < int(is_empty.sum()) < 32
    assert torch.equal(dropped["prompt_mask"][is_empty][0], empty_mask[0])

    # Both Video DiT passes of a training step (features, video loss) read the same prompts; latents
    # as planning-latent shards bring them (B, C, T, h, w), so that no VAE runs.
    latents = {"history_latents": torch.randn(2, 64, 4, 2, 4), "future_latents": torch.randn(2, 64, 8, 2, 4)}
    prompts = []
    model.features.dit.register_forward_pre_hook(lambda _module, args: prompts.append(args[2]))
    model.log = lambda *args, **kwargs: None
    model.training_step({**{k: batch[k] for k in ("key", "prompt", "trajectory", "ego_status")}, **latents}, 0)
    assert len(prompts) == 2 and torch.equal(prompts[0], prompts[1])
    assert model.eval().drop_prompts(batch) is batch or not model.training  # only training_step drops

    with pytest.raises(ConfigError, match=r"prompt_dropout=0.5 .*cached features.*prompt_dropout: 0"):
        model.train().drop_prompts({"key": ["a"], "features": [torch.zeros(1, 2, 3)]})
    with pytest.raises(ValueError, match="prompt_dropout=0.1 needs representation: video"):
        ChainedPlanner(preset="tiny", representation="pixels", video_mode="frozen", prompt_dropout=0.1)


# -- EMA ----------------------------------------------------------------------------------------


def test_the_ema_follows_diffusers_emamodel_with_the_released_warm_up():
    settings = {"decay": 0.999, "update_after_step": 2, "use_ema_warmup": True, "inv_gamma": 0.5, "power": 0.75}
    torch.manual_seed(0)
    live = torch.nn.Linear(4, 3)
    ema = PlannerEMA({"action_dit": live}, settings)
    reference = EMAModel(live.parameters(), **settings)
    for _ in range(8):
        with torch.no_grad():
            for p in live.parameters():
                p.add_(torch.randn_like(p))
        ema.update({"action_dit": live})
        reference.step(live.parameters())
    for ours, theirs in zip(ema.averaged.module.parameters(), reference.shadow_params):
        torch.testing.assert_close(ours, theirs)
    assert ema.updates == 8
    before, averaged = [p.clone() for p in live.parameters()], [p.clone() for p in ema.averaged.module.parameters()]
    ema.swap({"action_dit": live})
    assert all(torch.equal(p, q) for p, q in zip(live.parameters(), averaged)) and ema.in_use
    ema.swap({"action_dit": live})
    assert all(torch.equal(p, q) for p, q in zip(live.parameters(), before)) and not ema.in_use
    with pytest.raises(ConfigError, match=r"unknown keys \['decay_rate'\]"):
        PlannerEMA({"action_dit": live}, {"decay_rate": 0.9})
    with pytest.raises(ConfigError, match="ema.decay=1.0 must be in"):
        PlannerEMA({"action_dit": live}, {"decay": 1.0})


def test_an_ema_planner_evaluates_and_exports_its_averaged_weights(batch, tmp_path):
    model = planner("isolated", ema={"decay": 0.5})
    assert set(model.ema.averaged.module) == {"action_dit", "video_dit"}
    assert set(planner("frozen", ema={"decay": 0.5}).ema.averaged.module) == {"action_dit"}
    with torch.no_grad():  # the average now differs from the live weights
        for p in model.ema.averaged.module.parameters():
            p.add_(1.0)
    live = model.action_dit.final_layer.proj.weight.detach().clone()
    model.on_validation_model_eval = lambda: model.use_averaged_weights(True)  # as the hook does, without a trainer
    model.on_validation_model_eval()
    assert torch.equal(model.action_dit.final_layer.proj.weight, live + 1.0)
    checkpoint = {"state_dict": model.state_dict()}
    model.ema.swap_in_state_dict(checkpoint["state_dict"])  # what on_save_checkpoint does mid-evaluation
    assert torch.equal(checkpoint["state_dict"]["action_dit.final_layer.proj.weight"], live)
    model.on_validation_epoch_end()
    assert torch.equal(model.action_dit.final_layer.proj.weight, live)
    # Inference without Lightning plans with the average; old checkpoints without one still load.
    exported = averaged_planning_state(model.state_dict())
    assert not any(k.startswith("ema.") for k in exported)
    assert torch.equal(exported["action_dit.final_layer.proj.weight"], live + 1.0)
    old = {"state_dict": {k: v for k, v in model.state_dict().items() if not k.startswith("ema.")}}
    fresh = planner("isolated", ema={"decay": 0.5})
    fresh.on_load_checkpoint(old)
    fresh.load_state_dict(old["state_dict"])
    assert torch.equal(fresh.ema.averaged.module["action_dit"].final_layer.proj.weight, live) and fresh.ema.updates == 0
    plain = planner("isolated")
    plain.on_load_checkpoint(checkpoint)
    plain.load_state_dict(checkpoint["state_dict"])  # ema: null drops the average


# -- warm-up and resume -----------------------------------------------------------------------


def test_a_warm_up_longer_than_the_run_names_total_iters_and_the_fix():
    warmup = functools.partial(torch.optim.lr_scheduler.LinearLR, start_factor=1e-3, total_iters=1000)
    optimizer = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(2))], lr=3e-5)
    with pytest.raises(ConfigError, match=r"total_iters=1000 steps but trainer.max_steps=200.*total_iters=200"):
        step_schedule(optimizer, warmup, max_steps=200)
    assert step_schedule(optimizer, warmup, max_steps=44000)["lr_scheduler"]["interval"] == "step"


class RepeatedBatch(L.LightningDataModule):
    """The same batch ``steps`` times: a resumed run sees what the uninterrupted one saw."""

    def __init__(self, batch: dict, steps: int) -> None:
        super().__init__()
        self.batch, self.steps = batch, steps

    def train_dataloader(self):
        return torch.utils.data.DataLoader([self.batch] * self.steps, batch_size=None)


class Rates(L.Callback):
    """The learning rate of every step; with ``save_at``, a checkpoint saved there as ModelCheckpoint
    saves one (in a callback's ``on_train_batch_end``, before the module's): what a run killed
    after that step leaves."""

    def __init__(self, save_at: int | None = None, path=None) -> None:
        self.rates, self.save_at, self.path = [], save_at, path

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.rates.append(trainer.optimizers[0].param_groups[0]["lr"])

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.save_at:
            trainer.save_checkpoint(self.path)


def fit(batch, root, save_at=None, ckpt_path=None) -> tuple[ChainedPlanner, list[float]]:
    """3 steps of the frozen tiny planner from cached features (a feature-shard batch) with stage 3's
    warm-up, EMA and logit-normal times at tiny sizes, keyed noise: every step's draws depend on the step alone."""
    torch.manual_seed(0)
    model = planner(
        "frozen", ema={"decay": 0.9, "update_after_step": 1, "use_ema_warmup": True, "inv_gamma": 0.5, "power": 0.75},
        training_noise="keyed", action_time_sampling="logit_normal",
        optimizer=functools.partial(torch.optim.AdamW, lr=1e-3),
        lr_scheduler=functools.partial(torch.optim.lr_scheduler.LinearLR, start_factor=0.1, total_iters=2),
    )
    rates = Rates(save_at, root / "killed.ckpt")
    trainer = L.Trainer(
        max_steps=3, accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False,
        enable_checkpointing=False, default_root_dir=root, callbacks=[rates], limit_val_batches=0, num_sanity_val_steps=0,
    )
    trainer.fit(model, datamodule=RepeatedBatch(batch, 3), ckpt_path=ckpt_path)
    return model, rates.rates


def test_a_resumed_fit_continues_the_warm_up_and_the_ema_where_it_stopped(batch, tmp_path):
    generator = torch.Generator().manual_seed(1)  # features as a feature shard brings them: (B, N, C) per level
    features = [torch.randn(2, 8, dim, generator=generator) for dim in planner("frozen").features.feature_dims]
    cached = {"key": batch["key"], "features": features, "trajectory": batch["trajectory"], "ego_status": batch["ego_status"]}
    whole, whole_rates = fit(cached, tmp_path, save_at=1)
    resumed, resumed_rates = fit(cached, tmp_path, ckpt_path=tmp_path / "killed.ckpt")
    assert whole_rates == pytest.approx([1e-4, 5.5e-4, 1e-3])  # 0.1 -> 1 x lr over 2 steps, then held
    assert resumed_rates == pytest.approx(whole_rates[1:])
    assert resumed.ema.updates == whole.ema.updates == 3
    for ours, theirs in zip(resumed.state_dict().values(), whole.state_dict().values()):
        torch.testing.assert_close(ours, theirs)  # live and averaged weights, as if never stopped
    average = whole.ema.averaged.module["action_dit"].final_layer.proj.weight
    assert not torch.equal(average, whole.action_dit.final_layer.proj.weight)  # averaged, not a copy
