"""Failures in a long run: a non-finite training loss skips its optimizer step, is counted, and too
many in a row stop the run; an out-of-memory error names the batch and the knobs."""

import lightning as L
import pytest
import torch

from drivelaw.callbacks import OOMReport
from drivelaw.errors import ConfigError
from drivelaw.lit.baselines import BaselinePlanner
from drivelaw.lit.nonfinite import NonFiniteLossError


def planning_batches(bad: set[int], count: int = 6) -> list[dict]:
    generator = torch.Generator().manual_seed(0)
    batches = []
    for index in range(count):
        ego = torch.randn(4, 8, generator=generator)
        if index in bad:
            ego[0, 0] = float("nan")
        batches.append({"key": [f"clip{index}-{j}" for j in range(4)], "ego_status": ego,
                        "trajectory": torch.randn(4, 8, 3, generator=generator)})  # fmt: skip
    return batches


class WeightsAround(L.Callback):
    """The MLP's weights before and after each batch."""

    def __init__(self):
        self.before, self.after = {}, {}

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        self.before[batch_idx] = torch.cat([p.detach().flatten() for p in module.parameters()])

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        self.after[batch_idx] = torch.cat([p.detach().flatten() for p in module.parameters()])


def fit(model: BaselinePlanner, batches: list[dict], *callbacks) -> L.Trainer:
    trainer = L.Trainer(max_epochs=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, callbacks=list(callbacks))  # fmt: skip
    trainer.fit(model, train_dataloaders=torch.utils.data.DataLoader(batches, batch_size=None))
    return trainer


def test_a_nan_batch_is_skipped_and_counted_and_the_weights_stay_finite():
    model, weights = BaselinePlanner(hidden_dim=16), WeightsAround()
    fit(model, planning_batches(bad={2}), weights)
    assert model._nonfinite_total == 1
    assert torch.equal(weights.before[2], weights.after[2])  # no update from the NaN batch
    assert not torch.equal(weights.before[3], weights.after[3])  # the next one trains again
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_too_many_in_a_row_stop_the_run_naming_the_step_and_the_keys():
    model = BaselinePlanner(hidden_dim=16, max_nonfinite_steps=2)
    with pytest.raises(NonFiniteLossError, match=r"2 non-finite losses in a row .* step 2, batch keys \['clip2-0'"):
        fit(model, planning_batches(bad={1, 2}))


def test_the_limit_must_be_positive():
    with pytest.raises(ConfigError, match="max_nonfinite_steps=0"):
        BaselinePlanner(max_nonfinite_steps=0)


class RunsOutOfMemory(BaselinePlanner):
    def training_step(self, batch, batch_idx):
        if batch_idx == 1:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")
        return super().training_step(batch, batch_idx)


def test_an_out_of_memory_error_names_the_batch_and_the_knobs(caplog):
    with caplog.at_level("ERROR", logger="drivelaw"), pytest.raises(torch.OutOfMemoryError):
        fit(RunsOutOfMemory(hidden_dim=16), planning_batches(bad=set()), OOMReport())
    message = caplog.text
    assert "out of memory on rank 0 at training step 1" in message
    assert "clip1-0" in message and "ego_status (4, 8) float32" in message
    assert "batch_size" in message and "gradient_checkpointing" in message


def test_a_save_that_dies_midway_leaves_the_previous_checkpoint_whole(tmp_path, monkeypatch):
    import lightning.fabric.plugins.io.torch_io as torch_io

    from drivelaw.lit.checkpoint_io import AtomicCheckpointIO

    target = tmp_path / "last.ckpt"
    io = AtomicCheckpointIO()
    io.save_checkpoint({"step": 1}, target)

    def killed_midway(checkpoint, path):
        with open(path, "wb") as handle:
            handle.write(b"half a checkpoint")
        raise KeyboardInterrupt  # what a kill during torch.save looks like to the writer

    monkeypatch.setattr(torch_io, "_atomic_save", killed_midway)
    with pytest.raises(KeyboardInterrupt):
        io.save_checkpoint({"step": 2}, target)
    assert torch.load(target, weights_only=True) == {"step": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]  # no partial file left behind


def sharded_folder(path, content: str):
    path.mkdir(parents=True)
    (path / ".metadata").write_text(content)  # what makes a folder a sharded checkpoint
    return path


def test_a_sharded_checkpoint_replaced_midway_is_put_back_whole(tmp_path, monkeypatch):
    from pathlib import Path

    from drivelaw.checkpoint_files import recover_replaced_folders, replace_folder
    from drivelaw.commands.lightning import newest_checkpoint

    target = sharded_folder(tmp_path / "ckpts" / "last.ckpt", "old")
    replace_folder(sharded_folder(tmp_path / "ckpts" / ".last.ckpt.partial", "new"), target)
    assert (target / ".metadata").read_text() == "new" and sorted(p.name for p in target.parent.iterdir()) == ["last.ckpt"]

    # A kill between moving the old folder aside and renaming the new one into place:
    real_rename = Path.rename

    def killed_on_second_rename(self, destination):
        if self.name.endswith(".partial"):
            raise KeyboardInterrupt("killed")
        return real_rename(self, destination)

    monkeypatch.setattr(Path, "rename", killed_on_second_rename)
    with pytest.raises(KeyboardInterrupt):
        replace_folder(sharded_folder(tmp_path / "ckpts" / ".last.ckpt.partial", "newer"), target)
    monkeypatch.undo()
    assert not target.exists()
    assert newest_checkpoint(tmp_path) == target  # --ckpt_path last puts the old one back and finds it
    assert (target / ".metadata").read_text() == "new" and recover_replaced_folders(tmp_path) == []


def test_the_count_of_skipped_steps_survives_a_checkpoint(tmp_path):
    model = BaselinePlanner(hidden_dim=16)
    trainer = fit(model, planning_batches(bad={2}))
    trainer.save_checkpoint(tmp_path / "last.ckpt")
    assert BaselinePlanner.load_from_checkpoint(tmp_path / "last.ckpt")._nonfinite_total == 1
