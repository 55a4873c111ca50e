"""Where does the chain lose the scene? A fast in-memory stage-3 loop on cached feature shards.

Reads the shards that ``drivelaw cache-features`` wrote (README, "Then plan on that world model")
into memory and trains, with the recipe of ``configs/tiny_planner.yaml`` (AdamW lr 1e-3, weight
decay 1e-5, a cosine to 1e-5, batch 32, clipping at 1, deterministic plans), one of:

- ``planner``: the tiny Action DiT on the cached Video DiT features (what ``drivelaw fit`` trains);
- ``latents``: the same planner on the VAE latents of the history frames (no Video DiT);
- ``pixels``: the same planner on raw 16x16 patches of the history frames (no VAE: the control);
- ``mlp``: the ego-status MLP (NAVSIM's baseline, L1 loss; ``--loss l2`` for MSE);
- ``oracle``: the ego-status MLP with the true event kinds of each clip's future added to its input;
- ``oracle_onset``: the same with each kind's onset time as well (``--clips``; the clips' ``json``
  events): what reading every event exactly, and when it starts, is worth.

and prints L2 at 1 / 2 / 3 s on the test shards, on the eyes-needed / no-event subsets, per event
kind, L2 at 3 s on as many training samples (what was fitted, against what generalized), and for
planners the paired derangement penalty at 3 s (i -> i + 1) with its standard error::

    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind planner --steps 2000
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind planner --steps 8000 --feature-dropout 0.3
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind mlp --steps 16000
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind mlp --standardize-ego
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind planner --blank-features
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind mlp --standardize-ego --residual ca
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind planner --plan-samples 16
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind planner --plan-samples 32 --plan-reduce mean
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind planner --action-steps 1 5 20
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind planner --batch-size 128 --width 256
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind planner --residual mlp
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind pixels \\
        --clips "$DRIVELAW_CACHE/synthetic/train-*" "$DRIVELAW_CACHE/synthetic/test-*"
    python scripts/feature_shard_loop.py --features outputs/tiny/features --kind latents --clips ... --vae DIR

``--clips`` names the synthetic shard folders of the train and test clips (for ``pixels`` and
``latents``: their first ``history`` frames are decoded from the mp4s). The numbers in docs/tiny_chain.md
(section 2) that name this script came from it; its planner is the CLI's recipe
in another data order and noise stream (1.352 m at 3 s here, 1.366-1.402 m through the CLI).
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import time

import numpy as np
import torch

from drivelaw.data.features import FeatureView
from drivelaw.data.pipeline import read_shard
from drivelaw.data.synth.events import EVENT_KINDS
from drivelaw.data.video_codec import decode_mp4
from drivelaw.models.ego_prior import kinematic_plan

POSE_OF = {"1s": 1, "2s": 3, "3s": 5}  # pose index of each horizon (8 poses at 0.5 s)


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--features", required=True, help="folder of {train,test}-features-*.tar from drivelaw cache-features")
    p.add_argument("--kind", choices=("planner", "latents", "pixels", "mlp", "oracle", "oracle_onset"), default="planner")
    p.add_argument("--clips", nargs=2, metavar=("TRAIN_DIR", "TEST_DIR"), help="synthetic shard folders (pixels, latents)")
    p.add_argument("--vae", help="VAE folder for --kind latents")
    p.add_argument("--history", type=int, default=4, help="history frames of each example (the anchor's and before)")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--loss", choices=("l1", "l2"), default="l1", help="loss of the MLP kinds")
    p.add_argument("--feature-dropout", type=float, default=0.0, help="the planner's feature_dropout (planner kinds)")
    p.add_argument("--dropout", type=float, default=0.0, help="the Action DiT's attention and MLP dropout (planner kinds)")
    p.add_argument("--seed", type=int, default=0, help="initialization, data order and flow noise")
    p.add_argument("--standardize-ego", action="store_true",
                   help="standardize velocity and acceleration by their training mean and std (command one-hot as is)")
    p.add_argument("--residual", choices=("cv", "ca", "mlp"),
                   help="learn the trajectory minus the constant-velocity (cv) or constant-deceleration-to-a-stop (ca) one "
                        "(from ego status), or minus the plan of the planner's EgoPrior trained alone first (mlp: the ca plan plus "
                        "an ego-status MLP on standardized ego status, the 1.198 m baseline); add it back to the plan")
    p.add_argument("--plan-samples", type=int, default=1,
                   help="planner kinds: plan K times from unit noise and take the per-coordinate median (1: the noise's mean)")
    p.add_argument("--action-steps", type=int, nargs="+", default=[5],
                   help="planner kinds: Euler steps of each evaluation (one report per value; 1 step from the noise's mean "
                        "is the flow's conditional mean, if the flow were learned exactly at t = 1)")
    p.add_argument("--plan-reduce", choices=("median", "mean"), default="median",
                   help="how --plan-samples K plans become one: per-coordinate median, or mean (the flow's expected plan)")
    p.add_argument("--width", type=int, help="planner kinds: the Action DiT's width (default: the tiny preset's)")
    p.add_argument("--ego-prior", action="store_true",
                   help="planner kinds: ChainedPlanner(ego_prior=True), the ego prior trained jointly with the flow on its residual")
    p.add_argument("--blank-features", action="store_true", help="planner kinds on all-zero features: ego status only")
    p.add_argument("--threads", type=int, default=2)
    return p.parse_args()


def shard_samples(pattern: str):
    """Raw samples of every tar matching ``pattern``; a damaged shard stops the run, naming it."""
    paths = sorted(glob.glob(pattern))
    if not paths:
        raise SystemExit(f"no shards match {pattern}")
    for path in paths:
        for sample, failure in read_shard(path):
            if failure is not None:
                raise SystemExit(f"{path}: {failure}")
            yield sample


def read_feature_shards(pattern: str) -> dict:
    """``features (N, L, T, C)``, ``ego_status``, ``trajectory`` and the future ``events`` of every sample,
    through the feature view ``drivelaw fit`` reads them with."""
    view = FeatureView(train=True)
    examples = sorted((view(sample) for sample in shard_samples(pattern)), key=lambda example: example["key"])
    return {
        "key": [e["key"] for e in examples],
        "features": torch.stack([torch.stack(e["features"]) for e in examples]).float(),
        "ego_status": torch.stack([e["ego_status"] for e in examples]),
        "trajectory": torch.stack([e["trajectory"] for e in examples]),
        "events": [set(filter(None, e["events"].split(","))) for e in examples],
    }


def clip_and_anchor(key: str) -> tuple[str, int]:
    """The clip key and anchor frame of a feature sample's key (the inverse of ``drivelaw.data.features.feature_key``)."""
    clip, anchor = key.rsplit("-a", 1)
    return clip, int(anchor)


