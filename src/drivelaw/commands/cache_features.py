"""``drivelaw cache-features``: the planner's frozen Video DiT features, once, into feature shards.

With ``video_mode: frozen`` the Video DiT's features of a planning example never change, and the
DiT (with the VAE and T5) is most of a stage-3 step. This command computes them once::

    drivelaw cache-features --config configs/stage3.yaml --config configs/ablations/video_mode_frozen.yaml \\
        [--config configs/tiny.yaml ...] --out features/ [--split train|val|test] \\
        [--dtype float16|bfloat16|float32] [--blocks 0,4,8] [--pool 2] [--samples-per-shard 100] \\
        [--anchors first|all] \\
        [--overwrite] [--model.init_args.denoise_step=5 --data.init_args.train_shards='[...]' --trainer.devices=8 ...]

Model and data come from the same LightningCLI YAMLs a run trains with (``model`` must be a
``ChainedPlanner``, ``data`` a ``PlanningDataModule``; a synthetic source is generated first, as
in training). ``--blocks`` and ``--pool`` set ``model.init_args.feature_blocks`` /
``feature_pool``, so the cache holds only those blocks, average-pooled; further ``--model.*``,
``--data.*`` and ``--trainer.*`` arguments override the configs like in ``drivelaw fit``
(``trainer.logger`` is turned off, prediction writers of the config are dropped). All 28 blocks
of the paper preset at 1024x512 are about 0.7 GB per sample in 16 bits: the run prints the bytes
per sample and the projected size of the split after the first batch
(``--trainer.limit_predict_batches=1`` stops there).

``trainer.predict`` runs over ``--split`` in the deterministic planning view (the first anchor of
each clip, or with ``--anchors all`` every valid anchor, the clip decoded once for all of them;
``data.predict_split`` is set to the split), in shard order, with the
:class:`~drivelaw.callbacks.DenoiseStepLatentCache` callback, which writes
``<out>/<split>-features-r<rank>-%06d.tar`` (layout and noise seeding in
:mod:`drivelaw.data.features`). A folder that already holds this split's feature shards is refused
unless ``--overwrite``. The view's future camera frames (``with_future_frames``, for the video
loss) are not decoded: the cache does not need them. A model with ``video_mode`` other than ``frozen`` is cached with a warning: the shards
serve only frozen training.

Training from the shards (checked by the tests, tiny overlay included)::

    drivelaw fit --config configs/stage3.yaml --config configs/ablations/video_mode_frozen.yaml \\
        [--config configs/tiny.yaml] --data drivelaw.data.FeatureDataModule \\
        --data.train_shards='[features/train-features-*.tar]' \\
        --data.val_shards='[features/val-features-*.tar]' [--model.init_args.feature_blocks='[0,4,8]' ...]

``--data`` must come after the last ``--config`` (a config's ``data:`` block would bring back
planning-view fields that FeatureDataModule does not have); ``val_shards`` must be given too
(stage 3's clip ``val_shards`` carry over through the class change and FeatureDataModule refuses
them at setup; without a val cache pass ``--data.val_shards=null --trainer.limit_val_batches=0``);
and the model overrides the cache was made with must be repeated (the command prints them):
the planner refuses shards of another DiT, denoise step, schedule, block set, pooling or future
length, naming the field. The DiT is built but never runs.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from dataclasses import fields
from pathlib import Path

from drivelaw.commands.logging_setup import configure_logging
from drivelaw.data.schema import SPLITS

OVERRIDE_PREFIXES = ("--model", "--data", "--trainer", "--seed_everything")
DTYPES = ("float16", "bfloat16", "float32")
ALL_ANCHORS = 10**9
"""``--anchors all``: more anchors per clip than any clip has valid ones."""
FROZEN_OVERLAY = "configs/ablations/video_mode_frozen.yaml"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drivelaw cache-features",
        description="Run a frozen ChainedPlanner over one split and write its Video DiT features at the denoise "
        "step into <out>/<split>-features-r<rank>-%%06d.tar (drivelaw.features/1). Further --model.*, --data.*, "
        "--trainer.* arguments override the configs as in `drivelaw fit`.",
    )
    parser.add_argument("--config", action="append", required=True, help="a LightningCLI YAML (repeat to stack; later wins)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--split", choices=SPLITS, default="train", help="which split of the data config to cache (default train)")
    parser.add_argument("--dtype", choices=DTYPES, default="float16", help="storage dtype of the features (default float16)")
    parser.add_argument("--blocks", help="comma-separated Video DiT blocks to cache, e.g. 0,4,8 (default: the config's, else all)")
    parser.add_argument("--pool", type=int, help="average-pool tokens spatially by this factor (default: the config's)")
    parser.add_argument("--samples-per-shard", type=int, default=100, help="samples per output shard (default 100)")
    parser.add_argument("--anchors", choices=("first", "all"), default="first",
                        help="first: one example per clip at its first valid anchor (default); all: every valid anchor "
                             "(nuScenes / nuPlan clips hold many), each clip decoded once")  # fmt: skip
    parser.add_argument("--overwrite", action="store_true", help="delete this split's feature shards in --out first")
    return parser


def _fail(message: str) -> int:
    print(f"drivelaw cache-features: {message}", file=sys.stderr)
    return 2


def _old_outputs(out: Path, split: str) -> list[Path]:
    return sorted(out.glob(f"{split}-features-*.tar")) + sorted(out.glob(f"{split}-features-*.tar.tmp"))


def model_overrides(args: argparse.Namespace, parser: argparse.ArgumentParser) -> list[str]:
    """``--blocks`` / ``--pool`` as LightningCLI model overrides."""
    overrides = []
    if args.blocks is not None:
        try:
            blocks = [int(b) for b in args.blocks.split(",") if b.strip()]
        except ValueError:
            parser.error(f"--blocks must be comma-separated block indices such as 0,4,8, got {args.blocks!r}")
        if not blocks:
            parser.error("--blocks names no block")
        overrides.append(f"--model.init_args.feature_blocks=[{','.join(map(str, blocks))}]")
    if args.pool is not None:
        if args.pool < 1:
            parser.error(f"--pool must be >= 1, got {args.pool}")
        overrides.append(f"--model.init_args.feature_pool={args.pool}")
    return overrides


def fit_command(configs: list[str], out: Path, overrides: list[str]) -> str:
    """The ``drivelaw fit`` line that trains from the shards just written."""
    configs = list(configs)
    if not any(Path(c).name == Path(FROZEN_OVERLAY).name for c in configs):
        configs.insert(1 if configs else 0, FROZEN_OVERLAY)
    parts = ["drivelaw fit", *(f"--config {c}" for c in configs), "--data drivelaw.data.FeatureDataModule",
             f"--data.train_shards='[{out}/train-features-*.tar]'", f"--data.val_shards='[{out}/val-features-*.tar]'",
             *(f"'{o}'" if "[" in o else o for o in overrides)]  # fmt: skip
    return " \\\n    ".join(parts)


def cache_features_main(argv: list[str]) -> int:
    parser = _parser()
    args, overrides = parser.parse_known_args(argv)
    unknown = [a for a in overrides if a.startswith("-") and not a.startswith(OVERRIDE_PREFIXES)]
    if unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)} (config overrides start with --model, --data or --trainer)")
    if args.samples_per_shard < 1:
        parser.error("--samples-per-shard must be >= 1")
    out = Path(args.out).expanduser()
    old = _old_outputs(out, args.split)
    if old and not args.overwrite:
        return _fail(
            f"{out} already holds {len(old)} {args.split}-features shard file(s) (from an earlier or interrupted "
            "run); pass --overwrite to replace them, or choose another --out"
        )
    feature_overrides = model_overrides(args, parser)

    # The model stack (diffusers, transformers, Lightning) loads only when the command runs.
    from lightning.pytorch.callbacks import BasePredictionWriter

    from drivelaw.callbacks.feature_cache import DenoiseStepLatentCache
    from drivelaw.commands.lightning import DriveLawCLI
    from drivelaw.data.datamodules import PlanningDataModule
    from drivelaw.data.features import AnchoredPlanningView
    from drivelaw.data.planning_latents import MultiAnchorPlanningView
    from drivelaw.lit.planner import ChainedPlanner

    model_args = [a for a in overrides if a.startswith("--model")]
    cli_args = [a for config in args.config for a in ("--config", config)] + overrides + feature_overrides
    cli = DriveLawCLI(args=[*cli_args, "--trainer.logger=false"], run=False)
    model, datamodule, trainer = cli.model, cli.datamodule, cli.trainer
    if not isinstance(model, ChainedPlanner):
        return _fail(f"the config's model is {type(model).__name__}; cache-features needs a drivelaw.lit.planner.ChainedPlanner")
    if not isinstance(datamodule, PlanningDataModule):
        return _fail(
            f"the config's data is {type(datamodule).__name__}; cache-features reads a drivelaw.data.PlanningDataModule "
            "(clip shards or source: synthetic)"
        )
    if model.hparams.video_mode != "frozen":
        print(
            f"drivelaw cache-features: warning: video_mode={model.hparams.video_mode!r}; the cache serves only frozen "
            f"training (add --config {FROZEN_OVERLAY}), with the DiT's features as they are now",
            file=sys.stderr,
        )
    # Only this split's shards (rendered first when synthetic): prepare_data() outside a trainer
    # would render the train and val splits too.
    if not datamodule.split_shards(args.split):
        return _fail(f"the data config has no {args.split}_shards (set --data.init_args.{args.split}_shards)")

    # The deterministic view of the chosen split, tagged with the anchor; no future frames.
    view = datamodule.view
    if args.anchors == "all":
        datamodule.view = MultiAnchorPlanningView.of(view, ALL_ANCHORS)
        datamodule.expand_examples = True
    else:
        datamodule.view = AnchoredPlanningView(**{f.name: getattr(view, f.name) for f in fields(view)})
    datamodule.view.with_future_frames = False
    datamodule.predict_split = args.split
    cache = DenoiseStepLatentCache(out, args.split, args.dtype, args.samples_per_shard, overwrite=args.overwrite)
    dropped = [type(c).__name__ for c in trainer.callbacks if isinstance(c, BasePredictionWriter)]
    trainer.callbacks = [c for c in trainer.callbacks if not isinstance(c, BasePredictionWriter)] + [cache]
    if dropped:
        print(f"drivelaw cache-features: not writing predictions ({', '.join(dropped)} dropped)", file=sys.stderr)

    with warnings.catch_warnings():
        # The planner is usually untrained here: predict_step then returns features only, as wanted.
        warnings.filterwarnings("ignore", message="ChainedPlanner.predict_step: the planner is not trained")
        trainer.predict(model, datamodule=datamodule, return_predictions=False)
    if not cache.written and trainer.world_size == 1:
        return _fail(f"no sample was cached: the {args.split} split is empty, or every clip was skipped")
    if trainer.is_global_zero:
        print(f"feature shards: {out}")
        print("train from them (give both splits, or --data.val_shards=null --trainer.limit_val_batches=0):")
        print("  " + fit_command(args.config, out, model_args + feature_overrides))
    return 0


def main() -> int:  # pragma: no cover - `python -m drivelaw.commands.cache_features`
    configure_logging()
    return cache_features_main(sys.argv[1:])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
