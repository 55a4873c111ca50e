"""A test callback (test_resume.py, test_distributed.py, the README main job of
test_tiny_chain_slow.py): the loss of every training step to a file (one line per step and rank),
optionally the ``val/`` metrics of every validation (synced over the ranks: rank 0's line) to
another, and optionally SIGKILL of its own process when step ``kill_at`` is about to start."""

import json
import os
import signal

import lightning as L


class StepLog(L.Callback):
    def __init__(self, path: str, kill_at: int | None = None, val_path: str | None = None) -> None:
        self.path, self.kill_at, self.val_path = path, kill_at, val_path

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if self.kill_at is not None and trainer.global_step == self.kill_at:
            os.kill(os.getpid(), signal.SIGKILL)  # no cleanup, no final checkpoint: a preempted node

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        loss = outputs["loss"] if isinstance(outputs, dict) else outputs
        with open(self.path, "a") as handle:
            handle.write(json.dumps({"step": trainer.global_step, "epoch": trainer.current_epoch, "keys": list(batch["key"]),
                                     "rank": trainer.global_rank, "loss": float(loss)}) + "\n")  # fmt: skip

    def on_validation_end(self, trainer, pl_module) -> None:
        if self.val_path is None or trainer.sanity_checking or trainer.global_rank != 0:
            return
        metrics = {name: float(value) for name, value in trainer.callback_metrics.items() if name.startswith("val/")}
        with open(self.val_path, "a") as handle:
            handle.write(json.dumps({"step": trainer.global_step, "metrics": metrics}) + "\n")
