"""The README's main job, shrunk: fit -> checkpoint -> predict -> export through `drivelaw`."""

import json
from pathlib import Path

import pytest

from drivelaw.cli import main

CONFIGS = Path(__file__).parents[1] / "configs"
SHRINK = [
    "--trainer.max_steps=4",
    "--trainer.val_check_interval=2",
    "--trainer.limit_val_batches=1",
    "--trainer.enable_progress_bar=false",
    "--data.init_args.num_workers=0",
    "--data.init_args.width=64",
    "--data.init_args.height=32",
    "--data.init_args.synthetic.train_scenes=4",
    "--data.init_args.synthetic.val_scenes=2",
    "--data.init_args.synthetic.frames=33",
    "--data.init_args.synthetic.width=64",
    "--data.init_args.synthetic.height=32",
    "--data.init_args.synthetic.scenes_per_shard=2",
    "--model.init_args.sampling_steps=2",
]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    cache = tmp_path_factory.mktemp("cache")
    base = ["--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml"), *SHRINK,
            f"--trainer.default_root_dir={root}", f"--data.init_args.cache_dir={cache}"]
    assert main(["fit", *base]) == 0
    return root, base


def test_fit_writes_a_checkpoint_under_the_root_dir(run):
    root, _ = run
    assert list(root.rglob("last.ckpt")), f"no checkpoint under {root}"
    assert list(root.rglob("wandb/offline-run-*")), "W&B must log offline on the tiny overlay"


def test_predict_writes_side_by_side_mp4s_and_a_json(run):
    root, base = run
    checkpoint = next(root.rglob("last.ckpt"))
    assert main(["predict", *base, f"--ckpt_path={checkpoint}", "--trainer.logger=false"]) == 0
    record = json.loads((root / "predictions" / "predictions.json").read_text())
    assert len(record["clips"]) == 2
    clip = record["clips"][0]
    assert (root / "predictions" / clip["mp4"]).stat().st_size > 0
    assert (root / "predictions" / clip["png"]).is_file()
    assert clip["layout"] == "ground truth | generated" and clip["history_frames"] == 9 and "Technical" in clip["prompt"]


def test_export_writes_a_diffusers_folder(run, tmp_path):
    root, _ = run
    checkpoint = next(root.rglob("last.ckpt"))
    assert main(["export", "--ckpt", str(checkpoint), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "transformer" / "diffusion_pytorch_model.safetensors").is_file()
    assert (tmp_path / "out" / "vae" / "config.json").is_file()


def test_stage_config_without_the_ltx_weights_stops_at_start_up(tmp_path):
    # jsonargparse wraps the error of the failed instantiation; the message names the folder
    with pytest.raises((FileNotFoundError, ValueError), match="LTX-Video-0.9.1.*does not exist"):
        main(["fit", "--config", str(CONFIGS / "stage2.yaml"), f"--trainer.default_root_dir={tmp_path}", "--trainer.logger=false"])
