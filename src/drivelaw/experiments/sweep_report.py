"""``drivelaw sweep report``: a finished sweep's runs as the paper's ablation table.

The values come from each run's own ``test_metrics.json`` (what ``drivelaw test``, or
``fit --test_after_fit``, logged under ``test/``: planning metrics under ``planning.metrics``;
FID, FVD, the test loss and the clip count under ``video``), read from the run folders the sweep ledger names, so no W&B server
is needed. One row per configuration, one column per parameter and per metric, and a ``notes``
column (only when a row has one) for what a row's label does not say: a stage-3 run whose
``video_checkpoint`` resolved to ``none`` (an untrained Video DiT, e.g. ``auto`` found no stage-2
checkpoint; read from the run's saved ``config.yaml``; likewise a row's ``init_checkpoint: auto:<stage>``
that found nothing) and a feature source on random weights.
Written as Markdown (printed), CSV and a PNG bar chart beside the ledger.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from pathlib import Path

import cv2
import numpy as np
import yaml

from drivelaw.experiments.sweep_runner import read_ledger
from drivelaw.experiments.sweep_spec import short_value

PLANNING_COLUMNS = (
    "test/l2_uniad_1s", "test/l2_uniad_2s", "test/l2_uniad_3s", "test/collision_uniad_3s", "test/l2_stp3_3s",
    "test/reliance/deranged_features/l2_uniad_3s", "test/pdms_local/score",
)  # fmt: skip
"""The planning table: L2 and collision at t (UniAD), the convention of the paper's nuScenes table and
the planning sweeps' ranking metric, with the ST-P3 running-average L2 at 3 s beside it."""
VIDEO_COLUMNS = ("test/fid", "test/fvd", "test/video_clips")
VIDEO_METRICS = {"fid": "test/fid", "fvd": "test/fvd", "test_loss": "test/loss", "n_clips": "test/video_clips"}
"""``test_metrics.json``'s ``video`` entries and the names they were logged under."""

log = logging.getLogger("drivelaw")


def logged_metrics(run_folder: Path) -> dict[str, float]:
    """``{"test/<name>": value}`` from a run's ``test_metrics.json`` (empty when it has none)."""
    path = run_folder / "test_metrics.json"
    if not path.is_file():
        return {}
    report = json.loads(path.read_text())
    values = {f"test/{k}": v for k, v in report.get("planning", {}).get("metrics", {}).items()}
    video = report.get("video", {})
    for name, column in VIDEO_METRICS.items():
        if video.get(name) is not None:
            values[column] = video[name]
    return {k: float(v) for k, v in values.items() if isinstance(v, (int, float))}


def run_notes(run: dict, run_folder: Path) -> str:
    """What a finished run is that its label does not say ("" when nothing): its Video DiT resolved
    to ``none`` though the row did not ask for none, or its feature source ran on random weights."""
    notes = []
    config_path = run_folder / "config.yaml"  # the run's own config, with `auto` already resolved
    model = (yaml.safe_load(config_path.read_text()) or {}).get("model", {}) if config_path.is_file() else {}
    model_args = model.get("init_args") or {}
    asked = str(run["params"].get("model.init_args.video_checkpoint", "auto"))
    if "video_checkpoint" in model_args and model_args.get("representation", "video") == "video":
        resolved = str(model_args["video_checkpoint"] or "none")
        if resolved == "none" and asked != "none":
            notes.append(f"video_checkpoint none (asked {asked}): untrained Video DiT")
    asked_init = run["params"].get("model.init_args.init_checkpoint")  # a row naming its Video DiT (training_strategy)
    if asked_init not in (None, "none") and "init_checkpoint" in model_args and str(model_args["init_checkpoint"] or "none") == "none":
        notes.append(f"init_checkpoint none (asked {asked_init}): not that stage's Video DiT")
    metrics_path = run_folder / "test_metrics.json"
    report = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    source = report.get("planning", {}).get("feature_source", {})
    if source.get("random_weights"):
        notes.append(f"random {source.get('representation', 'feature')} weights")
    return "; ".join(notes)


def metric_columns(metric: str, runs_metrics: list[dict[str, float]], requested: list[str] | None) -> list[str]:
    """The requested columns or the usual table's (planning or video, whichever the runs logged),
    with the sweep's own metric first unless it is one of them."""
    if requested:
        columns = list(requested)
        seen = set().union(*runs_metrics) if runs_metrics else set()
        for column in columns:
            if column not in seen:
                log.warning("sweep report: no run logged %s, so its column is n/a throughout (names are as logged, e.g. test/l2_uniad_3s)", column)
    else:
        seen = set().union(*runs_metrics) if runs_metrics else set()
        columns = [c for c in PLANNING_COLUMNS if c in seen] or [c for c in VIDEO_COLUMNS if c in seen]
    return columns if metric in columns else [metric, *columns]


