"""Must hold: the README's tiny chain, through the CLI as the README runs it.

Stage 2 (the README's main job: 200 steps, `vae: synthetic`) runs once for the module, then:

- its training loss over the last 20 steps is clearly below its first-10-step mean, and
  `drivelaw predict` shows what it learned: the decoded conditioning frames match the ground truth
  (PSNR >= 21 dB on held-out synthetic clips) and the generated frames beat pure noise by a wide
  margin; the repeat-last-frame reference is printed beside them.
- stage 3 on that Video DiT (`configs/tiny_planner.yaml`: features cached, then fitted from them,
  as the README runs it), trained on synthetic world seed 101 and scored on seed 202, at
  CHAIN_SIZES, with the ego-status MLP as configured beside it: issue #12's item-3 conditions
  hold, L2 at 3 s below the MLP's and constant velocity's, a derangement penalty above three
  standard errors, DAC and comfort at least constant velocity's. 3.5 minutes in one process on 2
  cores (rendering its 2048 clips included), about 5 in the suite's two workers. It replaced a
  192-clip chain that asserted the planner beat constant velocity only.

The figures are printed in the run's "figures" section (tests/conftest.py).
"""

import json
from pathlib import Path

import pytest

from drivelaw.commands.main import main

CONFIGS = Path(__file__).parents[1] / "configs"
STAGE2 = ["--config", str(CONFIGS / "stage2.yaml"), "--config", str(CONFIGS / "tiny.yaml")]
STAGE3 = ["--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "tiny.yaml"), "--config", str(CONFIGS / "tiny_planner.yaml")]
FROM_FEATURES = ["--data", "drivelaw.data.FeatureDataModule", "--data.train_shards=null", "--data.val_shards=null",
                 "--data.init_args.num_workers=0", "--data.init_args.memory_cache_gb=1"]  # fmt: skip
"""Fitted and scored from cached features, read in the trainer's own process and parsed once (the
README's fit: faster on 2 cores)."""
CHAIN_SIZES = (1024, 1024, 1000)
"""Train clips, test clips, steps (tiny_planner.yaml: 2048 / 512 / 2000): the smallest measured to
meet item 3 (docs/tiny_chain.md, section 0), with as many test clips as training ones, since the
penalty's standard error shrinks with them."""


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


def chain_args(root: Path, checkpoint: Path, sizes: tuple[int, int, int]) -> list[str]:
    """Stage 3's flags: the output root, the stage-2 checkpoint and the (train clips, test clips,
    steps) that replace the recipe's 2048 / 512 / 2000."""
    clips, test_clips, steps = sizes
    return [f"--trainer.default_root_dir={root}", "--trainer.enable_progress_bar=false", f"--model.init_args.video_checkpoint={checkpoint}",
            f"--data.init_args.synthetic.train_scenes={clips}", f"--data.init_args.synthetic.test_scenes={test_clips}",
            f"--trainer.max_steps={steps}", f"--model.init_args.lr_scheduler.init_args.T_max={steps}",
            f"--model.init_args.normalizer_batches={clips // 32}"]  # fmt: skip


def run_chain(root: Path, checkpoint: Path, sizes: tuple[int, int, int], with_mlp: bool) -> dict[str, dict]:
    """The README's "Then plan on that world model": features of seed 101 (train) and 202 (test)
    cached, the planner fitted from them and scored, constant velocity scored and, with
    ``with_mlp``, the ego-status MLP fitted and scored. The planning reports by method."""
    features = root / "features"
    common = chain_args(root, checkpoint, sizes)
    assert main(["cache-features", *STAGE3, *common, "--out", str(features), "--split", "train", "--dtype", "float32"]) == 0
    assert main(["cache-features", *STAGE3, *common, "--out", str(features), "--split", "test", "--dtype", "float32",
                 "--data.init_args.synthetic.seed=202"]) == 0  # fmt: skip
    train, test = f"--data.train_shards=[{features}/train-features-*.tar]", f"--data.test_shards=[{features}/test-features-*.tar]"
    learners = {"planner": (root, common)}  # method: (its output root, its flags)
    if with_mlp:
        mlp = root / "mlp"
        mlp_args = [arg for arg in chain_args(mlp, checkpoint, sizes) if not arg.startswith("--model.init_args.video_checkpoint")]
        learners["ego-status MLP"] = (mlp, [*mlp_args, "--config", str(CONFIGS / "ablations" / "baseline_ego_status_mlp.yaml")])
    reports = {}
    for method, (out, args) in learners.items():
        args = [*STAGE3, *args, *FROM_FEATURES]
        assert main(["fit", *args, train, "--trainer.limit_val_batches=0"]) == 0
        (trained,) = (out / "stage3").glob("drivelaw/*/checkpoints/last.ckpt")
        assert main(["test", *args, test, f"--ckpt_path={trained}", "--trainer.logger=false"]) == 0
        reports[method] = planning_report(out)
    baseline = [*STAGE3, *common, "--config", str(CONFIGS / "ablations" / "baseline_constant_velocity.yaml"), *FROM_FEATURES]
    assert main(["test", *baseline, test, "--trainer.logger=false"]) == 0
    reports["constant velocity"] = planning_report(root)
    return reports


def chain_figure(name: str, reports: dict[str, dict]) -> str:
    """One line: L2 at 3 s, DAC and comfort of each method, and the planner's derangement penalty."""
    penalty = reports["planner"]["feature_reliance"]["deranged_features"]["l2_uniad_3s"]
    methods = ", ".join(f"{method} {report['metrics']['l2_uniad_3s']:.3f} m (DAC {report['pdms_local']['DAC']:.3f}, "
                        f"comfort {report['pdms_local']['C']:.3f})" for method, report in reports.items())  # fmt: skip
    return f"{name}: L2 at 3 s {methods}; derangement penalty {penalty['mean']:+.3f} +- {penalty['se']:.3f} m"


@pytest.mark.slow
def test_tiny_chain_meets_item_3_beside_the_ego_status_mlp(stage2, record_property):
    root, checkpoint = stage2
    reports = run_chain(root, checkpoint, CHAIN_SIZES, with_mlp=True)
    planner, mlp, constant_velocity = reports["planner"], reports["ego-status MLP"], reports["constant velocity"]
    record_property("figure", chain_figure("tiny chain, {} clips of seed 101 -> {} of seed 202, {} steps".format(*CHAIN_SIZES), reports))
    l2 = planner["metrics"]["l2_uniad_3s"]
    assert l2 < mlp["metrics"]["l2_uniad_3s"] and l2 < constant_velocity["metrics"]["l2_uniad_3s"]
    penalty = planner["feature_reliance"]["deranged_features"]["l2_uniad_3s"]
    assert penalty["mean"] > 3 * penalty["se"]
    for term in ("DAC", "C"):  # plans as smooth as constant velocity's, and on the drivable area as often
        assert planner["pdms_local"][term] >= constant_velocity["pdms_local"][term]
