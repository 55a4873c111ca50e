"""Run a sweep's commands one after another, offline, each in a folder of its own.

``drivelaw sweep SPEC`` is the serverless stand-in for ``wandb sweep`` + ``wandb agent``: the
runs are the ones :func:`~drivelaw.experiments.sweep_spec.expand` lists, W&B logs offline, and
``drivelaw`` Lightning commands get ``--run_dir <sweep>/runs/<run>`` so that each run's
checkpoints, W&B files and ``test_metrics.json`` stay apart. The ledger ``<sweep>/sweep.json``
is rewritten after every run: parameters, command, folder, status (``ok`` / ``failed``), exit
code and seconds. A failed run is recorded and the sweep goes on; running the same sweep into
the same folder again keeps the runs that finished (matched by values and command, less
``--run_dir``, in the folders they finished in: see :func:`identity`) and repeats the rest, and the ledger keeps the
runs of earlier invocations that this one does not list (``--max-runs 1`` after a full sweep). A
run that starts again first moves the ``test_metrics.json`` of its last try to
``test_metrics.previous.json``, so a failed retry never shows the old try's metrics. Each run's
W&B name, group, job type and tags come through its environment (:func:`wandb_environment`).
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

from drivelaw.errors import ConfigError
from drivelaw.experiments.sweep_spec import SweepRun, SweepSpec, varying_parameters

LEDGER = "sweep.json"
METRICS = "test_metrics.json"
PREVIOUS_METRICS = "test_metrics.previous.json"
LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")


def with_run_dir(command: list[str], folder: Path) -> list[str]:
    """``command`` with ``--run_dir folder`` when it is a ``drivelaw`` Lightning command."""
    for position, part in enumerate(command[:-1]):
        if Path(part).name == "drivelaw" and command[position + 1] in LIGHTNING_COMMANDS:
            return [*command, f"--run_dir={folder}"]
    return list(command)


def run_command(run: SweepRun, sweep_dir: Path) -> list[str]:
    """The command ``run`` runs with in ``sweep_dir`` (what ``--dry-run`` prints): ``run.command``,
    and ``--run_dir <sweep_dir>/runs/<run name>`` for a ``drivelaw`` Lightning command."""
    return with_run_dir(run.command, (Path(sweep_dir) / "runs" / run.name).resolve())


def read_ledger(sweep_dir: Path) -> dict:
    path = Path(sweep_dir) / LEDGER
    if not path.is_file():
        raise ConfigError(f"{sweep_dir} holds no {LEDGER}; give the folder a `drivelaw sweep SPEC --out DIR` wrote")
    return json.loads(path.read_text())


def write_ledger(sweep_dir: Path, ledger: dict) -> None:
    path = sweep_dir / LEDGER
    partial = path.with_name(f".{LEDGER}.partial")
    partial.write_text(json.dumps(ledger, indent=1))
    partial.replace(path)  # a kill mid-write never leaves half a ledger


def wandb_environment(spec: SweepSpec, run: SweepRun, command: list[str]) -> dict[str, str]:
    """How a run shows in W&B once synced (``wandb sync <run>/wandb/offline-run-*``): named as its
    folder, grouped by sweep, its job type the Lightning subcommand (``fit``), tagged ``sweep`` and
    the sweep's name. A group, job type or tags the user exported are kept; the name is the run's."""
    subcommand = next((command[i + 1] for i, part in enumerate(command[:-1])
                       if Path(part).name == "drivelaw" and command[i + 1] in LIGHTNING_COMMANDS), "sweep")  # fmt: skip
    return {"WANDB_NAME": run.name, "WANDB_RUN_GROUP": spec.name, "WANDB_JOB_TYPE": subcommand, "WANDB_TAGS": f"sweep,{spec.name}"}


def child_environment(wandb: dict[str, str] | None = None) -> dict[str, str]:
    """W&B offline (unless the user set a mode), the run's W&B name and (unless the user set them)
    group, job type and tags from ``wandb``, and this interpreter's ``bin`` first on the PATH so
    that ``drivelaw`` in a spec's command is the one running the sweep."""
    env = dict(os.environ)
    env.setdefault("WANDB_MODE", "offline")
    for key, value in (wandb or {}).items():
        env[key] = value if key == "WANDB_NAME" else env.get(key, value)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    return env


