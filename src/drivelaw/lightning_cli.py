"""``drivelaw fit | validate | test | predict``: a LightningCLI over drivelaw's modules.

Configs compose by stacking (``--config configs/stage2.yaml --config configs/tiny.yaml``; the
later file wins), ``--print_config`` shows the merged result, and W&B sweep agents'
``--model.init_args.x=value`` arguments parse like any other override. Model and data are given
by ``class_path`` in the YAML (subclass mode), so one entry point serves every stage.
"""

from __future__ import annotations

import os

import lightning as L
from lightning.pytorch.cli import LightningCLI


class DriveLawCLI(LightningCLI):
    def __init__(self, args: list[str] | None = None, run: bool = True, **kwargs) -> None:
        # Nothing may wait for a W&B login: without an API key, log offline.
        if not os.environ.get("WANDB_API_KEY") and not os.environ.get("WANDB_MODE"):
            os.environ["WANDB_MODE"] = "offline"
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


    def before_instantiate_classes(self) -> None:
        """Loggers without a ``save_dir`` write under ``trainer.default_root_dir``, and so do checkpoints."""
        config = self.config[self.subcommand] if self.subcommand else self.config
        trainer = config["trainer"]
        loggers = trainer.get("logger")
        for logger in loggers if isinstance(loggers, list) else [loggers]:
            init_args = getattr(logger, "init_args", None)
            if init_args is not None and "save_dir" in init_args and init_args["save_dir"] in (None, "."):
                init_args["save_dir"] = trainer.get("default_root_dir") or "."


def lightning_main(args: list[str]) -> int:
    DriveLawCLI(args=args)
    return 0
