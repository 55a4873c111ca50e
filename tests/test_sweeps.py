"""W&B sweep specs, the offline expander and runner, and the report table (``drivelaw sweep``)."""

import csv
import json
import math
import re
import shlex
from pathlib import Path

import pytest

from drivelaw.commands.lightning import DriveLawCLI
from drivelaw.commands.main import main
from drivelaw.errors import ConfigError
from drivelaw.experiments.sweep_runner import run_command
from drivelaw.experiments.sweep_spec import configurations, expand, load_spec

ROOT = Path(__file__).parents[1]
SPECS = sorted((ROOT / "sweeps").glob("*.yaml"))


class ParseOnly(DriveLawCLI):
    def instantiate_classes(self) -> None:
        pass


def write_spec(tmp_path, **fields) -> Path:
    import yaml

    spec = {"method": "grid", "metric": {"name": "test/x", "goal": "minimize"},
            "parameters": {"model.init_args.a": {"values": [1, 2]}}, "command": ["${env}", "drivelaw", "fit", "${args}"]}  # fmt: skip
    spec.update(fields)
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def test_the_papers_ablations_have_sweep_specs():
    names = {p.stem for p in SPECS}
    assert {"representation", "denoise_step", "noise_reinjection", "training_strategy", "pretraining_size",
            "gradient_isolation", "stage3_lr"} <= names  # fmt: skip


@pytest.mark.parametrize("spec_path", SPECS, ids=lambda p: p.stem)
def test_the_planning_specs_rank_on_the_per_time_l2_the_report_logs(spec_path):
    """The paper's nuScenes table is UniAD-style (the L2 at t, not ST-P3's mean up to t): the
    planning sweeps rank on that, under the name the test report logs it (``test/`` + PlanningL2's)."""
    import torch

    from drivelaw.metrics.planning import PlanningL2

    spec = load_spec(spec_path)
    if spec.metric["name"] == "test/fvd":  # the video sweep (noise reinjection)
        return
    l2 = PlanningL2()
    l2.update(torch.zeros(1, 8, 3), torch.ones(1, 8, 3))
    assert spec.metric["name"] in {f"test/{name}" for name in l2.compute()}
    assert spec.metric["name"] == "test/l2_uniad_3s" and spec.metric["goal"] == "minimize"


@pytest.mark.parametrize("spec_path", SPECS, ids=lambda p: p.stem)
def test_every_spec_dry_runs_into_commands_that_lightningcli_parses(spec_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)  # the specs name configs/ relative to the repository, as wandb agent runs them
    spec = load_spec(spec_path)
    assert spec.metric["name"].startswith("test/")
    assert main(["sweep", str(spec_path), "--dry-run", "--extra-config", "configs/tiny.yaml"]) == 0
    printed = [line for line in capsys.readouterr().out.splitlines() if line.startswith("/usr/bin/env drivelaw")]
    runs = expand(spec, extra_configs=["configs/tiny.yaml"])
    sweep_dir = ROOT / "outputs" / "sweeps" / spec.name
    assert printed == [shlex.join(run_command(run, sweep_dir)) for run in runs] and len(runs) >= 2
    for extra in ([], ["configs/tiny.yaml"]):
        for run in expand(spec, extra_configs=extra):
            # fit and test in one run, or test alone (training_strategy tests Video DiTs trained before)
            assert run.command[:3] in (["/usr/bin/env", "drivelaw", "fit"], ["/usr/bin/env", "drivelaw", "test"])
            assert ("--test_after_fit=true" in run.command) == (run.command[2] == "fit")
            config = ParseOnly(args=[*run.command[3:], "--run_dir=/tmp/x"], run=False).config
            for name, value in run.params.items():
                if name != "config":
                    node = config
                    for part in name.split("."):
                        node = node[part]
                    assert node == value, (name, node, value)


