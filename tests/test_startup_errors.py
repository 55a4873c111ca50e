"""Mistakes a new user makes on the command line or in a YAML stop at once in one line that names
the key and the fix, not with the whole usage and jsonargparse's union report, nor a traceback."""

from pathlib import Path

import pytest
import torch

from drivelaw.commands import lightning as lightning_command
from drivelaw.commands.lightning import DriveLawCLI  # noqa: F401  (Lightning's log handler binds to the session's stderr)
from drivelaw.commands.main import main
from drivelaw.data.skips import TooManyBadSamples

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TINY_STAGE2 = ["--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml")]


def one_line_error(capsys, argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "usage:" not in err, err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1 and lines[0].startswith(f"drivelaw {argv[0]}: error: "), err
    return lines[0]


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--model.init_args.sampling_stepz=3"],
         "model.init_args.sampling_stepz is not an option of VideoWorldModel; did you mean sampling_steps"),
        (["--data.init_args.batch_sise=3"],  # an option of the DataModule's base class
         "data.init_args.batch_sise is not an option of VideoClipDataModule; did you mean batch_size"),
        (["--model.init_args.preset=tinyy"], "model.init_args.preset: Expected a typing.Literal['tiny', 'paper', 'paper-0.9.5']. Got value: tinyy"),
        (["--trainer.max_stepz=3"], "unrecognized arguments: --trainer.max_stepz=3; did you mean --trainer.max_steps"),
        (["--model=drivelaw.lit.video.VideoWorldModle"], "did you mean VideoWorldModel?"),
    ],
)  # fmt: skip
def test_a_misspelled_key_or_value_is_one_line_naming_it_and_the_fix(capsys, extra, expected):
    assert expected in one_line_error(capsys, ["fit", *TINY_STAGE2, *extra])


def test_a_misspelled_key_in_a_stacked_yaml_is_named_too(tmp_path, capsys):
    overlay = tmp_path / "mine.yaml"
    overlay.write_text("trainr:\n  max_steps: 3\n")
    err = one_line_error(capsys, ["fit", *TINY_STAGE2, "--config", str(overlay)])
    assert "trainr.max_steps is not an option of drivelaw fit; did you mean trainer.max_steps" in err


def test_a_tool_command_reports_a_config_error_in_one_line(tmp_path, capsys):
    # preprocess builds the stage's CLI itself: a stage 2 without a stage-1 checkpoint stops there.
    err = one_line_error(capsys, ["preprocess", "--config", str(CONFIGS / "stage2.yaml"), "--out", str(tmp_path / "latents"),
                                  "--split", "train", f"--trainer.default_root_dir={tmp_path}"])
    assert "model.init_args.init_checkpoint: auto found no stage1 checkpoint" in err


def test_trainer_settings_lightning_refuses_are_one_line_too(tmp_path, capsys):
    # Stage 0 optimizes by hand (the GAN's two optimizers): Lightning refuses to accumulate for it.
    # On the preset's random VAE: run alone, `vae: synthetic` would train the tiny one first.
    argv = ["fit", "--config", str(CONFIGS / "stage0_vae.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
            "--trainer.accumulate_grad_batches=2", "--trainer.logger=false", f"--trainer.default_root_dir={tmp_path}",
            f"--data.init_args.cache_dir={tmp_path / 'cache'}", "--data.init_args.synthetic.train_scenes=2",
            "--data.init_args.synthetic.val_scenes=1", "--data.init_args.num_workers=0",
            "--model.init_args.vae=null"]  # fmt: skip
    assert "accumulate_grad_batches=2" in one_line_error(capsys, argv)


def test_import_official_names_its_own_option_for_a_missing_video_folder(tmp_path, capsys):
    assert main(["import-official", "--video", str(tmp_path / "nope"), "--act", str(tmp_path), "--out", str(tmp_path / "o.ckpt")]) == 2
    err = capsys.readouterr().err
    assert f"pretrained folder '{tmp_path / 'nope'}' does not exist; point `--video` at" in err and "null" not in err


def test_logger_off_leaves_the_stage_configs_learning_rate_monitor_out(tmp_path):
    import lightning as L
    from lightning.pytorch.callbacks import LearningRateMonitor
    from lightning.pytorch.demos.boring_classes import BoringModel

    from drivelaw.commands.lightning import drop_monitors_without_a_logger

    trainer = L.Trainer(logger=False, callbacks=[LearningRateMonitor()], max_steps=1, accelerator="cpu",
                        default_root_dir=tmp_path, enable_progress_bar=False, enable_model_summary=False)  # fmt: skip
    drop_monitors_without_a_logger(trainer)
    trainer.fit(BoringModel())  # Lightning refuses a LearningRateMonitor without a logger at the fit's start
    assert trainer.global_step == 1


def test_a_checkpoint_of_another_stage_given_to_test_names_both_stages(tmp_path, capsys):
    import torch

    checkpoint = tmp_path / "stage2.ckpt"  # what a stage-2 fit saves, as far as the CLI reads it
    torch.save({"hyper_parameters": {"_class_path": "drivelaw.lit.video.VideoWorldModel", "preset": "tiny"}, "state_dict": {}}, checkpoint)
    err = one_line_error(capsys, ["test", "--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
                                  f"--ckpt_path={checkpoint}", f"--trainer.default_root_dir={tmp_path}"])
    assert f"--ckpt_path {checkpoint} is a stage-1/2 video model checkpoint (VideoWorldModel)" in err
    assert "the config's model is a stage-3 planner (ChainedPlanner)" in err and "video_checkpoint=" in err


class RaisingDataset(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 1

    def __getitem__(self, index: int):
        raise TooManyBadSamples(BAD_DATA)


BAD_DATA = "7 of 20 samples were bad (35.0% > max_skip_fraction=0.1); worst shard: train-x-000001.tar (7 bad)."


@pytest.mark.parametrize("workers", [0, 1])
def test_a_run_stopped_by_bad_data_says_why_in_one_line(monkeypatch, capsys, workers):
    # Raised in the training process (SkipReport) or in a DataLoader worker, whose re-raise carries the
    # worker's whole traceback as its message: either way one line with the ledger's own message, exit 1.
    def fit_on_bad_data(args):
        next(iter(torch.utils.data.DataLoader(RaisingDataset(), num_workers=workers)))

    monkeypatch.setattr(lightning_command, "DriveLawCLI", fit_on_bad_data)
    assert main(["fit", *TINY_STAGE2]) == 1
    err = capsys.readouterr().err
    assert err.strip() == f"drivelaw fit: stopped: {BAD_DATA}", err
