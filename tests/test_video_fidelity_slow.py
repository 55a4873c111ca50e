"""Must hold: the README's main job (tiny stage 2, 200 steps) followed by the README's predict
command shows what it learned: with the trained `vae: synthetic`, the decoded conditioning frames
match the ground truth (PSNR >= 22 dB on held-out synthetic clips) and the generated frames beat
pure noise by a wide margin. The figures are printed (`-m slow -s`); the repeat-last-frame
reference is printed beside them (see the README for what 200 CPU steps can and cannot reach).
"""

import json
from pathlib import Path

import pytest

from drivelaw.commands.main import main

CONFIGS = Path(__file__).parents[1] / "configs"


@pytest.mark.slow
def test_readme_main_job_then_predict_shows_what_it_learned(tmp_path, capsys):
    base = ["--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
            f"--trainer.default_root_dir={tmp_path}", "--trainer.enable_progress_bar=false"]  # fmt: skip
    assert main(["fit", *base]) == 0
    printed = capsys.readouterr().out
    checkpoint = next(line.split(": ", 1)[1] for line in printed.splitlines() if line.startswith("checkpoint: "))
    assert Path(checkpoint).is_file() and Path(checkpoint).is_relative_to(tmp_path / "stage2")

    assert main(["predict", *base, f"--ckpt_path={checkpoint}", "--trainer.logger=false"]) == 0
    printed = capsys.readouterr().out
    folder = tmp_path / "stage2" / "predictions"
    assert f"predictions: {folder}" in printed
    summary = json.loads((folder / "predictions.json").read_text())["summary"]
    with capsys.disabled():
        print(f"\ntiny stage 2 after 200 steps, held-out synthetic clips, mean PSNR (dB): {summary}")
    assert summary["psnr_history_db"] >= 22.0  # the conditioning frames look like the ground truth
    assert summary["psnr_generated_db"] > summary["psnr_noise_db"] + 6.0
