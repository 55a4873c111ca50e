"""Must hold: a short stage-3 run on synthetic shards plans better than constant velocity:
L2 at 3 s on held-out synthetic scenes is below the baseline's (numbers printed; `-m slow -s`).

The planner is scored on its deterministic plan (``action_noise_scale: 0``): a single sample of the
learned distribution carries the distribution's spread into L2 (on the world with events, 300
steps: 2.44 m sampled against 1.70 m deterministic, constant velocity 2.42 m)."""

import lightning as L
import pytest
import torch

from drivelaw.data import PlanningDataModule, SyntheticData
from drivelaw.lit.baselines import BaselinePlanner
from drivelaw.lit.planner import ChainedPlanner


def l2_3s(planner, loader) -> float:
    errors = []
    for batch in loader:
        plan = planner.plan(batch)
        errors.append((plan[:, 5, :2] - batch["trajectory"][:, 5, :2]).norm(dim=-1))
    return torch.cat(errors).mean().item()


@pytest.mark.slow
def test_tiny_planner_beats_constant_velocity_on_held_out_scenes(tmp_path):
    torch.manual_seed(0)
    data = PlanningDataModule(
        width=64, height=32, source="synthetic", cache_dir=str(tmp_path), batch_size=16, num_workers=2,
        synthetic=SyntheticData(train_scenes=96, val_scenes=24, frames=49, width=64, height=32, scenes_per_shard=8),
    )
    model = ChainedPlanner(
        preset="tiny", video_mode="frozen", normalizer_batches=4, sampling_steps=10, action_noise_scale=0.0,
        optimizer=lambda p: torch.optim.AdamW(p, lr=1e-3, weight_decay=1e-5),
    )
    trainer = L.Trainer(max_steps=300, accelerator="cpu", logger=False, enable_checkpointing=False,
                        limit_val_batches=0, enable_progress_bar=False)
    trainer.fit(model, datamodule=data)
    data.setup("validate")
    model.eval()
    planner_l2 = l2_3s(model, data.val_dataloader())
    baseline_l2 = l2_3s(BaselinePlanner(kind="constant_velocity"), data.val_dataloader())
    print(f"\nheld-out synthetic L2 at 3 s: planner {planner_l2:.3f} m, constant velocity {baseline_l2:.3f} m")
    assert planner_l2 < baseline_l2
