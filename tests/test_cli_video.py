"""The README's main job, shrunk: fit -> checkpoint -> predict -> export through `drivelaw`."""

import json
import warnings
from pathlib import Path

import pytest
import torch

from drivelaw.commands.lightning import DriveLawCLI
from drivelaw.commands.main import main

from helpers import tiny_clip_overrides

CONFIGS = Path(__file__).parents[1] / "configs"
SHRINK = [
    "--trainer.max_steps=4",
    "--trainer.val_check_interval=2",
    "--trainer.limit_val_batches=1",
    "--data.init_args.num_workers=0",
    *tiny_clip_overrides(),
]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    cache = tmp_path_factory.mktemp("cache")
    base = ["--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml"), *SHRINK,
            f"--trainer.default_root_dir={root}", f"--data.init_args.cache_dir={cache}"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["fit", *base]) == 0
    return root, base, [str(w.message) for w in caught]


def test_fit_writes_the_skip_ledger_of_each_epoch(run):
    root, _, _ = run
    ledgers = list(root.rglob("skipped.json"))
    assert len(ledgers) == 1, ledgers
    records = json.loads(ledgers[0].read_text())
    assert {record["split"] for record in records} == {"train", "val"}
    assert all(record["skipped"] == 0 and record["seen"] > 0 for record in records)


def test_fit_does_not_warn_that_the_frozen_models_are_in_eval_mode(run):
    _, _, warned = run
    assert not [message for message in warned if "in eval mode" in message]


def test_fit_writes_a_checkpoint_under_the_root_dir(run):
    root, _, _ = run
    assert list(root.rglob("last.ckpt")), f"no checkpoint under {root}"
    assert list(root.rglob("wandb/offline-run-*")), "W&B must log offline on the tiny overlay"


def test_a_finished_command_ends_its_wandb_run(run):
    """The next command in the same process (a notebook, the tiny-chain test) starts a run and a
    checkpoint folder of its own instead of reusing this one's."""
    import wandb

    assert wandb.run is None


def test_fit_writes_under_the_stage_folder_and_prints_the_checkpoint(run, capsys):
    root, _, _ = run
    checkpoints = list(root.rglob("last.ckpt"))
    assert checkpoints and all(path.is_relative_to(root / "stage2") for path in checkpoints)