def test_grid_is_the_cartesian_product_in_spec_order(tmp_path):
    spec = load_spec(write_spec(tmp_path, parameters={"a": {"values": [1, 2]}, "b": {"values": ["x", "y"]}, "c": {"value": 0}}))
    assert configurations(spec) == [{"a": 1, "b": "x", "c": 0}, {"a": 1, "b": "y", "c": 0},
                                    {"a": 2, "b": "x", "c": 0}, {"a": 2, "b": "y", "c": 0}]  # fmt: skip
    assert len(configurations(spec, max_runs=3)) == 3
    assert [run.command[-2:] for run in expand(spec, max_runs=1, extra_configs=["t.yaml"])] == [["--b=x", "--c=0"]]
    assert expand(spec, max_runs=1, extra_configs=["t.yaml"], extra_args=["--k=1"])[0].command == [
        "/usr/bin/env", "drivelaw", "fit", "--config", "t.yaml", "--k=1", "--a=1", "--b=x", "--c=0"]  # fmt: skip


def test_the_weights_folder_given_after_the_double_dash_reaches_the_vlm_row(monkeypatch):
    """sweeps/representation.yaml tells the user to give the VLM folder after `--`; the overlay the
    row names (stacked after it) must not set it back to null."""
    monkeypatch.chdir(ROOT)
    spec = load_spec(ROOT / "sweeps" / "representation.yaml")
    runs = expand(spec, extra_configs=["configs/tiny.yaml"], extra_args=["--model.init_args.vlm_pretrained=/models/X"])
    (vlm_run,) = [run for run in runs if run.params["config"].endswith("representation_vlm.yaml")]
    config = ParseOnly(args=[*vlm_run.command[3:], "--run_dir=/tmp/x"], run=False).config
    assert config["model"]["init_args"]["vlm_pretrained"] == "/models/X"


def test_planner_arguments_after_the_double_dash_parse_on_the_baseline_rows(monkeypatch):
    """scripts/gpu_chain_check.sh gives the ego_prior sweep planner options after `--`; a baseline
    row's overlay comes after them, replaces the model's class and keeps its one training step."""
    monkeypatch.chdir(ROOT)
    spec = load_spec(ROOT / "sweeps" / "ego_prior.yaml")
    user = ["--model.init_args.video_checkpoint=none", "--trainer.max_steps=7"]
    (run,) = [run for run in expand(spec, extra_configs=["configs/tiny.yaml"], extra_args=user)
              if run.params["config"].endswith("baseline_constant_velocity.yaml")]  # fmt: skip
    config = ParseOnly(args=[*run.command[3:], "--run_dir=/tmp/x"], run=False).config
    assert config["model"]["class_path"] == "drivelaw.lit.baselines.BaselinePlanner" and config["trainer"]["max_steps"] == 1


def test_random_draws_are_seeded_and_follow_their_distributions(tmp_path):
    spec = load_spec(write_spec(tmp_path, method="random", run_cap=200, parameters={
        "lr": {"distribution": "log_uniform_values", "min": 1e-5, "max": 1e-3},
        "n": {"min": 2, "max": 4}, "kind": {"values": ["a", "b"], "probabilities": [0.9, 0.1]}}))  # fmt: skip
    draws = configurations(spec, seed=3)
    assert draws == configurations(spec, seed=3) and draws != configurations(spec, seed=4)
    assert len(draws) == 200 and all(1e-5 <= d["lr"] <= 1e-3 and d["n"] in (2, 3, 4) for d in draws)
    logs = sorted(math.log10(d["lr"]) for d in draws)
    assert -4.4 < logs[100] < -3.6  # log-uniform: the median is near 1e-4, not near 5e-4
    assert 150 < sum(d["kind"] == "a" for d in draws) < 200