def read_history_frames(folder: str, keys: list[str], history: int) -> torch.Tensor:
    """The first ``history`` frames of each sample's clip ``(N, 3, T, H, W)`` in [-1, 1] (one anchor per clip)."""
    frames = {sample["__key__"]: decode_mp4(sample["mp4"], stop_after=history)[:history] for sample in shard_samples(f"{folder}/*.tar")}
    clips = np.stack([frames[clip_and_anchor(key)[0]] for key in keys])  # (N, T, H, W, 3)
    return torch.from_numpy(clips).permute(0, 4, 1, 2, 3).float() / 127.5 - 1


def future_onsets(folder: str, keys: list[str], horizon_s: float = 4.0) -> torch.Tensor:
    """Per sample and event kind: (happens in the ``horizon_s`` after the anchor, its first onset
    after the anchor / ``horizon_s``) ``(N, 2K)``; the anchor is the key's ``-a<frame>`` at the clip's fps."""
    clips = {sample["__key__"]: json.loads(sample["json"]) for sample in shard_samples(f"{folder}/*.tar")}
    rows = []
    for key in keys:
        clip, anchor_frame = clip_and_anchor(key)
        anchor_s = anchor_frame / clips[clip]["fps"]
        row = [0.0, 1.0] * len(EVENT_KINDS)
        for event in clips[clip]["events"]:
            delay = event["t0"] - anchor_s
            index = EVENT_KINDS.index(event["kind"])
            if 0 < delay <= horizon_s and row[2 * index] == 0.0:
                row[2 * index:2 * index + 2] = [1.0, delay / horizon_s]
        rows.append(row)
    return torch.tensor(rows)


