"""``SkipReport``: what each epoch's data loading skipped, summed over all workers and ranks.

At the end of every train and validation epoch it sums the :class:`~drivelaw.data.skips.SkipLedger`
of the data module's stream for that split over the ranks, logs ``data/skipped/<reason>`` and
``data/skipped_fraction`` (train and val apart), prints a one-line summary with the worst shards
when anything was skipped, appends the epoch's record to ``<log dir>/skipped.json`` (its records
live in the checkpoint, so a resumed run keeps the earlier epochs'), and stops the run when the
fraction over all ranks is past the stream's ``max_skip_fraction`` (each rank only ever sees its
own share of the shards).

On several ranks it is the only judge: the streams' own checks then only warn, because a rank that
stopped alone would leave the others waiting in their next collective. Besides the epochs' ends it
judges the train split every ``check_every_n_batches`` batches, all ranks at the same batch.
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
    def __init__(self, filename: str = "skipped.json", worst_shards: int = 3, check_every_n_batches: int = 100) -> None:
        """
        Args:
            filename: The ledger file, under the trainer's log directory.
            worst_shards: How many of the worst shards the console line names.
            check_every_n_batches: On several ranks, how often the train split's fraction over all
                ranks is judged within an epoch (one all-reduce of two numbers).
        """
        if check_every_n_batches < 1:
            raise ValueError(f"check_every_n_batches={check_every_n_batches}; it must be >= 1")
        self.filename = filename
        self.worst_shards = worst_shards
        self.check_every_n_batches = check_every_n_batches
        self.records: list[dict] = []

    def setup(self, trainer, pl_module, stage: str) -> None:
        # Before the DataLoader workers start (they copy the streams): on several ranks this
        # callback decides, so the streams only warn.
        for split in ("train", "val"):
            stream = self._stream(trainer, split)
            if stream is not None:
                stream.skips.collective = trainer.world_size > 1

    def state_dict(self) -> dict:
        return {"records": list(self.records)}

    def load_state_dict(self, state_dict: dict) -> None:
        self.records = list(state_dict.get("records", []))

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        if trainer.world_size == 1 or (batch_idx + 1) % self.check_every_n_batches:
            return  # one rank: the stream judges itself as it reads
        stream = self._stream(trainer, "train")
        if stream is None:
            return
        counts = torch.as_tensor(stream.skips.ledger.snapshot()[:2])  # seen, skipped
        seen, skipped = trainer.strategy.reduce(counts.to(trainer.strategy.root_device), reduce_op="sum").tolist()
        if skipped / max(seen, 1) > stream.max_skip_fraction:
            self._report(trainer, "train")  # every rank takes this branch: the full counts, then the error

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self._report(trainer, "train")

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        if not trainer.sanity_checking:
            self._report(trainer, "val")

    @staticmethod
    def _stream(trainer, split: str):
        """The data module's stream of ``split`` when it counts skips, else None."""
        stream = getattr(trainer.datamodule, "datasets", {}).get(split) if trainer.datamodule is not None else None
        return stream if stream is not None and hasattr(stream, "skips") else None

    def _report(self, trainer, split: str) -> None:
        stream = self._stream(trainer, split)
        if stream is None:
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