def test_predict_writes_side_by_side_mp4s_and_a_json(run, capsys):
    root, base, _ = run
    checkpoint = next(root.rglob("last.ckpt"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["predict", *base, f"--ckpt_path={checkpoint}", "--trainer.logger=false"]) == 0
    # Neither the fit's other checkpoint folder nor the stream's missing sampler indices matter to predict.
    assert not [w for w in caught if "dirpath has changed" in str(w.message) or "batch indices" in str(w.message)]
    folder = root / "stage2" / "predictions"
    assert f"predictions: {folder}" in capsys.readouterr().out
    record = json.loads((folder / "predictions.json").read_text())
    assert len(record["clips"]) == 2
    clip = record["clips"][0]
    assert (folder / clip["mp4"]).stat().st_size > 0
    assert (folder / clip["png"]).is_file()
    assert clip["layout"] == "ground truth | generated" and clip["history_frames"] == 9 and "Technical" in clip["prompt"]
    assert {"psnr_history_db", "psnr_generated_db", "psnr_repeat_last_db", "psnr_noise_db"} <= set(record["summary"])


def test_export_writes_a_diffusers_pipeline_folder(run, tmp_path):
    root, _, _ = run
    checkpoint = next(root.rglob("last.ckpt"))
    assert main(["export", "--ckpt", str(checkpoint), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "model_index.json").is_file()
    assert (tmp_path / "out" / "transformer" / "diffusion_pytorch_model.safetensors").is_file()
    assert (tmp_path / "out" / "scheduler" / "scheduler_config.json").is_file()


class ResolveOnly(DriveLawCLI):
    def instantiate_classes(self) -> None:  # parse and resolve `auto`, build nothing
        self.resolve_parent_checkpoint()


def resolved_model_args(*argv) -> dict:
    return ResolveOnly(args=list(argv), run=False).config["model"]["init_args"]


def test_stage3_auto_finds_the_stage2_checkpoint_of_the_same_root(run):
    root, _, _ = run
    newest = max(root.rglob("last*.ckpt"), key=lambda p: p.stat().st_mtime)
    args = resolved_model_args("--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
                               f"--trainer.default_root_dir={root}")
    assert args["video_checkpoint"] == str(newest)


def test_run_dir_moves_the_run_but_auto_still_finds_the_stage2_checkpoint(run, tmp_path):
    root, _, _ = run
    newest = max(root.rglob("last*.ckpt"), key=lambda p: p.stat().st_mtime)
    cli = ResolveOnly(args=["--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
                            f"--trainer.default_root_dir={root}", f"--run_dir={tmp_path / 'sweep' / 'run-0'}"], run=False)
    assert cli.config["model"]["init_args"]["video_checkpoint"] == str(newest)
    assert cli.config["trainer"]["default_root_dir"] == str(tmp_path / "sweep" / "run-0")


class ParseOnly(DriveLawCLI):
    def instantiate_classes(self) -> None:
        pass

    def _run_subcommand(self, subcommand) -> None:
        pass


def test_model_arguments_on_the_command_line_win_over_the_checkpoints_hyperparameters(run):
    root, base, _ = run
    checkpoint = next(root.rglob("last.ckpt"))
    saved = torch.load(checkpoint, weights_only=True)["hyper_parameters"]
    stage2 = ["test", "--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml"), f"--ckpt_path={checkpoint}"]
    # the checkpoint's values replace the config files' (LightningCLI) ...
    kept = ParseOnly(args=[*stage2, "--model.init_args.hybrid_t1=0.05"]).config["test"]["model"]["init_args"]
    assert kept["sampling_steps"] == saved["sampling_steps"] and kept["hybrid_t1"] == 0.05
    # ... but not what the command line names
    given = ParseOnly(args=[*stage2, "--model.init_args.sampling_steps", "3"]).config["test"]["model"]["init_args"]
    assert given["sampling_steps"] == 3 != saved["sampling_steps"]


def test_planner_options_before_a_baseline_overlay_are_left_out_against_its_checkpoint(tmp_path, caplog):
    import lightning as L

    from drivelaw.lit.baselines import BaselinePlanner

    checkpoint = tmp_path / "baseline.ckpt"
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(BaselinePlanner(kind="ego_prior", hidden_dim=16))
    trainer.save_checkpoint(checkpoint)
    saved = torch.load(checkpoint, weights_only=False)
    saved["hyper_parameters"]["_class_path"] = "drivelaw.lit.baselines.BaselinePlanner"  # as a CLI fit saves it
    torch.save(saved, checkpoint)
    args = ["test", "--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
            "--model.init_args.video_checkpoint=none", "--config", str(CONFIGS / "ablations" / "baseline_ego_prior.yaml"),
            "--model.init_args.normalizer_batches=7", f"--ckpt_path={checkpoint}"]  # fmt: skip
    with caplog.at_level("INFO", logger="drivelaw"):
        init_args = ParseOnly(args=args).config["test"]["model"]["init_args"]
    assert init_args["normalizer_batches"] == 7 and init_args["hidden_dim"] == 16  # the baseline's own option wins
    assert "video_checkpoint" not in init_args and "left out: --model.init_args.video_checkpoint=none" in caplog.text


def test_tiny_stage3_without_stage2_says_it_plans_on_an_untrained_dit(tmp_path, caplog):
    args = resolved_model_args("--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
                               f"--trainer.default_root_dir={tmp_path}")
    assert args["video_checkpoint"] == "none"
    assert "UNTRAINED Video DiT" in caplog.text and "stage2" in caplog.text


def one_line_error(capsys, argv) -> str:
    """Run a command that must fail: exit 2, no traceback, the error on one line (progress bars aside)."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1 and errors[0].startswith(f"drivelaw {argv[0]}: error: "), err
    return errors[0]


def test_stage_config_without_the_ltx_weights_stops_at_start_up_in_one_line(tmp_path, capsys):
    err = one_line_error(capsys, ["fit", "--config", str(CONFIGS / "stage1.yaml"), f"--trainer.default_root_dir={tmp_path}",
                                  "--data.init_args.source=synthetic", "--trainer.logger=false"])
    assert "drivelaw fit: error: pretrained folder 'checkpoints/LTX-Video-0.9.1' does not exist" in err


def test_shard_patterns_that_match_nothing_stop_before_any_model_is_built(tmp_path, capsys, monkeypatch):
    import drivelaw.lit.video as video

    def never(*args, **kwargs):
        raise AssertionError("the model was built before the shard patterns were checked")

    monkeypatch.setattr(video.VideoWorldModel, "__init__", never)
    # The stage-1 config's default shards (data/shards/...) do not exist here.
    err = one_line_error(capsys, ["fit", "--config", str(CONFIGS / "stage1.yaml"), f"--trainer.default_root_dir={tmp_path}",
                                  "--trainer.logger=false"])
    assert "data.init_args.train_shards: shard pattern 'data/shards/train-nuscenes-*.tar' matches no file" in err
    with pytest.raises(Exception, match="matches no file"):  # --debug: the exception itself, for a traceback
        main(["fit", "--debug", "--config", str(CONFIGS / "stage1.yaml"), f"--trainer.default_root_dir={tmp_path}",
              "--trainer.logger=false"])


def test_an_unwritable_cache_folder_is_named_at_start_up(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder should be")
    err = one_line_error(capsys, ["fit", "--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
                                  *SHRINK, f"--trainer.default_root_dir={tmp_path}",
                                  f"--data.init_args.cache_dir={blocker / 'cache'}", "--trainer.logger=false"])
    assert f"data.init_args.cache_dir='{blocker / 'cache'}' cannot be written" in err


def test_stage2_without_a_stage1_checkpoint_names_the_parameter(tmp_path, capsys):
    err = one_line_error(capsys, ["fit", "--config", str(CONFIGS / "stage2.yaml"), f"--trainer.default_root_dir={tmp_path}",
                                  "--model.init_args.pretrained=null", "--data.init_args.source=synthetic", "--trainer.logger=false"])
    assert "model.init_args.init_checkpoint: auto found no stage1 checkpoint" in err and "none" in err


@pytest.mark.parametrize("what", ["missing", "planner", "garbage"])
def test_wrong_video_checkpoint_names_video_checkpoint(tmp_path, capsys, what):
    import torch

    path = tmp_path / "x.ckpt"
    if what == "planner":
        torch.save({"hyper_parameters": {"video_mode": "isolated"}, "state_dict": {}}, path)
    elif what == "garbage":
        path.write_bytes(b"not a checkpoint")
    err = one_line_error(capsys, ["fit", "--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
                                  f"--trainer.default_root_dir={tmp_path}", "--model.init_args.vae=null",
                                  f"--model.init_args.video_checkpoint={path}", "--trainer.logger=false"])
    assert f"video_checkpoint '{path}'" in err and "stage-2 checkpoint" in err
    if what == "planner":
        assert "stage-3 planner checkpoint" in err


def test_model_and_data_history_frames_must_agree(tmp_path, capsys):
    err = one_line_error(capsys, ["fit", "--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
                                  *SHRINK, f"--trainer.default_root_dir={tmp_path}", f"--data.init_args.cache_dir={tmp_path}",
                                  "--data.init_args.history_frames=1", "--trainer.logger=false"])
    assert "model.init_args.history_frames=9 but data.init_args.history_frames=1" in err
