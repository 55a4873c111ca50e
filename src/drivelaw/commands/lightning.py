"""``drivelaw fit | validate | test | predict``: a LightningCLI over drivelaw's modules.

Configs compose by stacking (``--config configs/stage2.yaml --config configs/tiny.yaml``; the
later file wins), ``--print_config`` shows the merged result, and W&B sweep agents'
``--model.init_args.x=value`` arguments parse like any other override. Model and data are given
by ``class_path`` in the YAML (subclass mode), so one entry point serves every stage.

What this subclass adds to LightningCLI:

- ``stage`` (top-level key, set by each stage config): a run writes under
  ``<trainer.default_root_dir>/<stage>`` (``outputs/stage2``; ``outputs/tiny/stage2`` under the
  tiny overlay), so the stages of one chain never overwrite each other;
- ``init_checkpoint: auto`` (stage 2) / ``video_checkpoint: auto`` (stage 3) name the newest
  ``last*.ckpt`` of the previous stage under the same root (see :data:`PREVIOUS_STAGE`);
  ``auto:<stage>`` names another stage's (``video_checkpoint: auto:stage1``, the "w/o stage 2"
  ablation). When there is none, a run with the ``tiny`` preset says plainly that it starts from
  an untrained Video DiT; any other run stops and names the parameter to set (a path, or ``none``
  for the ablations);
- errors a user makes at start-up (paths, checkpoints, values) print as one line, not a traceback;
- ``--ckpt_path last`` names the newest ``last*.ckpt`` under the stage's root (resume after a kill);
- ``--run_dir DIR`` writes the whole run (checkpoints, logs, ``test_metrics.json``) under ``DIR``
  while ``auto`` still finds the previous stage under ``<default_root_dir>/<previous stage>``:
  ``drivelaw sweep`` gives every run a folder of its own this way;
- ``WANDB_NAME`` names the W&B run over the stage config's logger ``name`` (``drivelaw sweep``
  sets it per run; under ``wandb agent`` without it, the sweep names its runs);
- ``--test_after_fit true`` runs ``test`` on the fitted model (its ``last.ckpt``) in the same
  process and W&B run, so that one ``fit`` command reports the test metrics a sweep ranks on;
- ``--model.init_args.X=V`` given on the command line beside ``--ckpt_path`` wins over the
  checkpoint's saved hyperparameters (LightningCLI lets the checkpoint's win, so test-time settings
  such as ``action_noise_scale`` or ``denoise_step`` could not be changed against a checkpoint);
  options the checkpoint's model class lacks (a planner's, given before a baseline overlay) are
  left out, as jsonargparse leaves them out when a later ``--config`` changes the class;
- the default progress bar counts the fit's steps (``step: 193/200``,
  :mod:`drivelaw.callbacks.progress`); a bar given in ``trainer.callbacks`` is used as it is;
- the checkpoint (fit) and the prediction folder (predict) are printed at the end.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import tempfile
import warnings
from pathlib import Path

import lightning as L
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch.cli import LightningCLI

from drivelaw.checkpoint_files import checkpoint_file, is_sharded_checkpoint, recover_replaced_folders
from drivelaw.commands.class_paths import import_class
from drivelaw.data.skips import TooManyBadSamples
from drivelaw.errors import ConfigError, one_line, original_message

log = logging.getLogger("drivelaw")

AUTO = "auto"
PREVIOUS_STAGE = {"stage2": ("init_checkpoint", "stage1"), "stage3": ("video_checkpoint", "stage2")}
"""Stage -> (the model parameter that names its parent checkpoint, the parent stage)."""


class StartupError(ConfigError):
    """A configuration error found while the CLI builds the run; printed as one line."""


def newest_checkpoint(folder: Path) -> Path | None:
    """The newest ``last*.ckpt`` under ``folder``: a file, or the folder of a sharded (FSDP2) run
    (one that a kill left aside while it was being replaced is put back first)."""
    if folder.is_dir():
        for recovered in recover_replaced_folders(folder):
            log.warning("put back %s: the run was killed while it replaced that checkpoint", recovered)
    candidates = [p for p in folder.rglob("last*.ckpt") if p.is_file() or is_sharded_checkpoint(p)] if folder.is_dir() else []
    return max(candidates, key=lambda p: p.stat().st_mtime) if candidates else None


def root_cause(error: BaseException) -> str:
    """The message a user needs from an instantiation error that jsonargparse wrapped in a union
    report (``Errors:`` then ``- <reason>`` items, a reason's continuation lines indented deeper)."""
    reasons: list[list[str]] = []
    for line in str(error).splitlines():
        stripped = line.strip()
        if stripped.startswith("- "):
            reasons.append([stripped[2:]])
        elif reasons and line.startswith("    ") and stripped:
            reasons[-1].append(stripped)
        elif reasons and not line.startswith(" "):
            break
    texts = [" ".join(parts) for parts in reasons if not parts[0].startswith("Expected a <class 'NoneType'>")]
    if not texts:
        return str(error).splitlines()[0] if str(error) else type(error).__name__
    return re.sub(r"^Problem with given class_path '[^']*':\s*", "", texts[0])


def model_arguments(args: list[str]) -> list[str]:
    """The ``--model.<name>=<value>`` / ``--model.<name> <value>`` arguments of a command line, as ``--k=v``."""
    found = []
    for index, arg in enumerate(args):
        if arg.startswith("--model.") and "=" in arg:
            found.append(arg)
        elif arg.startswith("--model.") and index + 1 < len(args):
            found.append(f"{arg}={args[index + 1]}")
    return found


def name_wandb_run(init_args) -> None:
    """Let W&B's environment name the run over a stage config's ``name: stage3``, which wandb.init
    would otherwise take over its own ``WANDB_NAME``: ``WANDB_NAME`` (``drivelaw sweep`` sets it to
    the run's folder name) wins, and under a ``wandb agent`` (``WANDB_SWEEP_ID``) without it the
    name is left to the sweep, so its runs are not all called ``stage3``."""
    if os.environ.get("WANDB_NAME"):
        init_args["name"] = os.environ["WANDB_NAME"]
    elif os.environ.get("WANDB_SWEEP_ID"):
        init_args["name"] = None


CHECKPOINT_KINDS = {
    "drivelaw.lit.vae.VideoAutoencoder": ("stage-0 VAE", "configs/stage0_vae.yaml"),
    "drivelaw.lit.video.VideoWorldModel": ("stage-1/2 video model", "configs/stage2.yaml (or stage1.yaml)"),
    "drivelaw.lit.planner.ChainedPlanner": ("stage-3 planner", "configs/stage3.yaml"),
    "drivelaw.lit.baselines.BaselinePlanner": ("stage-3 planner", "configs/stage3.yaml with its baseline overlay last"),
}
"""LightningModule class -> (the kind of checkpoint it writes, the config it is tested with)."""


def checkpoint_kind(class_path: str | None) -> tuple[str, str] | None:
    """The :data:`CHECKPOINT_KINDS` entry of ``class_path`` or of a drivelaw class it subclasses."""
    if class_path in CHECKPOINT_KINDS:
        return CHECKPOINT_KINDS[class_path]
    for base in getattr(import_class(class_path), "__mro__", ()):
        kind = CHECKPOINT_KINDS.get(f"{base.__module__}.{base.__qualname__}")
        if kind is not None:
            return kind
    return None


def check_checkpoint_kind(ckpt_path: str | None, configured: str | None, saved: str | None) -> None:
    """``--ckpt_path`` of another stage than the config's (a stage-2 checkpoint given to ``drivelaw
    test --config configs/stage3.yaml``) stops here, naming both, instead of a model of the
    checkpoint's class meeting the config's data and failing on whatever disagrees first."""
    config_kind, ckpt_kind = checkpoint_kind(configured), checkpoint_kind(saved)
    if config_kind is None or ckpt_kind is None or config_kind[0] == ckpt_kind[0]:
        return
    hint = ""
    if config_kind[0] == "stage-3 planner" and ckpt_kind[0] == "stage-1/2 video model":
        hint = " (to plan on this world model, fit stage 3 with --model.init_args.video_checkpoint=" + str(ckpt_path) + ")"
    raise StartupError(
        f"--ckpt_path {ckpt_path} is a {ckpt_kind[0]} checkpoint ({saved.rpartition('.')[2]}), but the config's model is a "
        f"{config_kind[0]} ({configured.rpartition('.')[2]}): give a {config_kind[0]} checkpoint, or test this one with "
        f"{ckpt_kind[1]}{hint}"
    )


class DriveLawCLI(LightningCLI):
    def __init__(self, args: list[str] | None = None, run: bool = True, **kwargs) -> None:
        # Nothing may wait for a W&B login: without an API key, log offline.
        if not os.environ.get("WANDB_API_KEY") and not os.environ.get("WANDB_MODE"):
            os.environ["WANDB_MODE"] = "offline"
        with warnings.catch_warnings():
            # LightningCLI warns whenever `args` is given, which is how drivelaw always calls it.
            warnings.filterwarnings("ignore", message="LightningCLI's args parameter", category=UserWarning)
            super().__init__(
                model_class=L.LightningModule,
                datamodule_class=L.LightningDataModule,
                subclass_mode_model=True,
                subclass_mode_data=True,
                save_config_kwargs={"overwrite": True},
                args=args,
                run=run,
                **kwargs,
            )

    def parse_arguments(self, parser, args) -> None:
        """LightningCLI's; a misspelled key, a value of the wrong type or a missing ``--config``
        file becomes one :class:`StartupError` line naming the key and the fix, instead of the
        whole usage and jsonargparse's union report (``--debug`` shows that report)."""
        from argparse import ArgumentError

        from drivelaw.commands.parse_errors import short_parse_error

        self.command_line = list(sys.argv[1:] if args is None else args)
        subparsers = getattr(parser, "_subcommands_action", None)
        parsers = [parser, *(subparsers._name_parser_map.values() if subparsers is not None else ())]
        before = [each.exit_on_error for each in parsers]
        for each in parsers:
            each.exit_on_error = False
        try:
            super().parse_arguments(parser, args)
        except ArgumentError as error:
            names = subparsers._name_parser_map if subparsers is not None else {}
            command = self.command_line[0] if self.command_line and self.command_line[0] in names else "fit"
            options = names.get(command, parser)._option_string_actions
            raise StartupError(short_parse_error(str(error), command, options)) from error
        finally:  # later parses (the checkpoint's hyperparameters) report as LightningCLI does
            for each, value in zip(parsers, before):
                each.exit_on_error = value

    def _parse_ckpt_path(self) -> None:
        """LightningCLI's: the checkpoint's hyperparameters replace the config's; then the model
        arguments the command line names explicitly are applied again over them."""
        subcommand = self.config.get("subcommand")
        if not subcommand:  # run=False (preprocess, cache-features, the api): no --ckpt_path to read
            return
        before = self.config[subcommand].get("model")
        configured = getattr(before, "class_path", None)
        super()._parse_ckpt_path()
        check_checkpoint_kind(self.config[subcommand].get("ckpt_path"), configured, getattr(self.config[subcommand].get("model"), "class_path", None))
        explicit = model_arguments(self.command_line)
        if not explicit or self.config[subcommand].get("model") is before:
            return
        # A later --config may have changed the model's class (a baseline stacked last drops the
        # planner's options, as jsonargparse does): only this class's own options are applied again.
        model = self.config[subcommand]["model"]
        init_args = model.get("init_args")
        options = set(vars(init_args)) if init_args is not None else set()  # top-level names of the Namespace
        dropped = [arg for arg in explicit if arg.startswith("--model.init_args.") and arg.split(".")[2].split("=")[0] not in options]
        explicit = [arg for arg in explicit if arg not in dropped]
        if dropped:
            log.info("not options of %s, left out: %s", model.get("class_path"), " ".join(dropped))
        if not explicit:
            return
        self.config = self.parser.parse_args([subcommand, *explicit], namespace=self.config)
        log.info("given on the command line over the checkpoint's hyperparameters: %s", " ".join(explicit))

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument(
            "--stage", type=str | None, default=None,
            help="Name of the stage (set by the stage configs): outputs go to <trainer.default_root_dir>/<stage>",
        )
        parser.add_argument(
            "--run_dir", type=str | None, default=None,
            help="Write this run under RUN_DIR instead of <trainer.default_root_dir>/<stage>; "
            "'auto' checkpoints are still looked up beside <trainer.default_root_dir>/<stage>",
        )
        parser.add_argument(
            "--test_after_fit", type=bool, default=False,
            help="fit only: then test the fitted model (its last.ckpt) in the same run",
        )

    # -- before the classes exist ----------------------------------------------------------------

    def before_instantiate_classes(self) -> None:
        config = self.config[self.subcommand] if self.subcommand else self.config
        trainer = config["trainer"]
        stage = config.get("stage")
        root = Path(trainer.get("default_root_dir") or ".")
        if stage and root.name != stage:
            root = root / stage
        self.stage_root = root  # where this stage's runs live; `auto` looks beside it
        if config.get("run_dir"):
            root = Path(config["run_dir"])
        trainer["default_root_dir"] = str(root)
        # Loggers without a ``save_dir`` write under the run's root, and so do checkpoints.
        loggers = trainer.get("logger")
        for logger in loggers if isinstance(loggers, list) else [loggers]:
            init_args = getattr(logger, "init_args", None)
            if init_args is not None and "save_dir" in init_args and init_args["save_dir"] in (None, "."):
                init_args["save_dir"] = str(root)
                root.mkdir(parents=True, exist_ok=True)  # W&B warns of a folder that is not there yet
            if init_args is not None and str(getattr(logger, "class_path", "")).endswith("WandbLogger"):
                name_wandb_run(init_args)


    def check_data_paths(self) -> None:
        """Before any model is built: the shard patterns this command reads match files, and the
        cache folder can be written; each failure is one :class:`StartupError` naming the option.
        Without a subcommand (``preprocess`` / ``cache-features`` build the CLI with ``run=False``
        and read the splits they are told) the shard patterns are left to those commands."""
        from drivelaw.data.pipeline import expand_shards

        if self.subcommand is None:
            return
        init_args = getattr(self.config[self.subcommand].get("data"), "init_args", None)
        if init_args is None:
            return
        if init_args.get("source", "shards") == "shards":
            read = {  # the splits each command reads (test falls back to val_shards, as the data modules do)
                "fit": ("train", "val"),
                "validate": ("val",),
                "test": ("test",) if init_args.get("test_shards") else ("val",),
                "predict": (init_args.get("predict_split") or "val",),
            }
            for split in read.get(self.subcommand, ()):
                patterns = init_args.get(f"{split}_shards")
                if patterns:
                    try:
                        expand_shards(patterns)
                    except FileNotFoundError as error:
                        raise StartupError(f"data.init_args.{split}_shards: {error}") from None
        cache_dir = init_args.get("cache_dir")
        if cache_dir:
            folder = Path(cache_dir).expanduser()
            try:
                folder.mkdir(parents=True, exist_ok=True)
                with tempfile.NamedTemporaryFile(dir=folder):
                    pass
            except OSError as error:
                raise StartupError(
                    f"data.init_args.cache_dir={cache_dir!r} cannot be written ({error.strerror or error}); "
                    "point it at a writable folder"
                ) from None

    def resolve_parent_checkpoint(self) -> None:
        """Turn ``auto`` / ``auto:<stage>`` into a checkpoint path (or ``none`` on tiny runs); see the module docstring."""
        config = self.config[self.subcommand] if self.subcommand else self.config
        stage, root = config.get("stage"), self.stage_root
        init_args = getattr(config.get("model"), "init_args", None)
        if init_args is None or stage not in PREVIOUS_STAGE:
            return
        parameter, parent = PREVIOUS_STAGE[stage]
        value = init_args.get(parameter)
        if not isinstance(value, str) or not (value == AUTO or value.startswith(AUTO + ":")):
            return
        parent = value.split(":", 1)[1] if ":" in value else parent
        folder = root.parent / parent
        found = newest_checkpoint(folder)
        if found is not None:
            log.info("%s: auto -> %s (the newest %s checkpoint under %s)", parameter, found, parent, folder)
            init_args[parameter] = str(found)
        elif init_args.get("preset") == "tiny":
            log.warning(
                "%s: auto found no %s checkpoint under %s, so %s starts from an UNTRAINED Video DiT. Run %s first "
                "(drivelaw fit --config configs/%s.yaml --config configs/tiny.yaml) or set "
                "--model.init_args.%s=none to say that this is meant.", parameter, parent, folder, stage, parent, parent, parameter,
            )
            init_args[parameter] = "none"
        else:
            raise StartupError(
                f"model.init_args.{parameter}: auto found no {parent} checkpoint under {folder}; set it to the {parent} "
                f"checkpoint (--model.init_args.{parameter}=PATH), or to none for an ablation without {parent}"
            )

    def resolve_last_ckpt_path(self) -> None:
        """``--ckpt_path last``: the newest ``last*.ckpt`` under this stage's output root (every run
        of a stage writes under its own logger folder, where Lightning's own ``last`` would not look)."""
        config = self.config[self.subcommand] if self.subcommand else self.config
        if config.get("ckpt_path") != "last":
            return
        root = Path(config["trainer"]["default_root_dir"])
        found = newest_checkpoint(root)
        if found is None:
            raise StartupError(f"--ckpt_path last: no last*.ckpt under {root}; give the checkpoint's path, or drop --ckpt_path to start afresh")
        log.info("ckpt_path: last -> %s", found)
        config["ckpt_path"] = str(found)

    def consolidate_sharded_ckpt_path(self) -> None:
        """``--ckpt_path`` naming a sharded (FSDP2) checkpoint folder, read by a run that is not
        sharded itself (``drivelaw predict`` on one device): read its consolidated file instead."""
        config = self.config[self.subcommand] if self.subcommand else self.config
        path = config.get("ckpt_path")
        if isinstance(path, str) and is_sharded_checkpoint(path) and not self.runs_fsdp2():
            config["ckpt_path"] = checkpoint_file(path)
            log.info("ckpt_path: %s is a sharded checkpoint; reading its consolidated copy %s", path, config["ckpt_path"])

    def runs_fsdp2(self) -> bool:
        """Whether ``trainer.strategy`` is :class:`~drivelaw.distributed.FSDP2Strategy` (or a subclass)."""
        from drivelaw.distributed import FSDP2Strategy

        config = self.config[self.subcommand] if self.subcommand else self.config
        strategy = config["trainer"].get("strategy")
        class_path = getattr(strategy, "class_path", strategy)
        if isinstance(strategy, FSDP2Strategy):
            return True
        # None for a registered name ("ddp", "auto"), or a bad class_path, which jsonargparse names later
        cls = import_class(class_path)
        return cls is not None and issubclass(cls, FSDP2Strategy)

    def instantiate_classes(self) -> None:
        from drivelaw.distributed import sharded_build

        self.check_data_paths()
        self.resolve_parent_checkpoint()
        self.resolve_last_ckpt_path()
        self.consolidate_sharded_ckpt_path()
        try:
            # Under FSDP2, ranks but 0 build the sharded transformers on the meta device.
            with sharded_build(self.runs_fsdp2()):
                super().instantiate_classes()
        except (FileNotFoundError, ValueError) as error:
            raise StartupError(root_cause(error)) from error

    def instantiate_trainer(self, **kwargs) -> L.Trainer:
        from lightning.pytorch.callbacks import ProgressBar

        from drivelaw.callbacks.progress import use_step_progress_bar

        # Read before the trainer is built: LightningCLI hands it this very list, which it extends.
        configured = list(self._get(self.config_init, "trainer", default={}).get("callbacks") or [])
        trainer = super().instantiate_trainer(**kwargs)
        if not any(isinstance(callback, ProgressBar) for callback in configured):
            use_step_progress_bar(trainer)  # the default bar, counting steps (every stage is step-limited)
        drop_monitors_without_a_logger(trainer)
        return trainer

    # -- before the run --------------------------------------------------------------------------

    def before_fit(self) -> None:
        from lightning.pytorch.utilities.warnings import PossibleUserWarning

        # The frozen VAE and T5 (and a frozen Video DiT) stay in eval mode on purpose: no dropout.
        warnings.filterwarnings("ignore", message=r"Found \d+ module\(s\) in eval mode", category=PossibleUserWarning)

    def before_validate(self) -> None:
        # These commands save no checkpoint, and each run has a logger folder of its own, so
        # ModelCheckpoint's warning that the folder differs from the checkpoint's tells nothing.
        warnings.filterwarnings("ignore", message="The dirpath has changed from", category=UserWarning)

    before_test = before_validate

    def before_predict(self) -> None:
        self.before_validate()
        # Shards stream (an IterableDataset: no sampler indices); the writers name each example by its key.
        warnings.filterwarnings("ignore", message="Couldn't infer the batch indices", category=UserWarning)

    # -- after the run ---------------------------------------------------------------------------

    def after_fit(self) -> None:
        callback = self.trainer.checkpoint_callback
        if self.trainer.is_global_zero and callback is not None:
            path = callback.last_model_path or callback.best_model_path
            if path:
                print(f"checkpoint: {path}", flush=True)
        if self.config[self.subcommand].get("test_after_fit"):
            self.test_after_fit()

    def test_after_fit(self) -> None:
        """``drivelaw test --ckpt_path <this run's last.ckpt>``, in this process and W&B run."""
        callback = self.trainer.checkpoint_callback
        ckpt_path = (callback.last_model_path or callback.best_model_path or None) if callback is not None else None
        if self.trainer.is_global_zero:
            print(f"test after fit: {ckpt_path or 'the weights in memory (no checkpoint was saved)'}", flush=True)
        self.trainer.test(self.model, datamodule=self.datamodule, ckpt_path=ckpt_path)

    def after_predict(self) -> None:
        if not self.trainer.is_global_zero:
            return
        for callback in self.trainer.callbacks:
            folder = getattr(callback, "last_output_dir", None)
            if folder:
                print(f"predictions: {folder}", flush=True)


def drop_monitors_without_a_logger(trainer: L.Trainer) -> None:
    """``--trainer.logger=false`` on a stage config: its ``LearningRateMonitor`` has nothing to log
    to, and Lightning would stop the fit at its start (``MisconfigurationException``); leave it out."""
    from lightning.pytorch.callbacks import LearningRateMonitor

    if trainer.loggers:
        return
    monitors = [callback for callback in trainer.callbacks if isinstance(callback, LearningRateMonitor)]
    for monitor in monitors:
        trainer.callbacks.remove(monitor)
    if monitors:
        log.info("trainer.logger is off: LearningRateMonitor left out (it logs the learning rate to a logger)")


def lightning_main(args: list[str]) -> int:
    """Run a LightningCLI command; a :class:`ConfigError` (or Lightning's own
    ``MisconfigurationException``: trainer settings that do not fit the run) becomes one line on
    stderr and exit code 2, a run stopped by :class:`~drivelaw.data.skips.TooManyBadSamples` one
    line and exit code 1 (``--debug`` or ``DRIVELAW_DEBUG=1``: the traceback instead)."""
    debug = "--debug" in args or os.environ.get("DRIVELAW_DEBUG", "") not in ("", "0")
    args = [arg for arg in args if arg != "--debug"]
    command = args[0] if args else "fit"
    try:
        DriveLawCLI(args=args)
    except (ConfigError, MisconfigurationException) as error:
        if debug:
            raise
        print(f"drivelaw {command}: error: {one_line(str(error))}", file=sys.stderr)
        return 2
    except TooManyBadSamples as error:
        if debug:
            raise
        print(f"drivelaw {command}: stopped: {one_line(original_message(error))}", file=sys.stderr)
        return 1
    finally:
        finish_wandb_run()
    return 0


def finish_wandb_run() -> None:
    """End the W&B run a command's ``WandbLogger`` started, so that the next command in the same
    process (a notebook, a test) gets a run and a checkpoint folder of its own instead of reusing it."""
    wandb = sys.modules.get("wandb")
    if wandb is not None and getattr(wandb, "run", None) is not None:
        wandb.finish()
