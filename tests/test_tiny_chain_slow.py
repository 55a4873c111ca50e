"""Must hold: the README's tiny chain, through the CLI as the README runs it.

Stage 2 (the README's main job: 200 steps, `vae: synthetic`) runs once for the module, then:

- its training loss over the last 20 steps is clearly below its first-10-step mean, and
  `drivelaw predict` shows what it learned: the decoded conditioning frames match the ground truth
  (PSNR >= 21 dB on held-out synthetic clips) and the generated frames beat pure noise by a wide
  margin; the repeat-last-frame reference is printed beside them.
- stage 3 on that Video DiT (`configs/tiny_planner.yaml`: features cached, then fitted from them),
  trained on synthetic world seed 101 and scored on seed 202, plans better than constant velocity
  and stays on the drivable area as often. It runs on CHAIN_CLIPS clips, a minute and a half of
  the suite; the derangement penalty is printed, not asserted: it is within noise at this size. The
  README's table (2048 clips, 2000 steps, the ego-status MLP beside it) is where the features
  count; it takes about 15 minutes on 2 cores, more than the suite's whole budget.

The figures are printed in the run's "figures" section (tests/conftest.py).
"""

import json
from pathlib import Path

import pytest

from drivelaw.commands.main import main

CONFIGS = Path(__file__).parents[1] / "configs"
STAGE2 = ["--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml")]
STAGE3 = ["--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "tiny.yaml"), "--config", str(CONFIGS / "tiny_planner.yaml")]
FROM_FEATURES = ["--data", "drivelaw.data.FeatureDataModule", "--data.train_shards=null", "--data.val_shards=null"]
CHAIN_CLIPS, CHAIN_TEST_CLIPS, CHAIN_STEPS = 192, 128, 300
"""The tiny chain's stage 3 at a suite's scale: train / test clips and steps (tiny_planner.yaml: 2048 / 512 / 2000)."""


@pytest.fixture(scope="module")
def stage2(tmp_path_factory) -> tuple[Path, Path]:
    """The README's main job: its output root and the checkpoint it printed."""
    root = tmp_path_factory.mktemp("chain")
    steps = ["--trainer.callbacks+=step_log.StepLog", f"--trainer.callbacks.path={root / 'steps.jsonl'}"]  # observes only
    assert main(["fit", *STAGE2, f"--trainer.default_root_dir={root}", "--trainer.enable_progress_bar=false", *steps]) == 0
    (checkpoint,) = (root / "stage2").glob("drivelaw/*/checkpoints/last.ckpt")
    return root, checkpoint


@pytest.mark.slow
def test_readme_main_job_then_predict_shows_what_it_learned(stage2, capsys, record_property):
    root, checkpoint = stage2
    losses = [json.loads(line)["loss"] for line in (root / "steps.jsonl").read_text().splitlines()]
    first, last = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    record_property("figure", f"tiny stage 2: first-10-step mean loss {first:.3f}, last-20-step mean {last:.3f} "
                    f"({last / first:.2f}x)")
    assert len(losses) == 200 and last < 0.8 * first
    assert main(["predict", *STAGE2, f"--trainer.default_root_dir={root}", "--trainer.enable_progress_bar=false",
                 f"--ckpt_path={checkpoint}", "--trainer.logger=false"]) == 0  # fmt: skip
    folder = root / "stage2" / "predictions"
    assert f"predictions: {folder}" in capsys.readouterr().out
    summary = json.loads((folder / "predictions.json").read_text())["summary"]
    record_property("figure", f"tiny stage 2 after 200 steps, held-out synthetic clips, mean PSNR (dB): {summary}")
    # The conditioning frames look like the ground truth: 22.6-23.0 dB measured on the 40-degree world
    # (whose frames hold more detail than the 70-degree one's 23.7), noise 9.2 dB.
    assert summary["psnr_history_db"] >= 21.0
    assert summary["psnr_generated_db"] > summary["psnr_noise_db"] + 6.0


def planning_report(root: Path) -> dict:
    return json.loads((root / "stage3" / "test_metrics.json").read_text())["planning"]


@pytest.mark.slow
def test_tiny_chain_plans_with_what_the_world_model_sees(stage2, record_property):
    root, checkpoint = stage2
    features = root / "features"
    common = [f"--trainer.default_root_dir={root}", "--trainer.enable_progress_bar=false",
              f"--model.init_args.video_checkpoint={checkpoint}", f"--data.init_args.synthetic.train_scenes={CHAIN_CLIPS}",
              f"--data.init_args.synthetic.test_scenes={CHAIN_TEST_CLIPS}", f"--trainer.max_steps={CHAIN_STEPS}",
              f"--model.init_args.lr_scheduler.init_args.T_max={CHAIN_STEPS}", f"--model.init_args.normalizer_batches={CHAIN_CLIPS // 32}"]  # fmt: skip
    assert main(["cache-features", *STAGE3, *common, "--out", str(features), "--split", "train", "--dtype", "float32"]) == 0
    assert main(["cache-features", *STAGE3, *common, "--out", str(features), "--split", "test", "--dtype", "float32",
                 "--data.init_args.synthetic.seed=202"]) == 0  # fmt: skip
    train, test = f"--data.train_shards=[{features}/train-features-*.tar]", f"--data.test_shards=[{features}/test-features-*.tar]"
    assert main(["fit", *STAGE3, *common, *FROM_FEATURES, train, "--trainer.limit_val_batches=0"]) == 0
    (planner,) = (root / "stage3").glob("drivelaw/*/checkpoints/last.ckpt")
    assert main(["test", *STAGE3, *common, *FROM_FEATURES, test, f"--ckpt_path={planner}", "--trainer.logger=false"]) == 0
    report = planning_report(root)
    baseline = [*STAGE3, *common, "--config", str(CONFIGS / "ablations" / "baseline_constant_velocity.yaml"), *FROM_FEATURES]
    assert main(["test", *baseline, test, "--trainer.logger=false"]) == 0
    constant_velocity = planning_report(root)

    l2 = report["metrics"]["l2_uniad_3s"]
    penalty = report["feature_reliance"]["deranged_features"]["l2_uniad_3s"]
    record_property("figure", f"tiny chain, {CHAIN_CLIPS} clips of seed 101 -> {CHAIN_TEST_CLIPS} of seed 202: "
                    f"L2 at 3 s {l2:.3f} m (constant velocity {constant_velocity['metrics']['l2_uniad_3s']:.3f}), derangement penalty "
                    f"{penalty['mean']:+.3f} +- {penalty['se']:.3f} m, DAC {report['pdms_local']['DAC']:.3f} "
                    f"(constant velocity {constant_velocity['pdms_local']['DAC']:.3f}), comfort {report['pdms_local']['C']:.3f}")  # fmt: skip
    assert l2 < constant_velocity["metrics"]["l2_uniad_3s"]
    assert report["pdms_local"]["DAC"] >= constant_velocity["pdms_local"]["DAC"]
