"""The progress bar counts a step-limited fit's steps (every stage config sets max_steps, max_epochs -1)."""

import lightning as L
import pytest
from lightning.pytorch.callbacks import RichProgressBar, TQDMProgressBar
from lightning.pytorch.demos.boring_classes import BoringDataModule, BoringModel

from drivelaw.callbacks.progress import (
    FILE_REFRESH_STEPS,
    StepRichProgressBar,
    StepTQDMProgressBar,
    step_progress_bar,
)
from drivelaw.commands.lightning import DriveLawCLI

BORING = ["--model", "lightning.pytorch.demos.boring_classes.BoringModel",
          "--data", "lightning.pytorch.demos.boring_classes.BoringDataModule", "--trainer.logger=false"]


class SeenOnTheBar(L.Callback):
    """What the bar shows after each training batch: its metrics and the training bar's description."""

    def __init__(self):
        self.steps, self.descriptions = [], []

    def on_train_batch_end(self, trainer, *args):
        bar = trainer.progress_bar_callback
        self.steps.append(bar.get_metrics(trainer, trainer.lightning_module).get("step"))
        if isinstance(bar, RichProgressBar):
            self.descriptions.append(bar.progress.tasks[bar.train_progress_bar_id].description.strip())
        else:
            self.descriptions.append(bar.train_progress_bar.desc.rstrip(": "))  # tqdm adds ": "


@pytest.mark.parametrize("bar_class", [StepRichProgressBar, StepTQDMProgressBar])
def test_a_step_limited_fit_shows_its_step_out_of_max_steps_and_no_negative_epoch_total(bar_class, tmp_path):
    seen = SeenOnTheBar()
    trainer = L.Trainer(max_steps=7, max_epochs=-1, limit_train_batches=3, limit_val_batches=0, logger=False,
                        enable_checkpointing=False, enable_model_summary=False, default_root_dir=tmp_path,
                        callbacks=[bar_class(), seen])
    trainer.fit(BoringModel(), datamodule=BoringDataModule())
    assert seen.steps == [f"{step}/7" for step in range(1, 8)]
    assert seen.descriptions[-1] == "Epoch 2"  # Lightning's rich bar wrote "Epoch 2/-2"


def test_an_epoch_limited_fit_keeps_lightnings_epoch_total(tmp_path):
    seen = SeenOnTheBar()
    trainer = L.Trainer(max_epochs=2, limit_train_batches=2, limit_val_batches=0, logger=False, enable_checkpointing=False,
                        enable_model_summary=False, default_root_dir=tmp_path, callbacks=[StepRichProgressBar(), seen])
    trainer.fit(BoringModel(), datamodule=BoringDataModule())
    assert seen.descriptions[-1] == "Epoch 1/1"
    assert seen.steps == [None] * 4  # no step limit, no step count


def test_the_cli_swaps_only_the_default_bar(tmp_path):
    root = [f"--trainer.default_root_dir={tmp_path}"]
    assert type(DriveLawCLI(args=[*BORING, *root], run=False).trainer.progress_bar_callback) is type(step_progress_bar())
    beside_other_callbacks = DriveLawCLI(args=[*BORING, *root, "--trainer.callbacks+=LearningRateMonitor"], run=False).trainer
    assert type(beside_other_callbacks.progress_bar_callback) is type(step_progress_bar())  # as the stage configs have them
    configured = DriveLawCLI(args=[*BORING, *root, "--trainer.callbacks+=TQDMProgressBar"], run=False).trainer
    assert type(configured.progress_bar_callback) is TQDMProgressBar
    assert DriveLawCLI(args=[*BORING, *root, "--trainer.enable_progress_bar=false"], run=False).trainer.progress_bar_callback is None


class Stream:
    def __init__(self, tty: bool) -> None:
        self.tty = tty

    def isatty(self) -> bool:
        return self.tty


def test_a_log_file_gets_the_tqdm_bar_which_writes_as_it_goes():
    bar = step_progress_bar(Stream(tty=False))  # rich, there, prints one line when the fit ends
    assert type(bar) is StepTQDMProgressBar and bar.refresh_rate == FILE_REFRESH_STEPS
    assert type(step_progress_bar(Stream(tty=True))) in (StepRichProgressBar, StepTQDMProgressBar)
