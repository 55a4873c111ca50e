"""What the commands print: each log record once (Lightning's through its own handler, drivelaw's
through the root), and no library warning that drivelaw's own calls can avoid."""

import subprocess
import sys


def test_a_lightning_record_prints_once_and_a_drivelaw_record_in_the_root_format():
    # As `drivelaw` runs: logging configured first, Lightning imported after it.
    code = (
        "import logging\n"
        "from drivelaw.commands.logging_setup import configure_logging\n"
        "configure_logging()\n"
        "import lightning.pytorch\n"
        "logging.getLogger('lightning.pytorch.utilities.rank_zero').info('GPU available: False')\n"
        "logging.getLogger('drivelaw.lit.vae_cache').warning('vae: synthetic: cached')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert result.stderr.count("GPU available: False") == 1, result.stderr
    assert "WARNING drivelaw.lit.vae_cache: vae: synthetic: cached" in result.stderr


def test_a_vae_folder_loads_without_diffusers_asking_for_accelerate(tmp_path, capfd):
    """Without accelerate (a CPU install) diffusers warns at every load unless told not to use it."""
    from drivelaw.models.build import build_vae
    from drivelaw.models.presets import video_preset

    build_vae(video_preset("tiny")).vae.save_pretrained(tmp_path / "vae")
    capfd.readouterr()
    loaded = build_vae(video_preset("tiny"), vae=str(tmp_path / "vae"))
    assert loaded.vae.config.latent_channels == video_preset("tiny").vae["latent_channels"]
    assert "accelerate" not in capfd.readouterr().err
