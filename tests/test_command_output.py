"""What the commands print: each log record once (Lightning's through its own handler, drivelaw's
through the root), and no library warning that drivelaw's own calls can avoid."""

import contextlib
import logging
import subprocess
import sys

import torch

from drivelaw.models.build import build_vae
from drivelaw.models.presets import video_preset


def test_a_lightning_record_prints_once_and_a_drivelaw_record_in_the_root_format():
    # As `drivelaw` runs: logging configured first, Lightning imported after it.
    code = (
        "import logging\n"
        "from drivelaw.commands.logging_setup import configure_logging\n"
        "configure_logging()\n"
        "import lightning.pytorch\n"
        "logging.getLogger('lightning.pytorch.utilities.rank_zero').info('GPU available: False')\n"
        "logging.getLogger('drivelaw.lit.vae_cache').warning('vae: synthetic: cached')\n"
        "from lightning.pytorch.utilities import rank_zero_info\n"
        "rank_zero_info('\N{ELECTRIC LIGHT BULB} Tip: For seamless cloud logging, try installing litlogger')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert result.stderr.count("GPU available: False") == 1, result.stderr
    assert "WARNING drivelaw.lit.vae_cache: vae: synthetic: cached" in result.stderr
    assert "litlogger" not in result.stderr  # Lightning's advertisement at every trainer's start


@contextlib.contextmanager
def diffusers_records():
    """The records diffusers logs meanwhile (its loggers print through its own handler and do not
    propagate, so caplog never sees them)."""
    records: list[logging.LogRecord] = []
    listener = logging.Handler()
    listener.emit = records.append
    logging.getLogger("diffusers").addHandler(listener)
    try:
        yield records
    finally:
        logging.getLogger("diffusers").removeHandler(listener)


def test_a_vae_folder_loads_without_diffusers_asking_for_accelerate(tmp_path):
    """Without accelerate (a CPU install) diffusers warns at every load unless told not to use it."""
    build_vae(video_preset("tiny")).vae.save_pretrained(tmp_path / "vae")
    with diffusers_records() as records:
        loaded = build_vae(video_preset("tiny"), vae=str(tmp_path / "vae"))
    assert loaded.vae.config.latent_channels == video_preset("tiny").vae["latent_channels"]
    assert not [record for record in records if "accelerate" in record.getMessage()]


def test_random_vae_weights_in_float32_are_not_cast_again():
    """diffusers warns at every ``to(dtype)`` of its models, a float32-to-float32 no-op included."""
    with diffusers_records() as records:
        vae = build_vae(video_preset("tiny"), dtype=torch.float32)
    assert next(vae.parameters()).dtype == torch.float32
    assert not records, [record.getMessage() for record in records]


def test_the_run_folder_exists_before_the_logger_that_writes_there_is_built(tmp_path):
    """W&B warns "git root ... does not exist" when its folder is not there yet at ``wandb.init``."""
    from drivelaw.commands.lightning import DriveLawCLI

    root = tmp_path / "not" / "there"
    cli = DriveLawCLI(
        args=["--model", "lightning.pytorch.demos.boring_classes.BoringModel",
              "--data", "lightning.pytorch.demos.boring_classes.BoringDataModule",
              f"--trainer.default_root_dir={root}", "--trainer.logger=lightning.pytorch.loggers.CSVLogger",
              "--trainer.logger.init_args.save_dir=."],
        run=False,
    )  # fmt: skip
    assert root.is_dir() and cli.trainer.logger.save_dir == str(root)
