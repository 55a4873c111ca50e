"""``SkipReport``: what each epoch's data loading skipped, summed over all workers and ranks.

At the end of every train and validation epoch it sums the :class:`~drivelaw.data.skips.SkipLedger`
of the data module's stream for that split over the ranks, logs ``data/skipped/<reason>`` and
``data/skipped_fraction`` (train and val apart), prints a one-line summary with the worst shards
when anything was skipped, appends the epoch's record to ``<log dir>/skipped.json``, and stops the
run when the fraction over all ranks is past the stream's ``max_skip_fraction`` (each rank only
ever sees its own share of the shards).
"""

from __future__ import annotations

import json
from pathlib import Path

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_info

from drivelaw.data.skips import too_many_bad_samples


class SkipReport(L.Callback):
    def __init__(self, filename: str = "skipped.json", worst_shards: int = 3) -> None:
        """
        Args:
            filename: The ledger file, under the trainer's log directory.
            worst_shards: How many of the worst shards the console line names.
        """
        self.filename = filename
        self.worst_shards = worst_shards
        self.records: list[dict] = []

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self._report(trainer, "train")

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        if not trainer.sanity_checking:
            self._report(trainer, "val")

    def _report(self, trainer, split: str) -> None:
        stream = getattr(trainer.datamodule, "datasets", {}).get(split) if trainer.datamodule is not None else None
        if stream is None or not hasattr(stream, "skips"):
            return
        ledger = stream.skips.ledger
        counts = torch.as_tensor(ledger.snapshot())
        if trainer.world_size > 1:
            counts = trainer.strategy.reduce(counts.to(trainer.strategy.root_device), reduce_op="sum").cpu()
        summary = ledger.unpack(np.asarray(counts, dtype=np.int64))
        fraction = summary["skipped"] / max(summary["seen"], 1)
        record = {"split": split, "epoch": trainer.current_epoch, "step": trainer.global_step, "fraction": fraction, **summary}
        folder = Path(trainer.log_dir or trainer.default_root_dir)  # on every rank: log_dir is a broadcast
        if trainer.is_global_zero:
            self._write(folder, record)
            if trainer.logger is not None:
                metrics = {f"data/skipped/{split}/{kind}": float(count) for kind, count in summary["reasons"].items()}
                metrics[f"data/skipped_fraction/{split}"] = fraction
                trainer.logger.log_metrics(metrics, step=trainer.global_step)
            if summary["skipped"]:
                worst = sorted(summary["per_shard"].items(), key=lambda item: -item[1])[: self.worst_shards]
                rank_zero_info(
                    f"data: {split} epoch {trainer.current_epoch} skipped {summary['skipped']} of {summary['seen']} samples "
                    f"({fraction:.1%}); by reason: {summary['reasons']}; worst shards: "
                    + ", ".join(f"{Path(shard).name} ({count})" for shard, count in worst)
                )
        error = too_many_bad_samples(summary, stream.max_skip_fraction, where=" on all ranks")
        if error is not None:
            raise error

    def _write(self, folder: Path, record: dict) -> None:
        self.records.append(record)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / self.filename).write_text(json.dumps(self.records, indent=1))
