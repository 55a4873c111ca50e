"""Must hold: on the tiny preset the training loss after 200 steps is clearly below its
first-10-step mean (the numbers are printed; run with `-m slow -s`)."""

import lightning as L
import pytest
import torch

from drivelaw.data import SyntheticData, VideoClipDataModule
from drivelaw.lit.video import VideoWorldModel


class LossRecorder(L.Callback):
    def __init__(self):
        self.losses = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.losses.append(float(outputs["loss"]))


@pytest.mark.slow
def test_tiny_stage2_learns_in_200_steps(tmp_path):
    torch.manual_seed(0)
    data = VideoClipDataModule(
        num_frames=17, width=64, height=32, history_frames=9, source="synthetic", cache_dir=str(tmp_path),
        synthetic=SyntheticData(train_scenes=12, val_scenes=2, frames=33, width=64, height=32, scenes_per_shard=4),
        batch_size=2, num_workers=1,
    )
    model = VideoWorldModel(
        preset="tiny", history_frames=9, optimizer=lambda p: torch.optim.AdamW(p, lr=1e-3, weight_decay=0.05)
    )
    recorder = LossRecorder()
    trainer = L.Trainer(
        max_steps=200, accelerator="cpu", logger=False, enable_checkpointing=False, limit_val_batches=0,
        enable_progress_bar=False, callbacks=[recorder],
    )
    trainer.fit(model, datamodule=data)
    first = sum(recorder.losses[:10]) / 10
    last = sum(recorder.losses[-20:]) / 20
    print(f"\ntiny stage 2: first-10-step mean loss {first:.3f}, last-20-step mean {last:.3f} ({last / first:.2f}x)")
    assert len(recorder.losses) == 200
    assert last < 0.8 * first