@pytest.mark.parametrize("fields, message", [
    ({"method": "bayes"}, "needs W&B's sweep server"),
    ({"method": "random"}, "set run_cap in the spec or pass --max-runs"),
    ({"command": ["drivelaw", "fit"]}, "no ${args}"),
    ({"command": ["${python}", "${args}"]}, "macro ${python}"),
    ({"parameters": {"lr": {"min": 0.1, "max": 0.2}}}, "grid needs discrete values"),
    ({"metric": {"goal": "minimize"}}, "metric must be a mapping with a name"),
])  # fmt: skip
def test_bad_specs_are_refused_with_the_fix(tmp_path, fields, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        configurations(load_spec(write_spec(tmp_path, **fields)))


def test_a_failed_run_is_recorded_and_the_sweep_goes_on(tmp_path, capsys):
    spec = write_spec(tmp_path, parameters={"code": {"values": [3, 0]}},
                      command=["${interpreter}", "-c", "import sys; sys.exit(int(sys.argv[1].split('=')[1]))", "${args}"])  # fmt: skip
    assert main(["sweep", str(spec), "--out", str(tmp_path / "sweep"), "--quiet"]) == 1
    ledger = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert [(r["params"]["code"], r["status"], r["returncode"]) for r in ledger["runs"]] == [(3, "failed", 3), (0, "ok", 0)]
    assert "failed: 000-code=3" in capsys.readouterr().out
    assert main(["sweep", str(spec), "--out", str(tmp_path / "sweep"), "--quiet"]) == 1  # again: the ok run is kept
    assert "001-code=0: finished before, kept" in capsys.readouterr().out



def test_a_shorter_rerun_keeps_the_runs_it_does_not_list(tmp_path, capsys):
    spec = write_spec(tmp_path, parameters={"row": {"values": ["a", "b"]}},
                      command=["${interpreter}", "-c", "pass", "${args}"])  # fmt: skip
    sweep = ["sweep", str(spec), "--out", str(tmp_path / "sweep"), "--quiet"]
    assert main(sweep) == 0
    assert main([*sweep, "--max-runs", "1"]) == 0
    ledger = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert [(r["name"], r["status"]) for r in ledger["runs"]] == [("000-row=a", "ok"), ("001-row=b", "ok")]
    capsys.readouterr()
    assert main(sweep) == 0  # the full sweep again retrains nothing
    out = capsys.readouterr().out
    assert "000-row=a: finished before, kept" in out and "001-row=b: finished before, kept" in out



def test_a_failed_retry_shows_no_metrics_of_its_last_try(tmp_path, capsys):
    spec = write_spec(tmp_path, metric={"name": "test/l2_uniad_3s"}, parameters={"code": {"values": [1]}},
                      command=["${interpreter}", "-c", "import sys; sys.exit(int(sys.argv[1].split('=')[1]))", "${args}"])  # fmt: skip
    folder = tmp_path / "sweep" / "runs" / "000"  # a one-value list is constant: not in the name
    folder.mkdir(parents=True)
    (folder / "test_metrics.json").write_text(json.dumps({"planning": {"metrics": {"l2_uniad_3s": 1.5}}}))  # an earlier try's
    assert main(["sweep", str(spec), "--out", str(tmp_path / "sweep"), "--quiet"]) == 1
    assert not (folder / "test_metrics.json").exists() and (folder / "test_metrics.previous.json").is_file()
    (folder / "test_metrics.json").write_text(json.dumps({"planning": {"metrics": {"l2_uniad_3s": 1.5}}}))  # left by the failed run
    capsys.readouterr()
    assert main(["sweep", "report", str(tmp_path / "sweep")]) == 0
    (row,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 0 ")]
    assert "1.5" not in row and "n/a" in row and "failed" in row



def write_sweep_folder(tmp_path, runs, metric="test/fvd") -> Path:
    """A sweep folder as `drivelaw sweep` leaves it: the ledger and, per run, ``(params, status, test_metrics, config)``."""
    import yaml

    sweep = tmp_path / "sweep"
    entries = []
    for index, (params, status, metrics, config) in enumerate(runs):
        folder = sweep / "runs" / f"{index:03d}"
        folder.mkdir(parents=True)
        if metrics is not None:
            (folder / "test_metrics.json").write_text(json.dumps(metrics))
        if config is not None:
            (folder / "config.yaml").write_text(yaml.safe_dump(config))
        entries.append({"index": index, "name": f"{index:03d}", "params": params, "folder": f"runs/{index:03d}", "status": status})
    ledger = {"spec": "s.yaml", "name": "s", "method": "grid", "metric": {"name": metric}, "parameters": list(runs[0][0]), "runs": entries}
    (sweep / "sweep.json").write_text(json.dumps(ledger))
    return sweep


def test_the_report_reads_the_test_loss_and_warns_of_a_column_no_run_logged(tmp_path, capsys, caplog):
    video = {"video": {"fid": None, "fvd": 12.5, "n_clips": 12, "test_loss": 1.25}}
    sweep = write_sweep_folder(tmp_path, [({"config": "configs/ablations/reinjection_on.yaml"}, "ok", video, None)])
    assert main(["sweep", "report", str(sweep), "--metrics", "test/loss", "test/no_such_metric"]) == 0
    header, row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    assert header.startswith("| run | config | test/fvd | test/loss | test/no_such_metric |")
    assert row.startswith("| 0 | configs/ablations/reinjection_on.yaml | 12.5 | 1.25 | n/a |")
    assert "no run logged test/no_such_metric" in caplog.text and "test/loss" not in caplog.text



def test_the_report_says_when_a_row_is_not_what_its_label_says(tmp_path, capsys):
    planning = {"planning": {"metrics": {"l2_uniad_3s": 2.0}}}
    random_bev = {"planning": {"metrics": {"l2_uniad_3s": 3.0}, "feature_source": {"representation": "image", "random_weights": True}}}
    video_model = {"model": {"init_args": {"representation": "video", "video_checkpoint": "none"}}}
    trained_model = {"model": {"init_args": {"representation": "video", "video_checkpoint": "/runs/stage2/last.ckpt"}}}
    bev_model = {"model": {"init_args": {"representation": "image", "video_checkpoint": "none"}}}
    sweep = write_sweep_folder(tmp_path, [
        ({"model.init_args.video_checkpoint": "none"}, "ok", planning, video_model),  # asked for none: as labelled
        ({"model.init_args.video_checkpoint": "auto"}, "ok", planning, video_model),  # auto found nothing
        ({"model.init_args.video_checkpoint": "auto"}, "ok", planning, trained_model),
        ({"model.init_args.video_checkpoint": "auto"}, "ok", random_bev, bev_model),  # no Video DiT in this row
        ({"model.init_args.video_checkpoint": "auto"}, "ok", planning, {"model": {"init_args": {"init_checkpoint": "none"}}}),  # not asked
        ({"model.init_args.init_checkpoint": "auto:stage1"}, "ok", planning, {"model": {"init_args": {"init_checkpoint": "none"}}}),
    ], metric="test/l2_uniad_3s")  # fmt: skip
    assert main(["sweep", "report", str(sweep)]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    notes = [line.split(" | ")[-3] for line in lines]
    assert notes == ["notes", "", "video_checkpoint none (asked auto): untrained Video DiT", "", "random image weights", "",
                     "init_checkpoint none (asked auto:stage1): not that stage's Video DiT"]  # fmt: skip
    with open(sweep / "report.csv") as handle:
        assert [r["notes"] for r in csv.DictReader(handle)] == notes[1:]



def test_a_dry_run_prints_the_commands_the_runs_start_with(tmp_path, capsys):
    spec = write_spec(tmp_path, parameters={"model.init_args.no_such_argument": {"values": [1]}})  # drivelaw fit refuses it at once
    out = ["--out", str(tmp_path / "sweep"), "--quiet"]
    assert main(["sweep", str(spec), "--dry-run", *out]) == 0
    (printed,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("/usr/bin/env drivelaw")]
    assert main(["sweep", str(spec), *out]) == 1
    (entry,) = json.loads((tmp_path / "sweep" / "sweep.json").read_text())["runs"]
    assert printed == entry["command"] and "--run_dir=" in printed


def test_run_names_show_only_what_varies(tmp_path):
    spec = load_spec(write_spec(tmp_path, parameters={
        "model.init_args.denoise_step": {"values": [1, 5]}, "model.init_args.sampling_steps": {"value": 10},
        "model.init_args.sampling_schedule": {"values": ["linear_quadratic"]}, "config": {"values": ["configs/ablations/a b.yaml"]},
        "model.init_args.video_checkpoint": {"values": ["auto:stage1", "/ckpts/x.ckpt"]}}))  # fmt: skip
    assert [run.name for run in expand(spec)] == ["000-denoise_step=1-video_checkpoint=auto_stage1", "001-denoise_step=1-video_checkpoint=_ckpts_x.ckpt",
                                                  "002-denoise_step=5-video_checkpoint=auto_stage1", "003-denoise_step=5-video_checkpoint=_ckpts_x.ckpt"]  # fmt: skip
    assert expand(spec, max_runs=1)[0].name == "000-denoise_step=1-video_checkpoint=auto_stage1"  # as in the full sweep


def test_a_sweep_folder_of_older_run_names_resumes_in_its_folders(tmp_path, capsys):
    """Runs finished when names still held the constants (or in a sweep folder since moved) are kept where they are."""
    spec_path = write_spec(tmp_path, parameters={"model.init_args.a": {"values": [1, 2]}, "model.init_args.c": {"value": 0}})
    sweep = tmp_path / "sweep"
    entries = []
    for index, run in enumerate(expand(load_spec(spec_path))):
        old = f"{index:03d}-a={run.params['model.init_args.a']}-c=0"
        (sweep / "runs" / old).mkdir(parents=True)
        entries.append({"index": index, "name": old, "params": run.params, "folder": f"runs/{old}", "status": "ok",
                        "command": shlex.join([*run.command, f"--run_dir=/moved/sweep/runs/{old}"])})  # fmt: skip
    (sweep / "sweep.json").write_text(json.dumps({"name": "spec", "parameters": ["model.init_args.a", "model.init_args.c"], "runs": entries}))
    assert main(["sweep", str(spec_path), "--out", str(sweep), "--quiet"]) == 0  # a drivelaw fit started would fail
    assert "001-a=2: finished before, kept (in runs/001-a=2-c=0)" in capsys.readouterr().out
    ledger = json.loads((sweep / "sweep.json").read_text())
    assert [r["folder"] for r in ledger["runs"]] == ["runs/000-a=1-c=0", "runs/001-a=2-c=0"] and ledger["varying"] == ["model.init_args.a"]
    assert sorted(p.name for p in (sweep / "runs").iterdir()) == ["000-a=1-c=0", "001-a=2-c=0"]
    assert main(["sweep", "report", str(sweep)]) == 0
    out = capsys.readouterr().out
    assert "constant: c=0" in out and "| run | a | test/x | status | folder |" in out


def test_each_run_is_named_grouped_and_tagged_for_wandb(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_RUN_GROUP", "mine")  # the user's own group is kept
    monkeypatch.setenv("WANDB_NAME", "one-name-for-all")  # but every run gets its own name
    monkeypatch.delenv("WANDB_MODE", raising=False)
    script = "import json, os, sys; json.dump({k: v for k, v in os.environ.items() if k.startswith('WANDB_')}, open(sys.argv[1].split('=')[1], 'w'))"
    spec = write_spec(tmp_path, name="lr", parameters={"out": {"values": [str(tmp_path / "env.json")]}}, command=["${interpreter}", "-c", script, "${args}"])
    assert main(["sweep", str(spec), "--out", str(tmp_path / "sweep"), "--quiet"]) == 0
    env = json.loads((tmp_path / "env.json").read_text())
    assert env["WANDB_NAME"] == "000" and env["WANDB_RUN_GROUP"] == "mine" and env["WANDB_MODE"] == "offline"
    assert env["WANDB_JOB_TYPE"] == "sweep" and env["WANDB_TAGS"] == "sweep,lr"  # "fit" for a drivelaw fit command


def test_wandb_name_names_the_run_over_the_stage_configs_name(monkeypatch):
    from drivelaw.commands.lightning import name_wandb_run

    monkeypatch.chdir(ROOT)
    monkeypatch.setenv("WANDB_NAME", "001-denoise_step=5")
    config = ParseOnly(args=["--config", "configs/stage3.yaml", "--config", "configs/tiny.yaml", "--run_dir=/tmp/x"], run=False).config
    assert config["trainer"]["logger"]["init_args"]["name"] == "001-denoise_step=5"  # not the config's "tiny"
    monkeypatch.delenv("WANDB_NAME")
    monkeypatch.setenv("WANDB_SWEEP_ID", "abc")  # a wandb agent's run: the sweep names it
    init_args = {"name": "stage3"}
    name_wandb_run(init_args)
    assert init_args["name"] is None


@pytest.mark.parametrize("spec_path", SPECS, ids=lambda p: p.stem)
def test_wandb_sweep_creates_each_sweep_in_the_project_its_runs_log_to(spec_path):
    """`wandb sweep SPEC` puts the sweep in the spec's `project`; a run logging elsewhere would not join it."""
    import yaml

    spec = load_spec(spec_path)
    stage = spec.command[spec.command.index("--config") + 1]
    logger = yaml.safe_load((ROOT / stage).read_text())["trainer"]["logger"]
    assert spec.raw["project"] == logger["init_args"]["project"] == "drivelaw"


@pytest.mark.slow
def test_the_denoise_step_sweep_runs_on_tiny_and_its_report_matches_the_logged_metrics(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    sweep = tmp_path / "sweep"
    # two of its three runs (the README shows all three); 2 training steps each
    assert main(["sweep", "sweeps/denoise_step.yaml", "--extra-config", "configs/tiny.yaml", "--out", str(sweep), "--quiet", "--max-runs", "2",
                 "--", "--trainer.max_steps=2", "--model.init_args.vae=null",  # the preset's random VAE: nothing to train
                 "--model.init_args.video_checkpoint=none"]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["sweep", "report", str(sweep)]) == 0
    table = capsys.readouterr().out
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| run")]
    assert len(rows) == 2
    with open(sweep / "report.csv") as handle:
        records = list(csv.DictReader(handle))
    assert [int(r["model.init_args.denoise_step"]) for r in records] == [1, 5]
    assert {r["model.init_args.sampling_schedule"] for r in records} == {"linear_quadratic"}  # the official feature loop's
    for record in records:
        folder = sweep / record["folder"]
        # Lightning's own printout of what the run logged under test/ (its test-metrics table)
        logged = re.search(r"test/l2_uniad_3s\s*│\s*([0-9.eE+-]+)", (folder / "run.log").read_text())
        assert logged and float(record["test/l2_uniad_3s"]) == pytest.approx(float(logged.group(1)), rel=1e-6)
        saved = json.loads((folder / "test_metrics.json").read_text())["planning"]["metrics"]["l2_uniad_3s"]
        assert float(record["test/l2_uniad_3s"]) == pytest.approx(saved, rel=1e-9)
    assert (sweep / "report.png").stat().st_size > 0
    assert (sweep / "report.md").read_text().startswith("constant: sampling_steps=10, sampling_schedule=linear_quadratic\n\n| run | denoise_step |")
