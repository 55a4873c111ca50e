"""The ``drivelaw`` command: the entry point, dispatching to one module per sub-command.

The Lightning sub-commands (``fit``, ``validate``, ``test``, ``predict``) go to the LightningCLI
subclass in :mod:`drivelaw.commands.lightning`; tool sub-commands (``data synth|inspect``, ...) are
plain argparse programs registered in :data:`TOOLS`, each imported only when it runs, so neither
kind imports the other's stack.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

from drivelaw.commands.logging_setup import configure_logging


def data_main(argv: list[str]) -> int:
    from drivelaw.commands.data import data_main as run

    return run(argv)


def export_main(argv: list[str]) -> int:
    from drivelaw.commands.export import export_main as run

    return run(argv)


def preprocess_main(argv: list[str]) -> int:
    from drivelaw.commands.preprocess import preprocess_main as run

    return run(argv)


def cache_features_main(argv: list[str]) -> int:
    from drivelaw.commands.cache_features import cache_features_main as run

    return run(argv)


def sweep_main(argv: list[str]) -> int:
    from drivelaw.commands.sweep import sweep_main as run

    return run(argv)


def navsim_main(argv: list[str]) -> int:
    from drivelaw.commands.navsim import navsim_main as run

    return run(argv)


def import_official_main(argv: list[str]) -> int:
    from drivelaw.commands.import_official import import_official_main as run

    return run(argv)


TOOLS: dict[str, Callable[[list[str]], int]] = {
    "data": data_main,
    "preprocess": preprocess_main,
    "cache-features": cache_features_main,
    "export": export_main,
    "sweep": sweep_main,
    "navsim": navsim_main,
    "import-official": import_official_main,
}
LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")


USAGE = """usage: drivelaw {{{commands}}} ...

  fit | validate | test | predict   LightningCLI: drivelaw fit --config configs/stage2.yaml [--config ...]
  data                              make and check drivelaw.clip/1 shards (synth, inspect, convert)
  preprocess                        encode clip shards into latent shards (VAE latents + prompt embeddings)
  cache-features                    write the planner's Video DiT features at the denoise step to feature shards
  export                            write a trained video model as a diffusers folder
  sweep                             run a W&B sweep spec offline (sweeps/*.yaml); sweep report DIR: its table
  navsim plan                       plans.json for the tokens of a NAVSIM scene filter (README, "NAVSIM")
  import-official                   the released DriveLaW-Video / DriveLaW-Act folders as a planner checkpoint"""


def run_tool(command: str, argv: list[str]) -> int:
    """A tool sub-command; a :class:`~drivelaw.errors.ConfigError` from the config it builds (a
    missing checkpoint or pretrained folder, a misspelled key) is one line on stderr and exit code 2,
    as for ``fit`` (``--debug`` or ``DRIVELAW_DEBUG=1``: the traceback instead)."""
    from drivelaw.errors import ConfigError, one_line

    own = argv.index("--") if "--" in argv else len(argv)  # `drivelaw sweep ... -- ARGS`: ARGS are the runs'
    debug = "--debug" in argv[:own] or os.environ.get("DRIVELAW_DEBUG", "") not in ("", "0")
    argv = [arg for arg in argv[:own] if arg != "--debug"] + argv[own:]
    try:
        return TOOLS[command](argv)
    except ConfigError as error:
        if debug:
            raise
        print(f"drivelaw {command}: error: {one_line(str(error))}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    configure_logging()
    commands = (*LIGHTNING_COMMANDS, *TOOLS)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE.format(commands=", ".join(commands)))
        return 0
    command, rest = argv[0], argv[1:]
    if command in LIGHTNING_COMMANDS:
        from drivelaw.commands.lightning import lightning_main

        return lightning_main(argv)
    if command in TOOLS:
        return run_tool(command, rest)
    print(f"drivelaw: unknown command {command!r}; choose one of {', '.join(commands)}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
