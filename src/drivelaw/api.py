"""``drivelaw.api``: the facade for notebooks and scripts, on the code the CLI runs.

::

    from drivelaw import api

    world = api.DriveLaW.from_config("configs/stage2.yaml", "configs/tiny.yaml")      # as `drivelaw fit` builds it
    world = api.DriveLaW.from_checkpoint("outputs/tiny/stage2/.../last.ckpt")        # as `drivelaw predict` loads it
    batch = next(world.batches("val"))
    out = world.generate(batch, reinjection=True)          # video (B, 3, T, H, W) in [-1, 1], pixel masks
    planner = api.DriveLaW.from_config("configs/stage3.yaml", "configs/tiny.yaml")
    features = planner.features(batch)                      # [(B, N, C)] per block, at the denoise step
    plan = planner.plan(batch)                              # (B, 8, 3): x, y (m), heading (rad)
    image = api.draw_batch_bev(batch, 0, plan[0].numpy())       # BEV: map, agents, truth, plan

A model is built by :class:`~drivelaw.commands.lightning.DriveLawCLI` (configs stack as on the
command line, ``auto`` checkpoints resolve the same way) or loaded by Lightning's
``load_from_checkpoint`` from the hyperparameters the checkpoint holds; batches come from the
model's own DataModule, so what a notebook shows is what ``fit`` / ``test`` / ``predict`` see.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import numpy as np
import torch
from lightning.fabric.utilities.apply_func import move_data_to_device

from drivelaw.callbacks.noise_reinjection import NoiseReinjection
from drivelaw.callbacks.planning_writer import draw_batch_bev, draw_bev
from drivelaw.callbacks.video_writer import to_uint8_frames
from drivelaw.checkpoint_files import read_checkpoint
from drivelaw.data.clip import Clip
from drivelaw.data.pipeline import expand_shards
from drivelaw.data.preview import iter_clips as open_clips
from drivelaw.errors import ConfigError

__all__ = ["DriveLaW", "open_clips", "frames_grid", "draw_bev", "draw_batch_bev", "pca_rgb", "token_grid", "newest_checkpoint"]

PARENT_CHECKPOINTS = ("video_checkpoint", "init_checkpoint")
"""Hyperparameters that name a parent stage's checkpoint; its weights are in the child's state dict too."""


def _import_drivelaw_class(class_path: str | None, checkpoint: str | Path) -> None:
    """Import the module of a drivelaw class a checkpoint names, so that Lightning, which only
    instantiates classes already imported, accepts it; classes from elsewhere the caller imports."""
    if class_path is None:
        return
    if not class_path.startswith("drivelaw."):
        raise ConfigError(f"checkpoint {checkpoint} names {class_path}, not a drivelaw class; import its module "
                          "yourself and load it with Lightning's load_from_checkpoint")  # fmt: skip
    importlib.import_module(class_path.rpartition(".")[0])


def newest_checkpoint(folder: str | Path) -> Path | None:
    """The newest ``last*.ckpt`` under ``folder`` (what ``--ckpt_path last`` and ``auto`` pick), or None."""
    from drivelaw.commands.lightning import newest_checkpoint as newest

    return newest(Path(folder))


@dataclass
class DriveLaW:
    """A drivelaw LightningModule (video model, planner or baseline) with its DataModule, on ``device``."""

    model: L.LightningModule
    datamodule: L.LightningDataModule | None = None

    # -- building -------------------------------------------------------------------------------

    @classmethod
    def from_config(cls, *configs: str | Path, overrides: Sequence[str] = (), checkpoint: str | Path | None = None,
                    device: str = "cpu") -> DriveLaW:  # fmt: skip
        """Model and DataModule from stacked configs (later ones win) and ``--key=value`` overrides,
        exactly as ``drivelaw fit --config A --config B ...`` builds them (untrained unless the config
        loads weights); ``checkpoint`` then loads a Lightning checkpoint's weights into the model."""
        from drivelaw.commands.lightning import DriveLawCLI

        args = [part for config in configs for part in ("--config", str(config))]
        cli = DriveLawCLI(args=[*args, *overrides, "--trainer.logger=false"], run=False)
        world = cls(cli.model, cli.datamodule)
        if checkpoint is not None:
            world.load_weights(checkpoint)
        return world.to(device)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", **overrides) -> DriveLaW:
        """Model and DataModule from a Lightning checkpoint (a file, or an FSDP2 folder of shards),
        built from the hyperparameters saved in it with Lightning's own instantiator (what
        ``load_from_checkpoint`` does), read once; ``overrides`` replace some
        (``action_noise_scale=1.0``). A parent checkpoint they name is not read: its weights are in this one's."""
        from lightning.pytorch.cli import instantiate_module

        if not Path(path).exists():
            raise ConfigError(f"checkpoint {path} does not exist; give a last.ckpt (api.newest_checkpoint(folder) finds one)")
        saved = read_checkpoint(path)
        hparams = {k: v for k, v in saved.get("hyper_parameters", {}).items() if k != "_instantiator"}
        if "_class_path" not in hparams:
            raise ConfigError(f"checkpoint {path} has no _class_path in its hyper_parameters: it was not written by drivelaw fit")
        _import_drivelaw_class(hparams["_class_path"], path)
        defaults = {name: "none" for name in PARENT_CHECKPOINTS if hparams.get(name) not in (None, "none")}
        world = cls(instantiate_module(L.LightningModule, {**hparams, **defaults, **overrides}))
        world.load_weights(saved)
        data = {k: v for k, v in saved.get("datamodule_hyper_parameters", {}).items() if k != "_instantiator"}
        if "_class_path" in data:
            _import_drivelaw_class(data["_class_path"], path)
            world.datamodule = instantiate_module(L.LightningDataModule, data)
        return world.to(device)

    def load_weights(self, checkpoint: str | Path | dict) -> None:
        """Load a Lightning checkpoint (a path, or the loaded dict) into the model as Lightning's
        trainer restores one: ``on_load_checkpoint``, then ``load_state_dict`` with ``strict_loading``;
        a planner kept with an EMA then plans with the averaged weights."""
        if not isinstance(checkpoint, dict):
            checkpoint = read_checkpoint(checkpoint)
        self.model.on_load_checkpoint(checkpoint)
        self.model.load_state_dict(checkpoint["state_dict"], strict=self.model.strict_loading)
        if callable(getattr(self.model, "use_averaged_weights", None)):  # a planner with an EMA plans with it, as its tests did
            self.model.use_averaged_weights(True)

    def to(self, device: str | torch.device) -> DriveLaW:
        self.model.to(device).eval()
        return self

    @property
    def device(self) -> torch.device:
        return self.model.device

    # -- data -----------------------------------------------------------------------------------

    def shards(self, split: str = "val") -> list[str]:
        """The shard files ``split`` reads (synthetic shards are rendered on first use)."""
        patterns = self.datamodule.split_shards(split) if self.datamodule is not None else None
        if not patterns:
            raise ConfigError(f"the DataModule has no {split} shards; set data.init_args.{split}_shards")
        return [str(p) for p in expand_shards(patterns)]

    def batches(self, split: str = "val", limit: int | None = None) -> Iterator[dict]:
        """Batches of ``split`` as the trainer sees them (the model's view, on the model's device)."""
        datamodule = self.datamodule
        datamodule.prepare_data()
        datamodule.setup({"train": "fit", "val": "validate", "test": "test"}.get(split, "predict"))
        loader = {"train": datamodule.train_dataloader, "val": datamodule.val_dataloader,
                  "test": datamodule.test_dataloader}.get(split, datamodule.predict_dataloader)()  # fmt: skip
        for index, batch in enumerate(loader):
            if limit is not None and index >= limit:
                break
            yield self._on_device(batch)

    def example(self, clip: Clip, anchor: int | None = None) -> dict:
        """A planning DataModule's example of one clip at frame ``anchor`` (default: the first valid
        anchor) as a batch of one on the model's device: history frames, ego status, trajectory,
        agents and map in the anchor's ego frame, command and prompt, as the loaders build it."""
        from drivelaw.data.collate import collate_clips

        view = self.datamodule.make_view("val") if self.datamodule is not None else None
        if not hasattr(view, "valid_anchors"):
            raise ConfigError("example() needs a planning DataModule (a stage-3 config); use batches() for video clips")
        if anchor is None:
            anchors = view.valid_anchors(clip.timestamps_us)
            if not len(anchors):
                raise ConfigError(f"clip {clip.key} is too short for the planning view (it has no valid anchor)")
            anchor = int(anchors[0])
        return self._on_device(collate_clips([view.example(clip, anchor)]))

    def _on_device(self, batch: dict) -> dict:
        """A collated batch as the trainer hands it to the model: on its device, then the
        DataModule's ``on_after_batch_transfer`` (uint8 frames to [-1, 1] floats)."""
        return self.datamodule.on_after_batch_transfer(move_data_to_device(batch, self.device), 0)

    # -- models ---------------------------------------------------------------------------------

    def _need(self, method: str) -> None:
        if not hasattr(self.model, method):
            raise ConfigError(f"{type(self.model).__name__} has no {method}(): load a "
                              f"{'video model (stage 1/2)' if method == 'generate' else 'planner (stage 3)'}")  # fmt: skip

    def generate(self, batch: dict, reinjection: bool | NoiseReinjection = False, steps: int | None = None, seed: int = 0) -> dict:
        """Frames after the batch's conditioning frames: ``video`` ``(B, 3, T, H, W)`` in [-1, 1]
        (the first ``history_frames`` are the decoded conditioning frames), ``latents``, ``dit_calls``;
        with ``reinjection`` (True: the paper's beta 1, strength 0.3, 3 steps; or a configured
        :class:`NoiseReinjection`) also ``pixel_masks``: the high-frequency masks of its steps."""
        self._need("generate")
        callback = NoiseReinjection() if reinjection is True else reinjection or None
        generator = torch.Generator(self.device).manual_seed(seed)
        hook = callback.install(self.model) if callback is not None else None
        if hook is not None:
            hook.keep_masks = True
        try:
            out = self.model.generate(batch, steps=steps, generator=generator,
                                      hooks=[hook] if hook is not None else [])  # fmt: skip
        finally:
            if callback is not None:
                callback.remove(self.model)
        if hook is not None:
            out["pixel_masks"] = hook.pixel_masks
        return out

    @torch.no_grad()
    def features(self, batch: dict, denoise_step: int | None = None) -> list[torch.Tensor]:
        """The planner's scene features ``[(B, N, C)]`` per level (Video DiT blocks at the denoise
        step, or the ResNet / VLM / pixel source), with the future noise drawn per sample key as in
        ``drivelaw test``; raw, before ``feature_norm``. ``denoise_step`` takes the Video DiT's
        features at another step of the same schedule (1 = the first) for this call only."""
        self._need("compute_features")
        if denoise_step is None:
            return self.model.compute_features(batch, keyed=True)
        source = getattr(self.model, "features", None)
        if not hasattr(source, "denoise_step") or "features" in batch:
            raise ConfigError("denoise_step applies to Video DiT features computed from frames, not to this source or to feature shards")
        if not 1 <= denoise_step <= source.sampling_steps:
            raise ConfigError(f"denoise_step={denoise_step} must be in 1..{source.sampling_steps} (the schedule's steps)")
        kept, source.denoise_step = source.denoise_step, denoise_step
        try:
            return self.model.compute_features(batch, keyed=True)
        finally:
            source.denoise_step = kept

    def feature_maps(self, batch: dict, denoise_step: int | None = None) -> list[torch.Tensor]:
        """:meth:`features` as per-frame grids ``[(B, T, h, w, C)]``: Video DiT tokens over the
        history and future latent frames it keeps, ResNet / pixel tokens over the history frames."""
        self._need("compute_features")
        representation = self.model.hparams.representation
        if representation == "vlm":
            raise ConfigError("a VLM's hidden states are a token sequence, not a grid over the frames")
        history = batch["history"].shape[2]  # (B, 3, T, H, W)
        frames = history
        if representation == "video":
            source = self.model.features
            frames = {"all": history + source.future_frames, "history": history, "future": source.future_frames}[source.tokens]
        aspect = batch["history"].shape[-1] / batch["history"].shape[-2]
        levels = self.features(batch, denoise_step)
        return [torch.stack([token_grid(sample, frames, aspect) for sample in level]) for level in levels]

    @torch.no_grad()  # a trainable baseline's plan would carry grad, and .numpy() refuses that
    def plan(self, batch: dict) -> torch.Tensor:
        """Trajectories ``(B, H, 3)`` (x, y in m, heading in rad; anchor ego frame), the plans
        ``drivelaw test`` scores."""
        self._need("plan")
        return self.model.plan(batch)