def run_one(command: list[str], log_path: Path, echo: bool, wandb: dict[str, str] | None = None) -> int:
    """Run ``command`` (in :func:`child_environment`, ``wandb`` its W&B variables), writing its
    output (stdout and stderr) to ``log_path`` and, with ``echo``, to this terminal as it comes
    (progress bars included); the exit code (127: not found)."""
    with open(log_path, "wb") as log:
        try:
            process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=child_environment(wandb))
        except OSError as error:
            log.write(f"could not start {command[0]}: {error}\n".encode())
            return 127
        assert process.stdout is not None
        while chunk := process.stdout.read1(65536):
            log.write(chunk)
            if echo:
                sys.stdout.buffer.write(chunk)
                sys.stdout.flush()
        return process.wait()


def identity(params: dict, command: str) -> tuple[str, tuple[str, ...]]:
    """What makes two ledger entries the same run: the parameter values and the command, less its
    ``--run_dir`` (which holds the folder's name and absolute path): a run finished under an older
    folder name, or in a sweep folder since moved, is still the run this spec lists."""
    return json.dumps(params, sort_keys=True), tuple(part for part in shlex.split(command) if not part.startswith("--run_dir="))


def run_sweep(spec: SweepSpec, runs: list[SweepRun], sweep_dir: Path, echo: bool = True) -> dict:
    """Run ``runs`` in order into ``sweep_dir``; the ledger, also written to ``sweep_dir/sweep.json``:
    these runs and the earlier ones it held that ``runs`` does not list, in run-index order. A run
    the ledger holds as ``ok`` with the same values and command (see :func:`identity`), whose
    folder is still there, is kept in that folder, whatever the folder is named."""
    sweep_dir.mkdir(parents=True, exist_ok=True)
    previous = read_ledger(sweep_dir) if (sweep_dir / LEDGER).is_file() else {}
    done = {identity(entry["params"], entry["command"]): entry for entry in previous.get("runs", [])
            if entry.get("status") == "ok" and (sweep_dir / entry["folder"]).is_dir()}  # fmt: skip
    commands = {run.name: shlex.join(run_command(run, sweep_dir)) for run in runs}
    listed_names = set(commands)
    listed = {identity(run.params, commands[run.name]) for run in runs}
    # runs of earlier invocations that this one does not list stay in the ledger (and are kept, not retrained, later)
    earlier = [entry for entry in previous.get("runs", [])
               if entry["name"] not in listed_names and identity(entry["params"], entry["command"]) not in listed]  # fmt: skip
    ledger = {"spec": str(spec.path), "name": spec.name, "method": spec.method, "metric": spec.metric,
              "parameters": list(spec.parameters), "varying": list(varying_parameters(spec)), "runs": []}  # fmt: skip

    def with_earlier() -> dict:
        return {**ledger, "runs": sorted([*ledger["runs"], *earlier], key=lambda entry: (entry["index"], entry["name"]))}

    for number, run in enumerate(runs, start=1):
        folder = sweep_dir / "runs" / run.name
        command = run_command(run, sweep_dir)
        entry = {"index": run.index, "name": run.name, "params": run.params, "folder": str(folder.relative_to(sweep_dir)),
                 "command": commands[run.name]}  # fmt: skip
        kept = done.get(identity(run.params, entry["command"]))
        if kept is not None:
            where = "" if kept["folder"] == entry["folder"] else f" (in {kept['folder']})"
            print(f"[{number}/{len(runs)}] {run.name}: finished before, kept{where}", flush=True)
            ledger["runs"].append({**kept, "index": run.index})
            continue
        folder.mkdir(parents=True, exist_ok=True)
        if (folder / METRICS).is_file():  # the last try's: a failed retry must not show them
            (folder / METRICS).replace(folder / PREVIOUS_METRICS)
        print(f"[{number}/{len(runs)}] {run.name}: {entry['command']}", flush=True)
        started = time.monotonic()
        code = run_one(command, folder / "run.log", echo, wandb_environment(spec, run, command))
        entry.update(status="ok" if code == 0 else "failed", returncode=code, seconds=round(time.monotonic() - started, 1))
        ledger["runs"].append(entry)
        write_ledger(sweep_dir, with_earlier())
        verdict = "ok" if code == 0 else f"FAILED (exit {code}; its output: {folder / 'run.log'}); going on"
        print(f"[{number}/{len(runs)}] {run.name}: {verdict} after {entry['seconds']:.0f} s", flush=True)
    ledger = with_earlier()
    write_ledger(sweep_dir, ledger)
    return ledger
