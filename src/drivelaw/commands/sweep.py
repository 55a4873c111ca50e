"""``drivelaw sweep SPEC`` and ``drivelaw sweep report SWEEP_DIR``: W&B sweeps without a server.

``drivelaw sweep sweeps/denoise_step.yaml --dry-run`` prints the command of every run as it
would start (``--run_dir`` included);
without ``--dry-run`` the runs go one after another into ``--out`` (default
``outputs/sweeps/<spec name>``), W&B offline, a folder per run (:mod:`drivelaw.experiments.sweep_runner`).
``--extra-config FILE`` stacks configs after the spec's own (``configs/tiny.yaml`` runs any sweep
on CPU), and arguments after ``--`` go to every run as they are (``-- --trainer.max_steps=20``).
``drivelaw sweep report DIR`` prints the table of a sweep folder and writes it as Markdown, CSV
and PNG (:mod:`drivelaw.experiments.sweep_report`).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from drivelaw.errors import ConfigError


def _run_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drivelaw sweep",
        description="Expand a W&B sweep spec offline and run its runs in sequence (W&B offline, a folder per run). "
        "`drivelaw sweep report DIR` turns a finished sweep into a table.",
        epilog="Arguments after `--` are added to every run's command, e.g. -- --trainer.max_steps=20",
    )
    parser.add_argument("spec", help="a W&B sweep spec (sweeps/*.yaml)")
    parser.add_argument("--dry-run", action="store_true", help="print the commands and run nothing")
    parser.add_argument("--max-runs", type=int, help="run at most N configurations (random sweeps: how many to draw)")
    parser.add_argument("--extra-config", action="append", default=[], metavar="FILE",
                        help="a config stacked after the spec's own for every run (repeatable), e.g. configs/tiny.yaml")
    parser.add_argument("--out", help="the sweep folder (default outputs/sweeps/<spec name>)")
    parser.add_argument("--seed", type=int, default=0, help="seed of a random sweep's draws (default 0)")
    parser.add_argument("--quiet", action="store_true", help="keep each run's output in its run.log only")
    return parser


def _report_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drivelaw sweep report", description="Print and write the table of a sweep folder.")
    parser.add_argument("sweep_dir", help="the folder `drivelaw sweep` ran into (it holds sweep.json)")
    parser.add_argument("--metrics", nargs="+", metavar="NAME",
                        help="metric columns after the sweep's own (default: the usual planning or video columns)")
    return parser


def sweep_main(argv: list[str]) -> int:
    try:
        if argv[:1] == ["report"]:
            return report_main(argv[1:])
        return run_main(argv)
    except ConfigError as error:
        print(f"drivelaw sweep: error: {error}", file=sys.stderr)
        return 2


def run_main(argv: list[str]) -> int:
    from drivelaw.experiments.sweep_runner import run_command, run_sweep
    from drivelaw.experiments.sweep_spec import expand, load_spec

    passthrough: list[str] = []
    if "--" in argv:
        argv, passthrough = argv[: argv.index("--")], argv[argv.index("--") + 1 :]
    args = _run_parser().parse_args(argv)
    if args.max_runs is not None and args.max_runs < 1:
        raise ConfigError(f"--max-runs {args.max_runs} must be at least 1")
    for extra in args.extra_config:
        if not Path(extra).is_file():
            raise ConfigError(f"--extra-config {extra} does not exist")
    spec = load_spec(args.spec)
    runs = expand(spec, args.max_runs, args.extra_config, passthrough, args.seed)
    print(f"sweep {spec.name}: {spec.method}, {len(runs)} run(s), metric {spec.metric['name']} ({spec.metric.get('goal', 'minimize')})")
    sweep_dir = Path(args.out or Path("outputs") / "sweeps" / spec.name)
    if args.dry_run:
        for run in runs:
            print(shlex.join(run_command(run, sweep_dir)))  # as the run would start, --run_dir included
        return 0
    ledger = run_sweep(spec, runs, sweep_dir, echo=not args.quiet)
    listed = {run.name for run in runs}  # the ledger also holds earlier invocations' runs
    failed = [entry["name"] for entry in ledger["runs"] if entry["name"] in listed and entry["status"] != "ok"]
    print(f"sweep {spec.name}: {len(runs) - len(failed)} of {len(runs)} run(s) finished in {sweep_dir}"
          + (f"; failed: {', '.join(failed)}" if failed else ""))  # fmt: skip
    print(f"table: drivelaw sweep report {sweep_dir}")
    return 1 if failed else 0


def report_main(argv: list[str]) -> int:
    from drivelaw.experiments.sweep_report import write_sweep_report

    args = _report_parser().parse_args(argv)
    text, paths = write_sweep_report(args.sweep_dir, args.metrics)
    print(text)
    print("written: " + ", ".join(str(path) for path in paths.values()))
    return 0