def _cell(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def build_table(sweep_dir: Path, ledger: dict, metrics: list[str] | None = None) -> tuple[list[str], list[list]]:
    """Header and rows of the runs ``ledger`` lists: run, parameters, metrics (n/a unless the run's
    status is ok), notes (only when a run has some; see :func:`run_notes`), status, folder."""
    runs = ledger["runs"]
    # a run that did not finish shows no metrics, whatever its folder holds
    found = [logged_metrics(sweep_dir / run["folder"]) if run.get("status") == "ok" else {} for run in runs]
    columns = metric_columns(ledger["metric"]["name"], found, metrics)
    parameters = ledger["parameters"]
    notes = [run_notes(run, sweep_dir / run["folder"]) if run.get("status") == "ok" else "" for run in runs]
    with_notes = any(notes)
    header = ["run", *parameters, *columns, *(["notes"] if with_notes else []), "status", "folder"]
    rows = [[run["index"], *[run["params"].get(p) for p in parameters], *[values.get(c) for c in columns],
             *([note] if with_notes else []), run.get("status", "?"), run["folder"]]
            for run, values, note in zip(runs, found, notes)]  # fmt: skip
    return header, rows


def markdown(header: list[str], rows: list[list]) -> str:
    """A Markdown table; parameter columns are named by their last part (``denoise_step``)."""
    names = [name if name.startswith("test/") else name.rsplit(".", 1)[-1] for name in header]
    lines = ["| " + " | ".join(names) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cell(value) for value in row) + " |" for row in rows]
    return "\n".join(lines)


def bar_chart(title: str, labels: list[str], values: list[float | None], width: int = 720, bar_height: int = 28) -> np.ndarray:
    """A horizontal bar chart (H, W, 3) uint8 RGB: one bar per run, its value written beside it."""
    margin, label_width = 10, 260
    height = 40 + bar_height * max(1, len(labels)) + margin
    image = np.full((height, width, 3), 255, np.uint8)
    cv2.putText(image, title, (margin, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    finite = [v for v in values if v is not None and math.isfinite(v)]
    scale = max((abs(v) for v in finite), default=1.0) or 1.0
    span = width - label_width - 90
    for row, (label, value) in enumerate(zip(labels, values)):
        top = 40 + row * bar_height
        cv2.putText(image, label[:34], (margin, top + bar_height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        if value is None or not math.isfinite(value):
            text, length = "n/a", 0
        else:
            text, length = f"{value:.4g}", int(span * abs(value) / scale)
            cv2.rectangle(image, (label_width, top + 4), (label_width + max(length, 1), top + bar_height - 4), (66, 120, 200), -1)
        cv2.putText(image, text, (label_width + length + 6, top + bar_height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)  # fmt: skip
    return image


def constants_line(ledger: dict) -> str:
    """``constant: sampling_steps=10, sampling_schedule=linear_quadratic``: the parameters every run
    of the spec shares (the ledger's ``parameters`` less its ``varying``; "" for ledgers written
    before ``varying`` was recorded, whose tables keep every parameter's column)."""
    varying = ledger.get("varying", ledger["parameters"])
    constant = [p for p in ledger["parameters"] if p not in varying]
    values = {p: ledger["runs"][0]["params"].get(p) for p in constant} if ledger["runs"] else {}
    return ("constant: " + ", ".join(f"{p.rsplit('.', 1)[-1]}={short_value(v)}" for p, v in values.items())) if values else ""


def write_sweep_report(sweep_dir: str | Path, metrics: list[str] | None = None) -> tuple[str, dict[str, Path]]:
    """Write ``report.md``, ``report.csv`` and ``report.png`` into ``sweep_dir``; the Markdown and the
    paths. The CSV has a column per parameter; the Markdown and the chart's labels only the
    parameters that vary, the constant ones said once above the table (:func:`constants_line`)."""
    sweep_dir = Path(sweep_dir)
    ledger = read_ledger(sweep_dir)
    header, rows = build_table(sweep_dir, ledger, metrics)
    varying = ledger.get("varying", ledger["parameters"])
    keep = [i for i, name in enumerate(header) if name not in ledger["parameters"] or name in varying]
    constants = constants_line(ledger)
    text = (constants + "\n\n" if constants else "") + markdown([header[i] for i in keep], [[row[i] for i in keep] for row in rows])
    paths = {"markdown": sweep_dir / "report.md", "csv": sweep_dir / "report.csv", "png": sweep_dir / "report.png"}
    paths["markdown"].write_text(text + "\n")
    with open(paths["csv"], "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows([["" if v is None else v for v in row] for row in rows])
    parameters = ledger["parameters"]
    labels = [", ".join(f"{p.rsplit('.', 1)[-1]}={short_value(row[1 + i])}" for i, p in enumerate(parameters) if p in varying)
              or f"run {row[0]}" for row in rows]  # fmt: skip
    metric_count = len(header) - len(parameters) - 3 - ("notes" in header)
    panels = [bar_chart(header[1 + len(parameters) + m], labels, [row[1 + len(parameters) + m] for row in rows])
              for m in range(min(metric_count, 3))]  # fmt: skip
    cv2.imwrite(str(paths["png"]), cv2.cvtColor(np.concatenate(panels, axis=0), cv2.COLOR_RGB2BGR))
    return text, paths
