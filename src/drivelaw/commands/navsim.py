"""``drivelaw navsim plan``: plans for every token of a NAVSIM scene filter, in drivelaw's environment.

The route for a NAVSIM environment apart from drivelaw's (README, "NAVSIM"): this command reads the
OpenScene logs and front-camera images, plans each token with the planner checkpoint exactly as
:class:`~drivelaw.integrations.navsim.DriveLawAgent` does inside NAVSIM, and writes ``plans.json``
(:func:`~drivelaw.integrations.navsim.export_plans_json`), which ``scripts/navsim_submission.py``
turns into the submission pickle in NAVSIM's environment. Batched, with a progress bar, and
resumable: the plans already in ``--out`` are kept and their tokens not read again; the file is
rewritten atomically after every batch. The file records what made its plans (the checkpoint's path
and fingerprint, ``--official-sampling``, the seed, the camera): a rerun with another checkpoint or
other settings is refused, and ``--overwrite`` starts the file afresh. Action noise is drawn per token (keyed), so a plan does not
depend on the batch size or on what was planned before; ``--official-sampling`` instead plans one
token at a time with the official code's draws (imported official weights).
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

from tqdm.auto import tqdm

PLAN_DESCRIPTION = (
    "Plan every token of a NAVSIM scene filter (e.g. navtest.yaml) with a drivelaw planner checkpoint and write "
    "plans.json for scripts/navsim_submission.py. Reads navsim_logs/<split>/*.pkl and sensor_blobs/<split>/."
)


def _parser() -> argparse.ArgumentParser:
    from drivelaw.data.convert.navsim import TRUST_HELP

    parser = argparse.ArgumentParser(prog="drivelaw navsim", description="NAVSIM tools.")
    commands = parser.add_subparsers(dest="command", required=True)
    plan = commands.add_parser("plan", help="plans.json for the tokens of a scene filter", description=PLAN_DESCRIPTION)
    plan.add_argument("--ckpt", required=True, help="drivelaw planner checkpoint (.ckpt, or an FSDP2 checkpoint folder)")
    plan.add_argument("--logs", required=True, type=Path, help="folder of OpenScene log pickles, e.g. $OPENSCENE_DATA_ROOT/navsim_logs/test")
    plan.add_argument("--sensors", required=True, type=Path, help="matching sensor folder, e.g. $OPENSCENE_DATA_ROOT/sensor_blobs/test")
    plan.add_argument("--scene-filter", type=Path, help="NAVSIM scene filter YAML (navtest.yaml); without: every frame with 4 history frames")
    plan.add_argument("--out", required=True, type=Path,
                      help="plans.json to write (its plans are kept, resumable, if the same checkpoint and settings made them)")
    plan.add_argument("--overwrite", action="store_true", help="drop the plans already in --out (made by another checkpoint or settings)")
    plan.add_argument("--trust-pickle", action="store_true", help=TRUST_HELP)
    plan.add_argument("--batch-size", type=int, default=16, help="tokens planned at once (default 16)")
    plan.add_argument("--device", help="cuda, cpu, ... (default: cuda when available)")
    plan.add_argument("--camera", default="cam_f0", help="the camera the planner sees (default cam_f0)")
    plan.add_argument("--width", type=int, help="history frame width (px); default: the planning view the checkpoint records")
    plan.add_argument("--height", type=int, help="history frame height (px); default: the planning view the checkpoint records")
    plan.add_argument("--vae", help="VAE folder of the training run, when the one the checkpoint names is not on this machine")
    plan.add_argument("--pretrained", help="pretrained LTX-Video folder (for imported official weights: DriveLaW-Video), when the one "
                      "the checkpoint names is not on this machine")
    plan.add_argument("--official-sampling", action="store_true",
                      help="the official code's random draws and prompt encoding (imported official weights; one token at a time, "
                           "its seed 42 for every token, as its agent plans)")
    return parser


def navsim_main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    return plan_main(args)


def plan_main(args: argparse.Namespace) -> int:
    from drivelaw.data.convert.common import DatasetError
    from drivelaw.data.convert.navsim import read_scene_filter

    if args.batch_size < 1:
        return _fail(f"--batch-size must be at least 1, got {args.batch_size}")
    for flag, folder in (("--logs", args.logs), ("--sensors", args.sensors)):
        if not folder.is_dir():
            return _fail(f"{flag} {folder} is not a folder")
    if not any(args.logs.glob("*.pkl")):
        return _fail(f"--logs {args.logs} holds no <log_name>.pkl: pass a split folder of navsim_logs, e.g. navsim_logs/test")
    if not args.trust_pickle:
        return _fail(
            f"the NAVSIM logs under {args.logs} are Python pickles, and unpickling runs any code stored in them: pass "
            "--trust-pickle only for files downloaded from the official OpenScene / NAVSIM source"
        )
    tokens, log_names = None, None
    if args.scene_filter is not None:
        try:
            tokens, log_names, _ = read_scene_filter(args.scene_filter)
        except (DatasetError, OSError) as error:
            return _fail(str(error))
    try:
        plans, skipped = plan_tokens(args, tokens, log_names)
    except (ValueError, FileNotFoundError) as error:
        return _fail(str(error))
    print(f"navsim plan: {len(plans)} plans in {args.out}, {len(skipped)} tokens skipped")
    for token, reason in list(skipped.items())[:10]:
        print(f"  skipped {token}: {reason}")
    return 1 if skipped else 0


def plan_tokens(args: argparse.Namespace, tokens: list[str] | None, log_names: set[str] | None) -> tuple[dict, dict]:
    """Plan the tokens not yet in ``args.out``; returns ``({token: (8, 3)}, {token: reason skipped})``."""
    import torch

    from drivelaw.integrations.navsim import (
        DriveLawAgent,
        agent_input_features,
        export_plans_json,
        features_to_batch,
        load_plans_json,
        load_plans_run,
    )
    from drivelaw.integrations.navsim_logs import scene_agent_inputs

    official = {"official_sampling": True, "seed": 42} if args.official_sampling else {}
    agent = DriveLawAgent(args.ckpt, camera=args.camera, width=args.width, height=args.height, device=args.device, vae=args.vae,
                          pretrained=args.pretrained, **official)  # fmt: skip
    run = {"checkpoint": str(Path(agent.checkpoint_path).resolve()), "checkpoint_fingerprint": file_fingerprint(agent.checkpoint_path),
           "official_sampling": agent.official_sampling, "seed": agent.seed, "camera": agent.camera}  # fmt: skip
    plans = {} if args.overwrite or not args.out.is_file() else load_plans_json(args.out)
    if plans:
        check_same_run(load_plans_run(args.out), run, args.out)
    batch_size = 1 if args.official_sampling else args.batch_size  # the official draws are per call: one token each
    agent.initialize()  # loads the planner and checks its frames and poses against NAVSIM's
    total = None if tokens is None else len(set(tokens) - plans.keys())
    skipped: dict[str, str] = {}
    pending: list[tuple[str, dict]] = []

    def flush() -> None:
        stacked = {name: torch.stack([f[name] for _, f in pending]).to(agent.device_name) for name in pending[0][1]}
        if agent.official_sampling:
            poses = agent.forward(stacked)["trajectory"].cpu().numpy()  # (1, 8, 3)
        else:
            batch = features_to_batch(stacked, agent.history_rate_hz)
            batch["key"] = [token for token, _ in pending]  # noise per token: independent of the batch
            poses = agent.planner.plan(batch).float().cpu().numpy()  # (B, 8, 3)
        plans.update({token: pose for (token, _), pose in zip(pending, poses)})
        export_plans_json(plans, args.out, run)
        pending.clear()

    scenes = scene_agent_inputs(args.logs, args.sensors, tokens, log_names, agent.history_frames, agent.camera, skip_tokens=set(plans))
    with tqdm(scenes, total=total, desc="navsim plan", unit="token", disable=None) as progress:
        for token, scene in progress:
            if isinstance(scene, str):
                skipped[token] = scene
                continue
            features = agent_input_features(scene, agent.width, agent.height, agent.camera, agent.history_frames, agent.official_sampling)
            pending.append((token, features))
            if len(pending) == batch_size:
                flush()
        if pending:
            flush()
    if not plans and (args.overwrite or not args.out.is_file()):
        export_plans_json(plans, args.out, run)
    return plans, skipped


RUN_SETTINGS = ("checkpoint_fingerprint", "official_sampling", "seed", "camera")
"""Fields of a plans file's ``run`` record that must match for its plans to be kept (not the path:
the same file may have moved)."""


def file_fingerprint(path: str | Path, head_bytes: int = 1 << 20) -> str:
    """``<size in bytes>:<sha256 of the first MiB, 16 hex digits>``: cheap, and it survives a copy."""
    path = Path(path)
    with path.open("rb") as file:
        digest = hashlib.sha256(file.read(head_bytes)).hexdigest()[:16]
    return f"{path.stat().st_size}:{digest}"


def check_same_run(found: dict | None, run: dict, out: Path) -> None:
    """Refuse to add plans to ``out`` when another checkpoint or other settings made the ones in it."""
    if found is None:
        raise ValueError(f"{out} holds plans with no record of the checkpoint or settings that made them (an older drivelaw); "
                         "pass --overwrite to plan every token again, or choose another --out")
    differ = [f"{name} {found.get(name)!r} (now {run[name]!r})" for name in RUN_SETTINGS if found.get(name) != run[name]]
    if differ:
        raise ValueError(f"{out} holds plans made with another checkpoint or settings: {'; '.join(differ)}; made from "
                         f"{found.get('checkpoint')}. Pass --overwrite to plan every token again, or choose another --out")


def _fail(message: str) -> int:
    print(f"drivelaw navsim plan: {message}", file=sys.stderr)
    return 2