def frames_grid(frames: np.ndarray | torch.Tensor, columns: int = 8, pad: int = 2) -> np.ndarray:
    """A grid image ``uint8 (H', W', 3)`` of frames given as ``uint8 (T, H, W, 3)`` or as a model
    video ``(3, T, H, W)`` in [-1, 1]; ``columns`` frames per row."""
    if isinstance(frames, torch.Tensor):
        frames = to_uint8_frames(frames)
    frames = np.asarray(frames)
    rows = -(-len(frames) // columns)
    height, width = frames.shape[1:3]
    grid = np.full((rows * (height + 2 * pad), columns * (width + 2 * pad), 3), 255, np.uint8)
    for index, frame in enumerate(frames):
        top, left = (index // columns) * (height + 2 * pad) + pad, (index % columns) * (width + 2 * pad) + pad
        grid[top : top + height, left : left + width] = frame
    return grid


def token_grid(tokens: torch.Tensor, frames: int, aspect: float) -> torch.Tensor:
    """Feature tokens ``(N, C)`` ordered (frame, row, column) -> ``(frames, h, w, C)``, the per-frame
    grid taken as the factorization of ``N / frames`` closest to ``aspect`` = width / height."""
    per_frame = tokens.shape[0] // frames
    if per_frame * frames != tokens.shape[0]:
        raise ValueError(f"{tokens.shape[0]} tokens do not split into {frames} frames")
    rows = min((r for r in range(1, per_frame + 1) if per_frame % r == 0), key=lambda r: abs(per_frame / r / r - aspect))
    return tokens.reshape(frames, rows, per_frame // rows, tokens.shape[-1])


def pca_rgb(features: torch.Tensor) -> np.ndarray:
    """The top 3 principal components of features ``(..., C)`` as RGB in [0, 1] ``(..., 3)``
    (paper Fig. 6): each component min-max scaled over all the tokens given."""
    flat = features.reshape(-1, features.shape[-1]).double()
    centered = flat - flat.mean(0)
    _, _, components = torch.linalg.svd(centered, full_matrices=False)
    projected = centered @ components[:3].T  # (N, 3)
    low, high = projected.min(0).values, projected.max(0).values
    rgb = (projected - low) / (high - low).clamp_min(1e-12)
    return rgb.reshape(*features.shape[:-1], 3).float().detach().cpu().numpy()  # features may be on the GPU, or carry grad