def vae_latent_tokens(vae_folder: str, history: torch.Tensor) -> torch.Tensor:
    """History frames encoded one at a time by the VAE, as tokens ``(N, 1, T*h*w, C)``."""
    from drivelaw.models.build import build_video_models
    from drivelaw.models.video_features import VideoDiTFeatures

    models = build_video_models("tiny", None, seed=0, vae=vae_folder)
    source = VideoDiTFeatures(models.vae, models.dit, models.text, None, 1, 30)
    with torch.no_grad():
        latents = torch.cat([source.encode_history(history[i:i + 64]) for i in range(0, len(history), 64)])  # (N, C, T, h, w)
    return latents.flatten(2).transpose(1, 2)[:, None]


def standardize_ego_status(train: dict, test: dict) -> None:
    """Velocity and acceleration (the first 4 numbers) standardized by the training split's moments, in place."""
    continuous = train["ego_status"][:, :4]
    mean, std = continuous.mean(0), continuous.std(0).clamp_min(1e-3)
    for split in (train, test):
        split["ego_status"] = torch.cat([(split["ego_status"][:, :4] - mean) / std, split["ego_status"][:, 4:]], -1)


def kinematic_prior(ego_status: torch.Tensor, horizon: int, decelerate: bool) -> torch.Tensor:
    """The ego's poses ``(N, H, 3)`` at its present velocity (the ego prior's ``kinematic_plan``); with
    ``decelerate``, a present braking is kept until the ego stops."""
    if not decelerate:
        ego_status = torch.cat([ego_status[:, :2], torch.zeros_like(ego_status[:, 2:4]), ego_status[:, 4:]], -1)
    return kinematic_plan(ego_status, horizon, dt=0.5)


