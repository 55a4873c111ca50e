"""The JSON file that ``drivelaw test`` reports write: one file, one section per report."""

from __future__ import annotations

import json
from pathlib import Path

import lightning as L


def write_report(trainer: L.Trainer, output: str | None, section: str, payload: dict) -> Path:
    """Merge ``payload`` under ``section`` into the JSON report (planning and video share one file)."""
    path = Path(output) if output else Path(trainer.default_root_dir) / "test_metrics.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    report = json.loads(path.read_text()) if path.is_file() else {}
    report[section] = payload
    path.write_text(json.dumps(report, indent=1))
    return path
