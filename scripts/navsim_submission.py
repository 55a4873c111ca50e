"""Turn drivelaw's per-token plans (JSON) into NAVSIM's leaderboard submission pickle.

Run it in NAVSIM's own environment (Python 3.9, numpy 1.23, navsim installed); it needs nothing of
drivelaw, only the standard library, numpy and navsim:

    python scripts/navsim_submission.py plans.json --output submission.pkl \\
        --team-name "<a href=https://github.com/...>DriveLaW</a>" --authors "A. Author" \\
        --email a@b.c --institution "Lab" --country "Country"

``plans.json`` comes from ``drivelaw.integrations.navsim.export_plans_json``: ``{"format":
"drivelaw.navsim_plans/1", "frame": "current ego frame", "dt_s": 0.5, "num_poses": 8, "plans":
{token: [[x, y, heading] x 8]}}``, x forward and y left in metres, heading in radians.

The pickle is what navsim's ``run_create_submission_pickle.py`` writes: ``team_name``,
``authors``, ``email``, ``institution``, ``country / region`` and ``predictions = [{token:
Trajectory}]`` (NAVSIM v1.1, the navtest PDMS leaderboard). With ``--second-stage plans2.json``
(the second-stage tokens of a v2.x two-stage split) it writes ``first_stage_predictions`` and
``second_stage_predictions`` instead. Each ``Trajectory`` carries NAVSIM's default sampling
(4 s at 0.5 s), which the plans must match.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pickle
from pathlib import Path

import numpy as np
from navsim.common.dataclasses import Trajectory

PLANS_FORMAT = "drivelaw.navsim_plans/1"
PLAN_FRAME = "current ego frame"


def default_sampling():
    """``Trajectory``'s default ``TrajectorySampling`` (so nuplan need not be imported here)."""
    field = next(f for f in dataclasses.fields(Trajectory) if f.name == "trajectory_sampling")
    return field.default


def read_plans(path: Path, sampling) -> dict:
    """``{token: Trajectory}`` from a drivelaw plans file, checked against ``sampling``."""
    document = json.loads(Path(path).read_text())
    if document.get("format") != PLANS_FORMAT or document.get("frame") != PLAN_FRAME:
        raise SystemExit(f"{path}: not a drivelaw plans file (format {document.get('format')!r}, frame {document.get('frame')!r})")
    num_poses, interval_s = int(sampling.num_poses), float(sampling.interval_length)
    if document.get("num_poses") != num_poses or not math.isclose(float(document.get("dt_s", -1)), interval_s):
        raise SystemExit(
            f"{path}: {document.get('num_poses')} poses at {document.get('dt_s')} s; NAVSIM's sampling is "
            f"{num_poses} poses at {interval_s} s"
        )
    trajectories = {}
    for token, poses in document["plans"].items():
        array = np.asarray(poses, dtype=np.float32)
        if array.shape != (num_poses, 3) or not np.isfinite(array).all():
            raise SystemExit(f"{path}: plan of token {token!r} has shape {array.shape} or non-finite values; expected ({num_poses}, 3)")
        trajectories[token] = Trajectory(array, sampling)
    return trajectories


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("plans", type=Path, help="drivelaw plans JSON (first stage, or the only stage)")
    parser.add_argument("--second-stage", type=Path, default=None, help="plans JSON of a v2.x two-stage split's second stage")
    parser.add_argument("--output", type=Path, default=Path("submission.pkl"))
    parser.add_argument("--team-name", required=True, help="leaderboard 2024 asks for '<a href=repo-url>Method</a>'")
    parser.add_argument("--authors", required=True)
    parser.add_argument("--email", required=True)
    parser.add_argument("--institution", required=True)
    parser.add_argument("--country", required=True, help="country or region")
    args = parser.parse_args(argv)

    sampling = default_sampling()
    submission = {
        "team_name": args.team_name,
        "authors": args.authors,
        "email": args.email,
        "institution": args.institution,
        "country / region": args.country,
    }
    first = read_plans(args.plans, sampling)
    if args.second_stage is None:
        submission["predictions"] = [first]
        counts = f"{len(first)} tokens"
    else:
        second = read_plans(args.second_stage, sampling)
        submission["first_stage_predictions"] = [first]
        submission["second_stage_predictions"] = [second]
        counts = f"{len(first)} first-stage and {len(second)} second-stage tokens"
    args.output.parent.mkdir(parents=True, exist_ok=True)
    with args.output.open("wb") as file:
        pickle.dump(submission, file)
    print(f"wrote {args.output}: {counts}")
    return args.output


if __name__ == "__main__":
    main()
