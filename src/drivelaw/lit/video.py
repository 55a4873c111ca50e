"""``VideoWorldModel``: DriveLaW-Video training (stages 1 and 2) and generation.

Flow matching with token-wise noise (paper sec. 4.1): each latent token draws its own
sigma ~ U[0, 1]; the leading latent frames that hold the ``history_frames`` conditioning frames
stay clean (sigma 0) and carry no loss. The DiT predicts v = eps - x0. The VAE and T5 are frozen
and never saved in checkpoints (they are rebuilt from ``preset`` / ``pretrained``); batches may
carry precomputed ``latents`` and ``prompt_embeds`` (``drivelaw preprocess``), in which case
neither runs in the loop.

Generation: Euler over ``sampling_steps`` on a shifted schedule with the conditioning tokens
kept clean, optional classifier-free guidance, step hooks (``self.sampling_hooks``, where the
``NoiseReinjection`` callback installs its hook) and hybrid decoding at ``hybrid_t1``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence

import lightning as L
import torch
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable

from drivelaw.diffusion.flow import (
    add_noise,
    conditioning_frame_mask,
    flow_matching_loss,
    sample_token_sigmas,
    velocity_target,
)
from drivelaw.diffusion.sampler import FlowEulerSampler, guided, hybrid_decode
from drivelaw.diffusion.schedules import resolution_shift
from drivelaw.models.build import build_video_models
from drivelaw.models.fingerprint import check_latent_provenance
from drivelaw.models.presets import PresetName

FROZEN_PREFIXES = ("vae.", "text.")


class VideoWorldModel(L.LightningModule):
    def __init__(
        self,
        preset: PresetName = "paper",
        pretrained: str | None = None,
        init_checkpoint: str | None = None,
        history_frames: int = 9,
        optimizer: OptimizerCallable = torch.optim.AdamW,
        lr_scheduler: LRSchedulerCallable | None = None,
        ema_decay: float | None = None,
        gradient_checkpointing: bool = False,
        prompt_dropout: float = 0.0,
        sampling_steps: int = 30,
        sampling_shift: float | None = None,
        guidance_scale: float = 1.0,
        hybrid_t1: float | None = None,
        seed: int = 0,
    ) -> None:
        """
        Args:
            preset: Model sizes when ``pretrained`` is null: ``tiny`` (CPU) or ``paper``.
            pretrained: Local diffusers LTX-Video folder (vae/, transformer/, text_encoder/, tokenizer/).
            init_checkpoint: A drivelaw checkpoint whose Video DiT initializes this one (stage 1 -> 2).
            history_frames: Conditioning (past) pixel frames; 1 + 8k aligns them with whole latent frames.
            optimizer: Optimizer of the Video DiT (paper: AdamW, lr 1e-5, weight decay 5e-2).
            lr_scheduler: Optional learning-rate scheduler, stepped every optimizer step.
            ema_decay: Keep an EMA of the DiT with this decay and sample with it (null: no EMA).
            gradient_checkpointing: Recompute DiT block activations in the backward pass.
            prompt_dropout: Probability of training on the empty prompt (enables guidance).
            sampling_steps: Euler steps at generation (paper: 30).
            sampling_shift: Time shift of the schedule; null uses LTX's resolution-dependent rule.
            guidance_scale: Classifier-free guidance scale (1: off).
            hybrid_t1: Stop the latent schedule at this noise level and decode D(z_t1, t1) (null: off).
            seed: Seed of the random initialization when ``pretrained`` is null.
        """
        super().__init__()
        self.save_hyperparameters(ignore=["optimizer", "lr_scheduler"])
        if history_frames < 1:
            raise ValueError(f"history_frames must be >= 1, got {history_frames}")
        if not 0.0 <= prompt_dropout < 1.0:
            raise ValueError(f"prompt_dropout must be in [0, 1), got {prompt_dropout}")
        if hybrid_t1 is not None and not 0.0 < hybrid_t1 < 1.0:
            raise ValueError(f"hybrid_t1 must be in (0, 1), got {hybrid_t1}")
        models = build_video_models(preset, pretrained, seed=seed)
        self.vae, self.dit, self.text = models.vae, models.dit, models.text
        if init_checkpoint:
            load_dit_weights(self.dit, init_checkpoint)
        self.dit.set_gradient_checkpointing(gradient_checkpointing)
        self.ema = None
        if ema_decay is not None:
            self.ema = torch.optim.swa_utils.AveragedModel(
                copy.deepcopy(self.dit), multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(ema_decay)
            )
            self.ema.requires_grad_(False)
        self.optimizer = optimizer
        self.lr_scheduler = lr_scheduler
        self.sampler = FlowEulerSampler(sampling_steps)
        self.sampling_hooks: list[Callable] = []

    def setup(self, stage: str) -> None:
        # Latent shards (LatentDataModule) must come from this model's frozen VAE and text encoder.
        datamodule = getattr(self._trainer, "datamodule", None)
        check_latent_provenance(getattr(datamodule, "provenance", None), vae=self.vae, text_encoder=self.text)

    # -- geometry ------------------------------------------------------------------------------

    @property
    def history_latent_frames(self) -> int:
        """Latent frames that hold the conditioning frames (causal VAE: frame 0, then groups of 8)."""
        return self.vae.latent_frames(self.hparams.history_frames)

    # -- inputs --------------------------------------------------------------------------------

    def encode_batch(self, batch: dict, drop_prompts: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(latents (B, C, F, h, w), prompt embeds (B, L, D), prompt mask (B, L)) from raw or cached inputs."""
        latents = batch["latents"] if "latents" in batch else self.vae.encode(batch["video"])
        if "prompt_embeds" in batch:
            embeds, mask = batch["prompt_embeds"], batch["prompt_mask"]
        else:
            embeds, mask = self.text(list(batch["prompt"]))
        if drop_prompts and self.hparams.prompt_dropout > 0:
            empty_embeds, empty_mask = self.text([""] * latents.shape[0])
            drop = torch.rand(latents.shape[0], device=latents.device) < self.hparams.prompt_dropout
            embeds = torch.where(drop.view(-1, 1, 1), empty_embeds.to(embeds.dtype), embeds)
            mask = torch.where(drop.view(-1, 1), empty_mask.to(mask.dtype), mask)
        return latents.to(self.dtype), embeds.to(self.dtype), mask

    @staticmethod
    def batch_fps(batch: dict) -> float:
        fps = batch["fps"]
        return float(fps[0] if isinstance(fps, (list, tuple, torch.Tensor)) else fps)

    # -- training ------------------------------------------------------------------------------

    def flow_loss(self, batch: dict, generator: torch.Generator | None = None, drop_prompts: bool = False) -> torch.Tensor:
        latents, embeds, mask = self.encode_batch(batch, drop_prompts=drop_prompts)
        batch_size, _, frames, height, width = latents.shape
        if self.history_latent_frames >= frames:
            raise ValueError(
                f"history_frames={self.hparams.history_frames} fill all {frames} latent frames; "
                "lower history_frames or raise the data's num_frames"
            )
        sigma, loss_mask = sample_token_sigmas(
            (batch_size, frames, height, width), self.history_latent_frames, generator=generator, device=latents.device
        )
        noise = torch.randn(latents.shape, generator=generator, device=latents.device, dtype=latents.dtype)
        noisy = add_noise(latents, noise, sigma)
        velocity = self.dit(noisy, sigma.to(latents.dtype), embeds, mask, self.batch_fps(batch))
        return flow_matching_loss(velocity, velocity_target(latents, noise), loss_mask)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        loss = self.flow_loss(batch, drop_prompts=True)
        self.log("train/loss", loss, prog_bar=True, batch_size=len(batch["key"]))
        return loss

    def validation_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        # A fixed generator per batch makes validation losses comparable across epochs.
        generator = torch.Generator(self.device).manual_seed(10_000 + batch_idx)
        loss = self.flow_loss(batch, generator=generator)
        self.log("val/loss", loss, prog_bar=True, batch_size=len(batch["key"]), sync_dist=True)
        return loss

    def test_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        generator = torch.Generator(self.device).manual_seed(20_000 + batch_idx)
        loss = self.flow_loss(batch, generator=generator)
        self.log("test/loss", loss, batch_size=len(batch["key"]), sync_dist=True)
        return loss

    def on_train_batch_end(self, outputs, batch, batch_idx) -> None:
        if self.ema is not None:
            self.ema.update_parameters(self.dit)

    def configure_optimizers(self):
        optimizer = self.optimizer(self.dit.parameters())
        if self.lr_scheduler is None:
            return optimizer
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": self.lr_scheduler(optimizer), "interval": "step"}}

    # -- generation ----------------------------------------------------------------------------

    @property
    def sampling_dit(self):
        return self.ema.module if self.ema is not None else self.dit

    @torch.no_grad()
    def generate(
        self,
        batch: dict,
        steps: int | None = None,
        hooks: Sequence[Callable] | None = None,
        generator: torch.Generator | None = None,
        decode: bool = True,
    ) -> dict:
        """Predict the frames after the conditioning frames of ``batch``.

        Returns ``latents`` (normalized, ``(B, C, F, h, w)``), ``sigma_end``, ``dit_calls`` and, with
        ``decode``, ``video`` ``(B, 3, T, H, W)`` in [-1, 1] whose first ``history_frames`` frames are
        the decoded conditioning frames.
        """
        latents, embeds, mask = self.encode_batch(batch)
        batch_size, _, frames, height, width = latents.shape
        fps = self.batch_fps(batch)
        clean_mask = conditioning_frame_mask((batch_size, frames, height, width), self.history_latent_frames, latents.device)
        dit = self.sampling_dit

        def denoise_with(prompt_embeds, prompt_mask):
            return lambda x, sigma: dit(x, sigma.to(x.dtype), prompt_embeds, prompt_mask, fps)

        denoise = denoise_with(embeds, mask)
        if self.hparams.guidance_scale != 1.0:
            empty_embeds, empty_mask = self.text([""] * batch_size)
            denoise = guided(denoise, denoise_with(empty_embeds.to(embeds.dtype), empty_mask), self.hparams.guidance_scale)
        shift = self.hparams.sampling_shift or resolution_shift(frames * height * width)
        t1 = self.hparams.hybrid_t1 or 0.0
        self.sampler.set_timesteps(steps or self.hparams.sampling_steps, shift=shift, end=t1)
        noise = torch.randn(latents.shape, generator=generator, device=latents.device, dtype=latents.dtype)
        result = self.sampler.sample(
            denoise,
            noise,
            clean_latents=latents,
            clean_mask=clean_mask,
            hooks=self.sampling_hooks if hooks is None else hooks,
            generator=generator,
        )
        out = {"latents": result.latents, "sigma_end": result.sigma_end, "dit_calls": result.velocities_evaluated}
        if decode:
            if t1 > 0:
                out["video"] = hybrid_decode(self.vae.decode, result.latents, t1)
            else:
                out["video"] = self.vae.decode(result.latents)
        return out

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        generator = torch.Generator(self.device).manual_seed(30_000 + batch_idx)
        out = self.generate(batch, generator=generator)
        return {
            "key": batch["key"],
            "prompt": batch["prompt"],
            "fps": self.batch_fps(batch),
            "history_frames": self.hparams.history_frames,
            "generated": out["video"],
            "ground_truth": batch.get("video"),
            "dit_calls": out["dit_calls"],
        }

    # -- checkpoints: the frozen VAE and T5 are rebuilt, not saved -----------------------------

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        state = checkpoint["state_dict"]
        for key in [k for k in state if k.startswith(FROZEN_PREFIXES)]:
            del state[key]

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        state = checkpoint["state_dict"]
        for key, value in self.state_dict().items():
            if key.startswith(FROZEN_PREFIXES):
                state.setdefault(key, value)


def load_dit_weights(dit: torch.nn.Module, checkpoint_path: str) -> None:
    """Copy the Video DiT weights of a drivelaw checkpoint into ``dit`` (shapes must match)."""
    import os

    if not os.path.isfile(checkpoint_path):
        raise FileNotFoundError(f"init_checkpoint {checkpoint_path!r} does not exist (a stage-1 drivelaw .ckpt)")
    checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=True)
    prefix = "dit."
    state = {k[len(prefix) :]: v for k, v in checkpoint["state_dict"].items() if k.startswith(prefix)}
    if not state:
        raise ValueError(f"init_checkpoint {checkpoint_path!r} holds no Video DiT weights (no 'dit.' keys)")
    missing, unexpected = dit.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"init_checkpoint {checkpoint_path!r} does not fit this Video DiT: missing {missing[:3]}, "
            f"unexpected {unexpected[:3]}; was it trained with another preset?"
        )
