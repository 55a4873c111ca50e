"""``BaselinePlanner``: the paper's table baselines, trained and evaluated like the planner.

- ``constant_velocity``: extrapolates the anchor velocity; nothing to train (the optimizer step is
  skipped, validation and test report its L2).
- ``constant_velocity_navsim``: NAVSIM v1.1's ``ConstantVelocityAgent``, straight ahead at the
  anchor speed with heading 0; nothing to train either.
- ``ego_status_mlp``: NAVSIM's Ego Status MLP, an MLP from velocity, acceleration and command to
  the 8 poses, trained with an L1 loss on the poses.
- ``ego_prior``: the planner's own ego pathway alone (``ChainedPlanner(ego_prior=True)``):
  :class:`~drivelaw.models.ego_prior.EgoPrior`, the same MLP on standardized velocity and
  acceleration correcting a kinematic plan. It is the baseline a planner with ``ego_prior`` has
  to beat to show that its features add anything.
"""

from __future__ import annotations

from typing import Literal

import lightning as L
import torch
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable

from drivelaw.data.padding import real_values
from drivelaw.distributed import parallelize_for_trainer
from drivelaw.lit.lr_schedules import step_schedule
from drivelaw.lit.nonfinite import NonFiniteLossGuard, check_max_nonfinite_steps
from drivelaw.lit.planner import first_training_examples, l2_at_horizons, scored_plan
from drivelaw.models.baselines import ConstantVelocity, ConstantVelocityNavsim, EgoStatusMLP
from drivelaw.models.ego_prior import EgoPrior

KINDS = ("constant_velocity", "constant_velocity_navsim", "ego_status_mlp", "ego_prior")
TRAINABLE = ("ego_status_mlp", "ego_prior")
"""The kinds with parameters; the others skip the optimizer step."""


class BaselinePlanner(NonFiniteLossGuard, L.LightningModule):
    def __init__(
        self,
        kind: Literal["constant_velocity", "constant_velocity_navsim", "ego_status_mlp", "ego_prior"] = "ego_status_mlp",
        hidden_dim: int = 512,
        dt: float = 0.5,
        horizon: int = 8,
        normalizer_batches: int = 50,
        optimizer: OptimizerCallable = torch.optim.AdamW,
        lr_scheduler: LRSchedulerCallable | None = None,
        max_nonfinite_steps: int = 10,
    ) -> None:
        """
        Args:
            kind: ``constant_velocity`` (velocity vector, heading of travel),
                ``constant_velocity_navsim`` (NAVSIM's agent: speed straight ahead, heading 0),
                ``ego_status_mlp`` or ``ego_prior`` (the planner's ego pathway alone).
            hidden_dim: Width of the Ego Status MLP.
            dt: Time between poses (s).
            horizon: Number of poses.
            normalizer_batches: Training batches whose ego status fits ``ego_prior``'s
                standardization (the planner's option of the same name, so the two fit alike).
            optimizer: Optimizer of the MLP.
            lr_scheduler: Optional scheduler, stepped every optimizer step (the planner's, so that
                the two train alike).
            max_nonfinite_steps: Non-finite training losses in a row that stop the run (each one
                skips its step; ``drivelaw.lit.nonfinite``).
        """
        super().__init__()
        self.save_hyperparameters(ignore=["optimizer", "lr_scheduler"])
        check_max_nonfinite_steps(max_nonfinite_steps)
        if kind == "constant_velocity":
            self.model = ConstantVelocity(dt=dt, horizon=horizon)
        elif kind == "constant_velocity_navsim":
            self.model = ConstantVelocityNavsim(dt=dt, horizon=horizon)
        elif kind == "ego_status_mlp":
            self.model = EgoStatusMLP(hidden_dim=hidden_dim, horizon=horizon)
        elif kind == "ego_prior":
            self.model = EgoPrior(horizon=horizon, dt=dt, hidden_dim=hidden_dim)
        else:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}; got {kind!r}")
        self.optimizer, self.lr_scheduler = optimizer, lr_scheduler

    def plan(self, batch: dict) -> torch.Tensor:
        """Trajectories ``(B, H, 3)`` in the anchor ego frame."""
        return self.model.plan(batch)

    def on_fit_start(self) -> None:
        if isinstance(self.model, EgoPrior) and not bool(self.model.fitted):
            self.model.fit(first_training_examples(self, self.hparams.normalizer_batches)["ego_status"]).to(self.device)

    def training_step(self, batch: dict, batch_idx: int):
        if self.hparams.kind not in TRAINABLE:
            # Nothing to learn. Automatic optimization with no optimizer still counts the step, so
            # `fit` ends at max_steps (under manual optimization the step count never moved).
            return None
        loss = self.finite_loss(self.model.loss(batch), batch)
        if loss is not None:
            self.log("train/loss", loss, prog_bar=True, batch_size=len(batch["key"]))
        return loss

    def _evaluate(self, batch: dict, prefix: str) -> dict:
        """L2 of the batch's real rows, logged (nothing for a batch of padding rows: drivelaw.data.padding)."""
        plan, truth = real_values(batch, scored_plan(self.plan(batch), batch["trajectory"]), batch["trajectory"])  # (R, F, 3)
        if not len(plan):
            return {}
        metrics = l2_at_horizons(plan, truth)
        self.log_dict({f"{prefix}/{k}": v for k, v in metrics.items()}, batch_size=len(plan), sync_dist=True)
        return metrics

    def validation_step(self, batch: dict, batch_idx: int) -> dict:
        return self._evaluate(batch, "val")

    def test_step(self, batch: dict, batch_idx: int) -> dict:
        """L2 metrics, the plan, and (ego MLP) the plan from zeroed ego status, for the reliance table."""
        plan = scored_plan(self.plan(batch), batch["trajectory"])  # (B, F, 3): the data's horizon
        out = {**self._evaluate(batch, "test"), "plan": plan}
        if self.hparams.kind in TRAINABLE:
            zeroed = self.plan({**batch, "ego_status": torch.zeros_like(batch["ego_status"])})
            out["variants"] = {"zero_ego_status": scored_plan(zeroed, batch["trajectory"])}
        return out

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        return {"key": batch["key"], "plan": self.plan(batch)}

    def configure_model(self) -> None:
        """Under :class:`~drivelaw.distributed.FSDP2Strategy`: the MLP is one FSDP unit."""
        if any(True for _ in self.model.parameters()):
            parallelize_for_trainer(self._trainer, [(self.model, [])])

    def configure_optimizers(self):
        parameters = list(self.model.parameters())
        if not parameters:
            return None
        return step_schedule(self.optimizer(parameters), self.lr_scheduler, self.trainer.max_steps)
