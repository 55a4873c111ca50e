"""Training-time media loggers: generated clips with FVD / FID, and BEV trajectory plots.

- :class:`FVDLogger` (stages 1-2): every ``every_n_steps`` training steps (or ``every_n_epochs``
  epochs) it generates the first ``num_clips`` val clips with fixed noise per clip, computes FVD
  and per-frame FID of the generated frames when detector weights are given, logs the numbers and
  writes ``ground truth | generated`` mp4 files (``encode_mp4``; no moviepy) that go to W&B as a
  table of ``wandb.Video``.
- :class:`TrajectoryPlotLogger` (stage 3): every ``every_n_validations`` validation runs it draws
  the first ``num_samples`` val samples' predicted (red) and GT (green) trajectories with
  :func:`~drivelaw.callbacks.planning_writer.draw_bev`, writes PNG files and logs them as
  ``wandb.Image``.

Files go under ``<default_root_dir>/media/`` (or ``output_dir``). Media reach W&B only through a
``WandbLogger`` among ``trainer.loggers`` (offline runs included: ``WANDB_MODE=offline``); without
one the files are still written and nothing else happens. Both score, write and log on global
rank zero only, on that rank's samples, and their metrics do not sync. ``FVDLogger`` generates on
rank zero alone, and the other ranks go on, unless the Video DiT is sharded (FSDP2): then every
rank runs the same number of generations, as each forward gathers weights from all of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.loggers import WandbLogger
from lightning.pytorch.utilities import rank_zero_info

from drivelaw.callbacks.batches import on_device
from drivelaw.callbacks.planning_report import plan_of
from drivelaw.callbacks.planning_writer import draw_bev
from drivelaw.callbacks.video_report import build_frechet_metrics, frechet_result
from drivelaw.callbacks.video_writer import side_by_side, to_uint8_frames
from drivelaw.data.padding import real_part, real_values
from drivelaw.data.video_codec import encode_mp4
from drivelaw.diffusion.keyed_noise import keyed_generators
from drivelaw.distributed import is_sharded


def wandb_loggers(trainer) -> list[WandbLogger]:
    return [logger for logger in trainer.loggers if isinstance(logger, WandbLogger)]


def log_numbers(trainer, metrics: dict[str, float]) -> None:
    for logger in trainer.loggers:
        logger.log_metrics(metrics, step=trainer.global_step)


def log_media(trainer, media: dict) -> None:
    """Log W&B media (``wandb.Video`` / ``wandb.Image`` / ``wandb.Table``) at the current global step."""
    for logger in wandb_loggers(trainer):
        logger.experiment.log({**media, "trainer/global_step": trainer.global_step})


def take_rows(batch: dict, count: int) -> dict:
    """The first ``count`` examples of a collated batch (tensors and lists sliced alike)."""
    return {k: v[:count] if isinstance(v, (torch.Tensor, list, tuple)) else v for k, v in batch.items()}


def batch_size_of(batch: dict) -> int:
    return len(batch["key"])


def fewest_on_any_rank(count: int, device: torch.device) -> int:
    """The smallest ``count`` over the ranks (one all-reduce; ``count`` itself in one process)."""
    if not torch.distributed.is_available() or not torch.distributed.is_initialized():
        return count
    fewest = torch.tensor(count, device=device)
    torch.distributed.all_reduce(fewest, op=torch.distributed.ReduceOp.MIN)
    return int(fewest)


def media_folder(trainer, output_dir: str | None, kind: str) -> Path:
    folder = Path(output_dir or Path(trainer.default_root_dir) / "media") / kind / f"step_{trainer.global_step:07d}"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


# ---------------------------------------------------------------------------------------------
# Generated clips and FVD
# ---------------------------------------------------------------------------------------------


class FVDLogger(Callback):
    def __init__(
        self,
        every_n_steps: int | None = 2000,
        every_n_epochs: int | None = None,
        num_clips: int = 8,
        seed: int = 70_000,
        i3d_weights: str | None = None,
        inception_weights: str | None = None,
        fvd_detector: Literal["inception_i3d", "torchscript"] = "inception_i3d",
        torchscript_preprocessing: Literal["drivelaw", "detector"] = "drivelaw",
        fvd_frame_size: int = 224,
        fid_image_size: int = 299,
        metrics: list[Literal["fid", "fvd"]] | None = None,
        min_samples: int | None = None,
        allow_random_weights: bool = False,
        sampling_steps: int | None = None,
        output_dir: str | None = None,
    ) -> None:
        """
        Args:
            every_n_steps: Log after every this many training steps (null: by epochs only).
            every_n_epochs: Log after every this many training epochs (null: by steps only).
            num_clips: The first this many val clips (the deterministic val view) are generated.
            seed: Seed of the generation noise: each clip draws from its own generator, seeded by
                ``seed`` and its key (the same noise at every generation and any batch size).
            i3d_weights: Local FVD detector weights (null: no FVD, media only).
            inception_weights: Local FID InceptionV3 weights (null: no FID).
            fvd_detector: ``inception_i3d`` or ``torchscript``.
            torchscript_preprocessing: ``drivelaw`` or ``detector`` (TorchScript I3D call convention).
            fvd_frame_size: Frame size fed to I3D (224).
            fid_image_size: Image size fed to InceptionV3 (299).
            metrics: Which of ``fid``, ``fvd`` to compute (null: both, where weights are given).
            min_samples: Fewest samples per side (null: feature dims + 1, i.e. > 400 clips for FVD;
                a small subset then logs media only and says so once).
            allow_random_weights: Tests only: detectors without weights keep random weights.
            sampling_steps: Euler steps of the generation (null: the model's own).
            output_dir: Folder for the mp4 files (default ``<default_root_dir>/media``).
        """
        super().__init__()
        if every_n_steps is None and every_n_epochs is None:
            raise ValueError("FVDLogger needs every_n_steps or every_n_epochs")
        if num_clips < 1:
            raise ValueError(f"num_clips={num_clips} must be >= 1")
        self.every_n_steps, self.every_n_epochs = every_n_steps, every_n_epochs
        self.num_clips, self.seed, self.sampling_steps, self.output_dir = num_clips, seed, sampling_steps, output_dir
        # sync_on_compute=False: only rank zero scores, and it must not wait for the others.
        self.frechet, self.skipped = build_frechet_metrics(
            ["fid", "fvd"] if metrics is None else list(metrics), i3d_weights, inception_weights, fvd_detector,
            torchscript_preprocessing, fvd_frame_size, fid_image_size, 64, allow_random_weights, min_samples,
            sync_on_compute=False,
        )
        self.clips: list[dict] | None = None
        self.last_step = -1
        self.reported: set[str] = set()

    # -- when -------------------------------------------------------------------------------------

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if self.every_n_steps and step > 0 and step % self.every_n_steps == 0 and step != self.last_step:
            self.run(trainer, pl_module)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        if self.every_n_epochs and (trainer.current_epoch + 1) % self.every_n_epochs == 0 and trainer.global_step != self.last_step:
            self.run(trainer, pl_module)

    # -- what -------------------------------------------------------------------------------------

    def val_subset(self, trainer) -> list[dict]:
        """The first ``num_clips`` val examples, as CPU batches (read once, then reused)."""
        if self.clips is None:
            datamodule = trainer.datamodule
            loader = datamodule.val_dataloader() if datamodule is not None else trainer.val_dataloaders
            self.clips, count = [], 0
            for batch in [] if loader is None else loader:
                batch = take_rows(batch, self.num_clips - count)
                self.clips.append(batch)
                count += batch_size_of(batch)
                if count >= self.num_clips:
                    break
        return self.clips

    def run(self, trainer, pl_module) -> None:
        self.last_step = trainer.global_step
        # A sharded DiT (FSDP2) gathers its weights from every rank in each forward, so every rank
        # generates (its own first clips, as many batches as the rank with fewest); rank zero alone
        # scores, writes and logs. Unsharded, rank zero generates alone and the others go on.
        sharded = is_sharded(pl_module.sampling_dit)
        if not trainer.is_global_zero and not sharded:
            return
        subset = self.val_subset(trainer)
        if sharded:
            subset = subset[: fewest_on_any_rank(len(subset), pl_module.device)]
        if not subset or "video" not in subset[0]:
            if "subset" not in self.reported:
                rank_zero_info("FVDLogger: no val clips with pixel video to generate from; nothing logged")
                self.reported.add("subset")
            return
        history = int(pl_module.hparams.history_frames)
        folder = media_folder(trainer, self.output_dir, "generations")
        for metric in self.frechet.values():
            metric.to(pl_module.device).reset()
        was_training = pl_module.training
        pl_module.eval()
        rows, clips, frames = [], 0, 0
        try:
            for cpu_batch in subset:
                batch = on_device(trainer, cpu_batch, pl_module.device)  # uint8 frames to floats, as the loop does
                generator = keyed_generators(batch["key"], f"fvd-logger-{self.seed}")  # per clip, as VideoMetricsReport
                with trainer.precision_plugin.forward_context():
                    generated = pl_module.generate(batch, steps=self.sampling_steps, generator=generator)["video"]
                if not trainer.is_global_zero:
                    continue
                truth = batch["video"]
                length = min(generated.shape[2], truth.shape[2])
                real, fake = truth[:, :, history:length].float(), generated[:, :, history:length].float().clamp(-1, 1)
                for metric in self.frechet.values():
                    metric.update(real, real=True)
                    metric.update(fake, real=False)
                clips, frames = clips + real.shape[0], frames + real.shape[0] * real.shape[2]
                for row, key in enumerate(batch["key"]):
                    both = side_by_side(to_uint8_frames(truth[row]), to_uint8_frames(generated[row]), history)
                    path = folder / f"{key.replace('/', '_')}.mp4"
                    path.write_bytes(encode_mp4(both, pl_module.batch_fps(batch)))
                    rows.append((key, batch["prompt"][row], path))
        finally:
            pl_module.train(was_training)
        if not trainer.is_global_zero:
            return
        numbers = {"val/generated_clips": float(clips)}
        for name, unit, samples in (("fid", "frames", frames), ("fvd", "clips", clips)):
            if name in self.frechet:
                value, why = frechet_result(self.frechet[name], samples, unit)
                if value is not None:
                    numbers[f"val/{name}"] = value
                elif name not in self.reported:
                    rank_zero_info(f"FVDLogger: {name.upper()} not logged: {why}")
                    self.reported.add(name)
            elif name not in self.reported:
                rank_zero_info(f"FVDLogger: {name.upper()} {self.skipped[name]}")
                self.reported.add(name)
        log_numbers(trainer, numbers)
        if wandb_loggers(trainer):
            import wandb

            table = wandb.Table(columns=["key", "prompt", "step", "ground truth | generated"])
            for key, prompt, path in rows:
                table.add_data(key, prompt, trainer.global_step, wandb.Video(str(path), caption=key))
            log_media(trainer, {"val/generations": table})


# ---------------------------------------------------------------------------------------------
# BEV trajectory plots
# ---------------------------------------------------------------------------------------------


class TrajectoryPlotLogger(Callback):
    def __init__(self, every_n_validations: int = 1, num_samples: int = 8, output_dir: str | None = None) -> None:
        """
        Args:
            every_n_validations: Plot on every this many validation runs (sanity checks not counted).
            num_samples: The first this many val samples of rank zero are plotted.
            output_dir: Folder for the PNG files (default ``<default_root_dir>/media``).
        """
        super().__init__()
        if every_n_validations < 1 or num_samples < 1:
            raise ValueError(f"every_n_validations={every_n_validations} and num_samples={num_samples} must be >= 1")
        self.every_n_validations, self.num_samples, self.output_dir = every_n_validations, num_samples, output_dir
        self.validations = 0
        self.active = False
        self.samples: list[dict] = []

    def on_validation_epoch_start(self, trainer, pl_module) -> None:
        self.samples = []
        self.active = False
        if trainer.sanity_checking:
            return
        self.validations += 1
        self.active = trainer.is_global_zero and self.validations % self.every_n_validations == 0

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if not self.active or len(self.samples) >= self.num_samples or "trajectory" not in batch:
            return
        plan = plan_of(outputs, pl_module, batch)
        if plan is None:
            return
        (plan,), batch = real_values(batch, plan), real_part(batch)  # padding rows repeat samples (drivelaw.data.padding)
        plan = plan.detach().float().cpu().numpy()
        for row, key in enumerate(batch["key"][: self.num_samples - len(self.samples)]):
            self.samples.append(
                {
                    "key": key,
                    "plan": plan[row],
                    "truth": batch["trajectory"][row].float().cpu().numpy(),
                    "history": batch["history_poses"][row].float().cpu().numpy() if "history_poses" in batch else None,
                    "agents": batch["agents"][row, 0].float().cpu().numpy() if "agents" in batch else None,
                    "map": batch["map"][row] if "map" in batch else None,
                    "ego_shape": batch["ego_shape"][row].float().cpu().numpy() if "ego_shape" in batch else None,
                }
            )

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        if not self.active or not self.samples:
            return
        folder = media_folder(trainer, self.output_dir, "trajectories")
        paths = []
        for sample in self.samples:
            image = draw_bev(sample["plan"], sample["truth"], sample["history"], sample["agents"], sample["map"], sample["ego_shape"])
            path = folder / f"{sample['key'].replace('/', '_')}.png"
            cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
            paths.append((sample["key"], path))
        self.samples = []
        if wandb_loggers(trainer):
            import wandb

            images = [wandb.Image(str(path), caption=f"{key}: GT green, plan red") for key, path in paths]
            log_media(trainer, {"val/trajectories": images})