def ego_prior_plans(train: dict, test: dict, steps: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Plans ``(N, H, 3)`` for both splits of the planner's :class:`~drivelaw.models.ego_prior.EgoPrior`
    (constant deceleration + an ego-status MLP on standardized ego status, L1) trained alone for
    ``steps`` at batch 32."""
    from drivelaw.models.ego_prior import EgoPrior

    torch.manual_seed(seed)
    prior = EgoPrior().fit(train["ego_status"])
    optimizer = torch.optim.AdamW(prior.parameters(), lr=1e-3, weight_decay=1e-5)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=steps, eta_min=1e-5)
    generator = torch.Generator().manual_seed(2000 + seed)
    for _ in range(steps):
        rows = torch.randint(len(train["trajectory"]), (32,), generator=generator)
        loss = prior.loss({"ego_status": train["ego_status"][rows], "trajectory": train["trajectory"][rows]})
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
    with torch.no_grad():
        return prior(train["ego_status"]), prior(test["ego_status"])


def levels(features: torch.Tensor) -> list[torch.Tensor]:
    return list(features.unbind(1))  # L x (N, T, C)


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    from drivelaw.lit.planner import ChainedPlanner
    from drivelaw.models.action_dit import build_action_dit
    from drivelaw.models.baselines import EgoStatusMLP
    from drivelaw.models.feature_norm import FeatureNormalizer
    from drivelaw.models.pixel_features import PixelPatchFeatures
    from drivelaw.models.planning_policy import euler_plan

    train, test = (read_feature_shards(f"{args.features}/{split}-features-*.tar") for split in ("train", "test"))
    if args.kind in ("pixels", "latents"):
        if not args.clips or (args.kind == "latents" and not args.vae):
            raise SystemExit(f"--kind {args.kind} needs --clips TRAIN_DIR TEST_DIR" + (" and --vae DIR" if args.kind == "latents" else ""))
        for split, folder in zip((train, test), args.clips):
            history = read_history_frames(folder, split["key"], args.history)
            split["features"] = PixelPatchFeatures()(history)[0][:, None] if args.kind == "pixels" else vae_latent_tokens(args.vae, history)

    if args.kind == "oracle_onset":
        if not args.clips:
            raise SystemExit("--kind oracle_onset needs --clips TRAIN_DIR TEST_DIR (the clips' json events)")
        for split, folder in zip((train, test), args.clips):
            split["onsets"] = future_onsets(folder, split["key"])

    if args.residual:
        if args.residual == "mlp":
            train["prior"], test["prior"] = ego_prior_plans(train, test, args.steps, args.seed)
            alone = (test["prior"][:, 5, :2] - test["trajectory"][:, 5, :2]).norm(dim=-1).mean()
            print(f"the ego-status MLP's plan alone (the prior): L2 3 s {alone:.3f} m on the test split")
        else:
            for split in (train, test):
                split["prior"] = kinematic_prior(split["ego_status"], split["trajectory"].shape[1], args.residual == "ca")
        for split in (train, test):
            split["truth"] = split["trajectory"]
            split["trajectory"] = split["trajectory"] - split["prior"]
    if args.standardize_ego:
        standardize_ego_status(train, test)
    if args.blank_features:
        for split in (train, test):
            split["features"] = torch.zeros_like(split["features"][:, :, :4])  # 4 tokens of zeros per level

    flow = args.kind in ("planner", "latents", "pixels")
    torch.manual_seed(args.seed)
    if flow:
        model = ChainedPlanner(preset="tiny", video_mode="frozen", feature_norm=True, feature_tokens="history", action_noise_scale=0.0,
                               feature_dropout=args.feature_dropout, ego_prior=args.ego_prior, seed=args.seed)
        dims = tuple(train["features"].shape[-1] for _ in range(train["features"].shape[1]))
        model.action_dit = build_action_dit("tiny", feature_dims=dims, dropout=args.dropout,
                                            **({"width": args.width} if args.width else {}))
        model.feature_normalizer = FeatureNormalizer(len(dims))
        model.fit_plan_statistics({"trajectory": train["trajectory"], "ego_status": train["ego_status"]})
        model.feature_normalizer.fit_moments(FeatureNormalizer.summed_moments([levels(train["features"])]))
        parameters = list(model.action_dit.parameters()) + (list(model.ego_prior.parameters()) if model.ego_prior else [])
    else:
        extra = {"oracle": len(EVENT_KINDS), "oracle_onset": 2 * len(EVENT_KINDS)}.get(args.kind, 0)
        model = EgoStatusMLP(input_dim=8 + extra, loss=args.loss)
        parameters = list(model.parameters())

    def mlp_input(split: dict, rows) -> torch.Tensor:
        ego = split["ego_status"][rows]
        if args.kind == "oracle_onset":
            return torch.cat([ego, split["onsets"][rows]], -1)
        if args.kind != "oracle":
            return ego
        events = [split["events"][i] for i in torch.arange(len(split["key"]))[rows].tolist()]
        return torch.cat([ego, torch.tensor([[float(k in e) for k in EVENT_KINDS] for e in events])], -1)

    optimizer = torch.optim.AdamW(parameters, lr=args.lr, weight_decay=1e-5)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=args.steps, eta_min=1e-5)
    generator = torch.Generator().manual_seed(1000 + args.seed)
    order, position, start = torch.randperm(len(train["key"]), generator=generator), 0, time.time()
    for step in range(args.steps):
        if position + args.batch_size > len(order):
            order, position = torch.randperm(len(train["key"]), generator=generator), 0
        rows = order[position:position + args.batch_size]
        position += args.batch_size
        if flow:  # the planner's own flow-matching loss, its noise from this loop's generator
            batch = {"trajectory": train["trajectory"][rows], "ego_status": train["ego_status"][rows]}
            loss = model.action_loss(batch, levels(train["features"][rows]), generator)
        else:
            loss = model.loss({"ego_status": mlp_input(train, rows), "trajectory": train["trajectory"][rows]})
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(parameters, 1.0)
        optimizer.step()
        schedule.step()
        if step % 1000 == 0:
            print(f"step {step} loss {loss.item():.4f} {time.time() - start:.0f}s", flush=True)

    model.eval()

    @torch.no_grad()
    def offsets(features: list[torch.Tensor], split: dict | None = None) -> torch.Tensor:
        """Plan minus truth, x and y (m, the anchor's ego frame) of every plan of ``split`` (default: the
        test split) at every pose ``(N, H, 2)``."""
        split = test if split is None else split
        if flow:
            if args.plan_samples > 1:
                draws = torch.Generator().manual_seed(7)
                plans = [euler_plan(model.action_dit, model.normalizer, model.scene_features(features), split["ego_status"],
                                    model.hparams.action_steps, 1.0, generator=draws, ego_prior=model.ego_prior)
                         for _ in range(args.plan_samples)]
                plans = torch.stack(plans)
                plan = plans.median(0).values if args.plan_reduce == "median" else plans.mean(0)
            else:
                plan = model.plan({"ego_status": split["ego_status"], "key": split["key"]}, features=features)
        else:
            plan = model(mlp_input(split, slice(None)))
        if args.residual:
            return (plan + split["prior"])[..., :2] - split["truth"][..., :2]
        return plan[..., :2] - split["trajectory"][..., :2]

    def errors(features: list[torch.Tensor]) -> torch.Tensor:
        """L2 (m) of every test plan at every pose ``(N, H)``."""
        return offsets(features).norm(dim=-1)

    seen = {name: value[:len(test["key"])] for name, value in train.items()}  # as many training samples as test ones

    def report(label: str) -> None:
        offset = offsets(levels(test["features"]))
        error = offset.norm(dim=-1)
        eyes = torch.tensor([bool(e) for e in test["events"]])
        print(f"{label}: L2 " + " / ".join(f"{error[:, i].mean():.3f}" for i in POSE_OF.values())
              + f" m at 1 / 2 / 3 s; eyes needed {error[eyes, 5].mean():.3f} ({int(eyes.sum())}), no event {error[~eyes, 5].mean():.3f}")
        fitted = offsets(levels(seen["features"]), seen).norm(dim=-1)[:, 5].mean()
        print(f"  on {len(seen['key'])} training samples: L2 3 s {fitted:.3f} m (the gap to the test split is what did not generalize)")
        print(f"  at 3 s: |along| {offset[:, 5, 0].abs().mean():.3f} m, |across| {offset[:, 5, 1].abs().mean():.3f} m (ego frame)")
        for kind in EVENT_KINDS:
            rows = torch.tensor([kind in e for e in test["events"]])
            if rows.any():
                print(f"  {kind:15s} {int(rows.sum()):4d} clips  L2 3 s {error[rows, 5].mean():.3f}")
        if flow:
            deranged = torch.roll(test["features"], 1, dims=0)
            penalty = errors(levels(deranged))[:, 5] - error[:, 5]
            print(f"  derangement penalty at 3 s {penalty.mean():+.3f} +- {penalty.std() / math.sqrt(len(penalty)):.3f} m")

    if not flow:
        report(f"{args.kind}, {args.steps} steps")
    for action_steps in args.action_steps if flow else ():
        model.hparams.action_steps = action_steps
        report(f"{args.kind}, {args.steps} steps, {action_steps} Euler steps")

if __name__ == "__main__":
    main()
