"""``AtomicCheckpointIO``: a checkpoint file is either the old one or the whole new one.

Lightning's ``TorchCheckpointIO`` writes ``last.ckpt`` in place, so a job killed while saving
(preemption, a time limit, an OOM kill of the host) leaves a truncated file that the resumed run
cannot read, and the previous good checkpoint is gone. This plugin writes to a hidden
``.<name>.<pid>.partial`` beside the target, fsyncs it and renames it over the target
(``os.replace``, atomic on POSIX). Remote paths (``s3://``, ...) go to Lightning's writer as before.
Sharded FSDP2 checkpoints are written by ``torch.distributed.checkpoint``, not by this plugin.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO


class AtomicCheckpointIO(TorchCheckpointIO):
    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if "://" in str(path):
            return super().save_checkpoint(checkpoint, path, storage_options)
        path = Path(path)
        partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
        try:
            super().save_checkpoint(checkpoint, partial, storage_options)
            with open(partial, "rb") as handle:
                os.fsync(handle.fileno())
            os.replace(partial, path)
        finally:
            partial.unlink(missing_ok=True)
