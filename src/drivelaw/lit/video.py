"""``VideoWorldModel``: DriveLaW-Video training (stages 1 and 2) and generation.

Flow matching with token-wise noise (paper sec. 4.1): each latent token draws its own
sigma ~ U[0, 1]; the leading latent frames that hold the ``history_frames`` conditioning frames
stay clean (sigma 0) and carry no loss. The DiT predicts v = eps - x0. The VAE and T5 are frozen
and never saved in checkpoints (they are rebuilt from ``preset`` / ``pretrained``); batches may
carry precomputed ``latents`` and ``prompt_embeds`` (``drivelaw preprocess``), in which case
neither runs in the loop.

Generation: Euler over ``sampling_steps`` on LTX-Video's schedule (read from the ``pretrained``
folder's ``scheduler/``, LTX-Video 0.9.1's otherwise) with the conditioning tokens kept clean,
optional classifier-free guidance (against ``negative_prompt``, else the empty prompt), step hooks
(``self.sampling_hooks``, where the ``NoiseReinjection`` callback installs its hook) and hybrid
decoding (``hybrid_t1``: the timestep-conditioned decoder takes the last step in pixel space, as
LTX-Video's pipeline does). The released DriveLaW-Video inference (diffusers' ``LTXConditionPipeline``)
adds what ``conditioning_noise_scale``, ``anchor_frame``, ``rope_frame_position`` / ``rope_fps``,
``prompt_tokens`` / ``prompt_mask_in_encoder`` and ``conditioning_latents`` switch on; all of them are
off by default (``configs/official/video_predict.yaml`` sets the released values).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Literal

import lightning as L
import torch
from diffusers.utils.torch_utils import randn_tensor
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable

from drivelaw.checkpoint_files import checkpoint_file, load_checkpoint_file
from drivelaw.data.padding import batch_weight
from drivelaw.diffusion.anchor import AnchorFrame, anchored
from drivelaw.diffusion.flow import (
    add_noise,
    conditioning_frame_mask,
    flow_matching_loss,
    sample_token_sigmas,
    velocity_target,
)
from drivelaw.diffusion.keyed_noise import (
    KeyedDraws,
    check_training_noise,
    draw_rand,
    draw_randn,
    keyed_generators,
    training_draws,
)
from drivelaw.diffusion.sampler import FlowEulerSampler, guided
from drivelaw.diffusion.schedules import FlowSchedule, SamplingSchedule, build_sampling_schedule
from drivelaw.distributed import parallelize_for_trainer, reshard, sharded_init_device
from drivelaw.errors import ConfigError
from drivelaw.lit.frozen_parts import keep_out_of_state_dict
from drivelaw.lit.lr_schedules import step_schedule
from drivelaw.lit.nonfinite import NonFiniteLossGuard, check_max_nonfinite_steps
from drivelaw.lit.vae_cache import resolve_vae
from drivelaw.models.build import build_video_models, frozen_torch_dtype
from drivelaw.models.fingerprint import check_latent_provenance, model_fingerprint
from drivelaw.models.presets import PresetName

FROZEN_PREFIXES = ("vae.", "text.")


class VideoWorldModel(NonFiniteLossGuard, L.LightningModule):
    FROZEN_PREFIXES = FROZEN_PREFIXES
    """State-dict prefixes of the frozen VAE and T5: rebuilt from the config, never saved."""

    def __init__(
        self,
        preset: PresetName = "paper",
        pretrained: str | None = None,
        vae: str | None = None,
        init_checkpoint: str | None = None,
        history_frames: int = 9,
        optimizer: OptimizerCallable = torch.optim.AdamW,
        lr_scheduler: LRSchedulerCallable | None = None,
        ema_decay: float | None = None,
        gradient_checkpointing: bool = False,
        prompt_dropout: float = 0.0,
        sampling_steps: int = 30,
        sampling_shift: float | None = None,
        sampling_schedule: SamplingSchedule = "scheduler",
        guidance_scale: float = 1.0,
        hybrid_t1: float | None = None,
        hybrid_noise_scale: float | None = None,
        seed: int = 0,
        max_nonfinite_steps: int = 10,
        training_noise: Literal["batch", "keyed"] = "batch",
        frozen_dtype: Literal["float32", "bfloat16"] = "float32",
        negative_prompt: str | None = None,
        conditioning_noise_scale: float = 0.0,
        anchor_frame: bool = False,
        rope_frame_position: Literal["last", "first"] = "last",
        rope_fps: float | None = None,
        prompt_tokens: int | None = None,
        prompt_mask_in_encoder: bool = False,
        conditioning_latents: Literal["mean", "sample"] = "mean",
        vae_tiling: bool = False,
    ) -> None:
        """
        Args:
            preset: Model sizes when ``pretrained`` is null: ``tiny`` (CPU) or ``paper``.
            pretrained: Local diffusers LTX-Video folder (vae/, transformer/, text_encoder/, tokenizer/).
            vae: A diffusers VAE folder that replaces the VAE of ``preset`` / ``pretrained`` (a stage-0
                export), or ``synthetic``: one trained on synthetic clips on first use and cached
                (``drivelaw.lit.vae_cache``; the tiny overlay's choice).
            init_checkpoint: A drivelaw checkpoint whose Video DiT initializes this one (stage 1 -> 2);
                ``none`` (or null) starts from ``preset`` / ``pretrained``; ``auto`` (the stage-2 config)
                is resolved by the CLI to the newest stage-1 checkpoint of the same output root.
            history_frames: Conditioning (past) pixel frames, 1 + 8k (1, 9, 17, ...: whole latent frames of
                the 8x-in-time VAE; another count is refused).
            optimizer: Optimizer of the Video DiT (paper: AdamW, lr 1e-5, weight decay 5e-2).
            lr_scheduler: Optional learning-rate scheduler, stepped every optimizer step.
            ema_decay: Keep an EMA of the DiT with this decay and sample with it (null: no EMA).
            gradient_checkpointing: Recompute DiT block activations in the backward pass.
            prompt_dropout: Probability of training on the empty prompt (enables guidance).
            sampling_steps: Euler steps at generation (paper: 30).
            sampling_shift: Time shift of the schedule; null uses the scheduler config's rule (LTX:
                resolution-dependent).
            sampling_schedule: ``scheduler`` (the folder's scheduler config: uniform in time, then
                its shift and terminal) or ``linear_quadratic`` (LTX's linear-quadratic levels, which
                diffusers' ``LTXConditionPipeline`` and the official DriveLaW-Video inference sample on
                0.9.5's unshifted scheduler: 1, .998, .997, ..., half the steps above .975; never
                shifted, so ``sampling_shift`` must be null). The exported pipeline's scheduler config
                is the folder's either way.
            guidance_scale: Classifier-free guidance scale s >= 0 at generation, v_u + s (v_c - v_u), where
                v_u is the velocity for ``negative_prompt`` (1: off; the released inference: 3).
            hybrid_t1: Hybrid decoding's timestep: decode D(z_t1, t1) with the timestep-conditioned
                decoder (LTX-Video 0.9.1's ``decode_timestep``: 0.05; null: plain decoding).
            hybrid_noise_scale: Noise mixed into the raw latents before that decode (LTX-Video 0.9.1's
                ``decode_noise_scale``: 0.025; null: ``hybrid_t1``).
            seed: Seed of the random initialization when ``pretrained`` is null.
            max_nonfinite_steps: Non-finite training losses in a row that stop the run (each one
                skips its step; ``drivelaw.lit.nonfinite``).
            training_noise: How training draws its noise levels, noise and prompt dropout: ``batch``
                (torch's generator, once per batch) or ``keyed`` (per sample key and step,
                ``drivelaw.diffusion.keyed_noise``): with ``data.init_args.rank_split: batch``, N ranks
                at batch b then train exactly as one process at batch N x b.
            frozen_dtype: Dtype of the frozen VAE and T5 encoder (``bfloat16`` halves their memory on
                the host and on every GPU; a VAE in another dtype makes other latents, so latent
                shards written by the float32 VAE no longer match its fingerprint).
            negative_prompt: The prompt that guidance steers away from, encoded by the same T5 path and
                cached (null: the empty prompt, which ``prompt_dropout`` trains). Only with
                ``guidance_scale`` != 1. The release guides against a negative prompt of its own
                (``DriveLaW-Video/Infer/infer.py``, ``--negative_prompt``; not copied into drivelaw).
            conditioning_noise_scale: At generation, show the conditioning tokens to the DiT as
                clean + c s^2 eps at step level s (fresh eps per step, from the sampling generator), still
                labelled sigma 0: diffusers' ``LTXConditionPipeline`` ``image_cond_noise_scale`` (0.15
                there and in the release; 0: clean). The returned conditioning latents stay clean.
            anchor_frame: At generation, add the last conditioning frame, encoded alone, as extra clean
                tokens at pixel frame ``history_frames`` (the first generated frame's place), as the
                released inference's "transition anchor" (an image condition at that frame index).
                They take the conditioning noise too and are dropped from the output.
            rope_frame_position: The pixel frame whose time RoPE gives each latent frame f: ``last``
                (8f, the last frame it encodes: LTX's grid, ``LTXPipeline`` and the trainers, drivelaw's
                and the release's) or ``first`` (max(0, 8f - 7): ``LTXConditionPipeline``, the released
                inference). Training and generation both use it.
            rope_fps: Frame rate (Hz) that RoPE's time coordinate divides by (null: the batch's fps, as
                the trainers). The released inference runs at ``LTXConditionPipeline``'s default 25: its
                ``infer.py`` passes ``--frame_rate`` (8) only to the mp4 writer.
            prompt_tokens: Prompt length in T5 tokens (null: the preset's, 128 as diffusers'
                ``LTXPipeline``; the release trains and infers with 256).
            prompt_mask_in_encoder: Run T5 with the padding mask (``LTXConditionPipeline``, the released
                inference) instead of unmasked over the padded ids (``LTXPipeline``, both trainers).
            conditioning_latents: At generation, the conditioning frames' latents: the VAE posterior
                ``mean`` or a ``sample`` drawn from the sampling generator (the released inference); needs
                the batch's pixel frames.
            vae_tiling: Generation (``generate``: ``drivelaw predict``, the video metrics, W&B clips, noise
                reinjection's decodes) encodes and decodes with diffusers' spatial VAE tiling
                (:meth:`~drivelaw.models.vae.VideoVAE.tiled`: 512-pixel tiles, blended), as the released
                video inference does (``pipe.vae.enable_tiling()``); training and validation losses
                encode untiled, as ``drivelaw preprocess`` does, so in-loop and cached latents agree.
                Frames within one tile are unaffected (the tiny preset).
        """
        super().__init__()
        self.save_hyperparameters(ignore=["optimizer", "lr_scheduler"])
        check_max_nonfinite_steps(max_nonfinite_steps)
        check_training_noise(training_noise)
        frozen = frozen_torch_dtype(frozen_dtype)
        if history_frames < 1:
            raise ValueError(f"history_frames must be >= 1, got {history_frames}")
        if not 0.0 <= prompt_dropout < 1.0:
            raise ValueError(f"prompt_dropout must be in [0, 1), got {prompt_dropout}")
        if hybrid_t1 is not None and not 0.0 < hybrid_t1 < 1.0:
            raise ValueError(f"hybrid_t1 must be in (0, 1), got {hybrid_t1}")
        if hybrid_noise_scale is not None and not 0.0 <= hybrid_noise_scale < 1.0:
            raise ValueError(f"hybrid_noise_scale must be in [0, 1), got {hybrid_noise_scale}")
        check_generation_options(
            guidance_scale, negative_prompt, conditioning_noise_scale, rope_fps, prompt_tokens, rope_frame_position,
            conditioning_latents,
        )
        # An FSDP2 rank but 0 builds the DiT on the meta device; configure_model fills it from rank 0.
        dit_device = sharded_init_device()
        models = build_video_models(
            preset, pretrained, seed=seed, vae=resolve_vae(vae, preset), dit_device=dit_device,
            frozen_dtype=frozen, prompt_tokens=prompt_tokens, prompt_mask_in_encoder=prompt_mask_in_encoder,
        )
        self.vae, self.dit, self.text = models.vae, models.dit, models.text
        keep_out_of_state_dict(self, FROZEN_PREFIXES)
        # The causal VAE puts frame 0 in latent frame 0 and each next group of ``temporal_compression``
        # frames in one latent frame: any other count would be cut to whole latent frames, leaving
        # history frames noised and in the loss.
        stride = self.vae.temporal_compression
        if (history_frames - 1) % stride:
            valid = ", ".join(str(1 + stride * k) for k in range(4))
            raise ValueError(
                f"history_frames={history_frames} does not fill whole latent frames of this VAE ({stride}x in time): "
                f"choose one of {valid}, ... (1 + {stride}k)"
            )
        if hybrid_t1 is not None and not self.vae.timestep_conditioning:
            raise ValueError(
                f"hybrid_t1={hybrid_t1} needs a timestep-conditioned VAE decoder, and this VAE has "
                "timestep_conditioning: false; set model.init_args.hybrid_t1: null, or use an LTX-Video >= 0.9.1 VAE"
            )
        self.schedule = FlowSchedule.from_folder(pretrained, preset)
        init_checkpoint = checkpoint_path_or_none(init_checkpoint, "init_checkpoint")
        if init_checkpoint and dit_device is None:
            check_same_vae(load_dit_weights(self.dit, init_checkpoint, "init_checkpoint"), self.vae, "init_checkpoint")
        self.dit.set_gradient_checkpointing(gradient_checkpointing)
        self.ema = None
        if ema_decay is not None:
            self.ema = torch.optim.swa_utils.AveragedModel(
                copy.deepcopy(self.dit), multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(ema_decay)
            )
            self.ema.requires_grad_(False)
        self.optimizer = optimizer
        self.lr_scheduler = lr_scheduler
        self.sampler = FlowEulerSampler(sampling_steps, build_sampling_schedule(sampling_schedule, self.schedule, sampling_shift))
        self.sampling_hooks: list[Callable] = []

    def setup(self, stage: str) -> None:
        # Latent shards (LatentDataModule) must come from this model's frozen VAE and text encoder.
        datamodule = getattr(self._trainer, "datamodule", None)
        data_history = getattr(getattr(datamodule, "view", None), "history_frames", None)
        if data_history is not None and data_history != self.hparams.history_frames:
            raise ConfigError(
                f"model.init_args.history_frames={self.hparams.history_frames} but data.init_args.history_frames="
                f"{data_history}: the prompt would describe other frames than the model conditions on; set both to one value"
            )
        check_latent_provenance(getattr(datamodule, "provenance", None), vae=self.vae, text_encoder=self.text)

    # -- geometry ------------------------------------------------------------------------------

    @property
    def history_latent_frames(self) -> int:
        """Latent frames that hold the conditioning frames (causal VAE: frame 0, then groups of 8)."""
        return self.vae.latent_frames(self.hparams.history_frames)

    def rope_frame_positions(self, latent_frames: int, device: torch.device, explicit: bool = False) -> torch.Tensor | None:
        """``(F,)`` pixel frame of each latent frame for RoPE, or None for LTX's own grid (8f) unless
        ``explicit`` (that grid written out, for tokens that need a place of their own beside it)."""
        last = self.hparams.rope_frame_position == "last"
        if last and not explicit:
            return None
        stride = self.vae.temporal_compression
        positions = torch.arange(latent_frames, device=device, dtype=torch.float32) * stride  # the last pixel frame each encodes
        return positions if last else (positions - (stride - 1)).clamp(min=0)

    def rope_fps(self, batch: dict) -> float:
        """The frame rate RoPE's time coordinate divides by (``rope_fps``, else the batch's)."""
        return self.hparams.rope_fps or self.batch_fps(batch)

    # -- inputs --------------------------------------------------------------------------------

    def encode_batch(
        self,
        batch: dict,
        drop_prompts: bool = False,
        draws: KeyedDraws | None = None,
        posterior: torch.Generator | list[torch.Generator] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(latents (B, C, F, h, w), prompt embeds (B, L, D), prompt mask (B, L)) from raw or cached inputs;
        ``draws`` (keyed training noise) decides the prompt dropout per sample; ``posterior``: encode the
        frames to a posterior sample drawn from it (else the mean, or the cached latents)."""
        if posterior is not None:
            latents = self.vae.encode(self.pixel_frames(batch, "conditioning_latents: sample"), generator=posterior)
        else:
            latents = batch["latents"] if "latents" in batch else self.vae.encode(batch["video"])
        if "prompt_embeds" in batch:
            embeds, mask = batch["prompt_embeds"], batch["prompt_mask"]
        else:
            embeds, mask = self.text(list(batch["prompt"]))
        if drop_prompts and self.hparams.prompt_dropout > 0:
            empty_embeds, empty_mask = self.text([""] * latents.shape[0])
            drop = draw_rand((latents.shape[0],), "prompt_dropout", draws, device=latents.device) < self.hparams.prompt_dropout
            embeds = torch.where(drop.view(-1, 1, 1), empty_embeds.to(embeds.dtype), embeds)
            mask = torch.where(drop.view(-1, 1), empty_mask.to(mask.dtype), mask)
        return latents.to(self.dtype), embeds.to(self.dtype), mask

    @staticmethod
    def batch_fps(batch: dict) -> float:
        fps = batch["fps"]
        return float(fps[0] if isinstance(fps, (list, tuple, torch.Tensor)) else fps)

    # -- training ------------------------------------------------------------------------------

    def flow_loss(
        self, batch: dict, generator: torch.Generator | None = None, drop_prompts: bool = False, draws: KeyedDraws | None = None
    ) -> torch.Tensor:
        """The masked flow-matching loss; noise from ``draws`` (keyed) when given, else ``generator``."""
        latents, embeds, mask = self.encode_batch(batch, drop_prompts=drop_prompts, draws=draws)
        batch_size, _, frames, height, width = latents.shape
        if self.history_latent_frames >= frames:
            raise ValueError(
                f"history_frames={self.hparams.history_frames} fill all {frames} latent frames; "
                "lower history_frames or raise the data's num_frames"
            )
        token_shape = (batch_size, frames, height, width)
        uniform = draw_rand(token_shape, "sigma", draws, generator, latents.device)
        sigma, loss_mask = sample_token_sigmas(token_shape, self.history_latent_frames, device=latents.device, uniform=uniform)
        noise = draw_randn(latents.shape, "noise", draws, generator, latents.device, latents.dtype)
        noisy = add_noise(latents, noise, sigma)
        positions = self.rope_frame_positions(frames, latents.device)
        velocity = self.dit(noisy, sigma.to(latents.dtype), embeds, mask, self.rope_fps(batch), frame_positions=positions)
        return flow_matching_loss(velocity, velocity_target(latents, noise), loss_mask)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        draws = training_draws(self.hparams.training_noise, batch["key"], self.global_step)
        loss = self.finite_loss(self.flow_loss(batch, drop_prompts=True, draws=draws), batch)
        if loss is not None:
            self.log("train/loss", loss, prog_bar=True, batch_size=len(batch["key"]))
        return loss

    def validation_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        # Noise per sample key (the same every epoch): the loss depends on the samples, not on the
        # batch size, the rank count or the order (keyed_noise.py), so runs and epochs compare.
        loss = self.flow_loss(batch, draws=KeyedDraws.of(batch["key"], "val-flow-loss"))
        if batch_weight(batch):  # a batch of padding rows (drivelaw.data.padding) runs the forward, logs nothing
            self.log("val/loss", loss, prog_bar=True, batch_size=batch_weight(batch), sync_dist=True)
        return loss

    def test_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        loss = self.flow_loss(batch, draws=KeyedDraws.of(batch["key"], "test-flow-loss"))
        if batch_weight(batch):
            self.log("test/loss", loss, batch_size=batch_weight(batch), sync_dist=True)
        return loss

    def optimizer_step(self, *args, **kwargs) -> None:
        super().optimizer_step(*args, **kwargs)
        # Here, once per optimizer step (not per micro-batch under gradient accumulation), and not in
        # on_train_batch_end: ModelCheckpoint saves in its own on_train_batch_end, which runs before
        # the module's, so a step-N checkpoint would miss step N's update and a resume would lose it.
        self.update_ema()

    def update_ema(self) -> None:
        """Fold the DiT's current weights into the EMA (nothing without ``ema_decay``). Under FSDP2 the
        EMA's root keeps its gathered weights after a generation (a forward without backward): it is
        put back on its shards first, which the average is taken on (:func:`~drivelaw.distributed.reshard`)."""
        if self.ema is not None:
            reshard(self.ema.module)
            self.ema.update_parameters(self.dit)

    def configure_model(self) -> None:
        """Under :class:`~drivelaw.distributed.FSDP2Strategy`: shard the Video DiT (and its EMA) per block."""
        sharded = [(self.dit, self.dit.blocks)]
        if self.ema is not None:
            sharded.append((self.ema.module, self.ema.module.blocks))
        parallelize_for_trainer(self._trainer, sharded)

    def configure_optimizers(self):
        return step_schedule(self.optimizer(self.dit.parameters()), self.lr_scheduler, self.trainer.max_steps)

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
        generator: torch.Generator | list[torch.Generator] | None = None,
        decode: bool = True,
    ) -> dict:
        """Predict the frames after the conditioning frames of ``batch``.

        ``generator``: one for the batch, or one per sample (:func:`~drivelaw.diffusion.keyed_noise.keyed_generators`:
        each clip's draws then do not depend on its batch). Returns ``latents`` (normalized,
        ``(B, C, F, h, w)``), ``dit_calls`` and, with ``decode``, ``video`` ``(B, 3, T, H, W)`` in
        [-1, 1] whose first ``history_frames`` frames are the decoded conditioning frames.
        """
        with self.vae.tiled(self.hparams.vae_tiling):
            return self._generate(batch, steps, hooks, generator, decode)

    def _generate(self, batch, steps, hooks, generator, decode) -> dict:
        sample = self.hparams.conditioning_latents == "sample"
        latents, embeds, mask = self.encode_batch(batch, posterior=(generator or torch.default_generator) if sample else None)
        batch_size, _, frames, height, width = latents.shape
        fps = self.rope_fps(batch)
        clean_mask = conditioning_frame_mask((batch_size, frames, height, width), self.history_latent_frames, latents.device)
        # With the anchor, LTX's own grid is written out: the anchor needs a place of its own beside it.
        positions = self.rope_frame_positions(frames, latents.device, explicit=self.hparams.anchor_frame)
        noise_scale = self.hparams.conditioning_noise_scale
        anchor = None
        if self.hparams.anchor_frame:
            anchor = AnchorFrame(self.anchor_latents(batch, generator), self.hparams.history_frames, noise_scale, generator)
        dit = self.sampling_dit

        def denoise_with(prompt_embeds, prompt_mask, with_anchor=True):
            def denoise(x, sigma, frame_positions=positions):
                return dit(x, sigma.to(x.dtype), prompt_embeds, prompt_mask, fps, frame_positions=frame_positions)

            return denoise if anchor is None or not with_anchor else anchored(denoise, anchor, positions)

        def guided_denoise(with_anchor=True):
            denoise = denoise_with(embeds, mask, with_anchor)
            if self.hparams.guidance_scale == 1.0:
                return denoise
            # The text encoder caches each prompt: the negative one runs through T5 once.
            negative_embeds, negative_mask = self.text([self.hparams.negative_prompt or ""] * batch_size)
            negative = denoise_with(negative_embeds.to(embeds.dtype), negative_mask, with_anchor)
            return guided(denoise, negative, self.hparams.guidance_scale)

        denoise = guided_denoise()
        # The released reinjection's x0 pass runs without the anchor (ReinjectionHook, recipe: official).
        denoise_unanchored = None if anchor is None else guided_denoise(with_anchor=False)
        self.sampler.set_timesteps(
            steps or self.hparams.sampling_steps, num_tokens=frames * height * width, shift=self.hparams.sampling_shift
        )
        noise = randn_tensor(latents.shape, generator=generator, device=latents.device, dtype=latents.dtype)
        result = self.sampler.sample(
            denoise,
            noise,
            clean_latents=latents,
            clean_mask=clean_mask,
            hooks=self.sampling_hooks if hooks is None else hooks,
            generator=generator,
            conditioning_noise_scale=noise_scale,
            denoise_unanchored=denoise_unanchored,
        )
        out = {"latents": result.latents, "dit_calls": result.velocities_evaluated}
        if decode:
            out["video"] = self.decode(result.latents, generator)
        return out

    def pixel_frames(self, batch: dict, option: str) -> torch.Tensor:
        """The batch's frames ``(B, 3, T, H, W)``; an option that re-encodes them needs them."""
        if "video" not in batch:
            raise ValueError(
                f"{option} encodes the conditioning frames itself, and this batch holds only cached latents; "
                "generate from clip shards (VideoClipDataModule), or turn the option off"
            )
        return batch["video"]

    def anchor_latents(self, batch: dict, generator: torch.Generator | list[torch.Generator] | None) -> torch.Tensor:
        """The last conditioning frame encoded alone: ``(B, C, 1, h, w)``, at pixel frame ``history_frames``."""
        last = self.hparams.history_frames - 1
        video = self.pixel_frames(batch, "anchor_frame")[:, :, last : last + 1]  # (B, 3, 1, H, W)
        sample = self.hparams.conditioning_latents == "sample"
        return self.vae.encode(video, generator=(generator or torch.default_generator) if sample else None).to(self.dtype)

    def decode(self, latents: torch.Tensor, generator: torch.Generator | list[torch.Generator] | None = None) -> torch.Tensor:
        """Normalized latents -> frames ``(B, 3, T, H, W)`` in [-1, 1], with hybrid decoding if set."""
        return self.vae.decode(
            latents, timestep=self.hparams.hybrid_t1, noise_scale=self.hparams.hybrid_noise_scale, generator=generator
        )

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        out = self.generate(batch, generator=keyed_generators(batch["key"], "predict"))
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
        # The VAE and T5 are out of the state dict (keep_out_of_state_dict); the VAE is named here.
        super().on_save_checkpoint(checkpoint)  # the non-finite step counts
        checkpoint["drivelaw"] = {"vae_fingerprint": model_fingerprint(self.vae)}


def check_generation_options(
    guidance_scale: float,
    negative_prompt: str | None,
    conditioning_noise_scale: float,
    rope_fps: float | None,
    prompt_tokens: int | None,
    rope_frame_position: str,
    conditioning_latents: str,
) -> None:
    """Refuse generation settings that would be ignored or make no sense, naming the fix."""
    if guidance_scale < 0:
        raise ValueError(f"guidance_scale must be >= 0 (1: off; the released inference: 3), got {guidance_scale}")
    if negative_prompt is not None and guidance_scale == 1.0:
        raise ValueError(
            f"negative_prompt {negative_prompt[:40]!r} is used only by classifier-free guidance, which guidance_scale: 1 "
            "turns off; set model.init_args.guidance_scale (the released inference: 3) or negative_prompt: null"
        )
    if conditioning_noise_scale < 0:
        raise ValueError(f"conditioning_noise_scale must be >= 0 (0: clean; the released inference: 0.15), got {conditioning_noise_scale}")
    if rope_fps is not None and rope_fps <= 0:
        raise ValueError(f"rope_fps must be > 0 Hz (null: the batch's fps; the released inference: 25), got {rope_fps}")
    if prompt_tokens is not None and prompt_tokens < 1:
        raise ValueError(f"prompt_tokens must be >= 1 (null: the preset's; the release: 256), got {prompt_tokens}")
    if rope_frame_position not in ("last", "first"):
        raise ValueError(f"rope_frame_position must be 'last' or 'first', got {rope_frame_position!r}")
    if conditioning_latents not in ("mean", "sample"):
        raise ValueError(f"conditioning_latents must be 'mean' or 'sample', got {conditioning_latents!r}")


def checkpoint_path_or_none(value: str | None, parameter: str) -> str | None:
    """``none`` / null -> None; ``auto`` must have been resolved by the ``drivelaw`` CLI."""
    if value is None or str(value).lower() == "none":
        return None
    if value == "auto":
        raise ValueError(
            f"{parameter}: auto is resolved by the drivelaw CLI from the previous stage's outputs; outside it, "
            f"pass the checkpoint path or none"
        )
    return value


def load_dit_weights(dit: torch.nn.Module, checkpoint_path: str, parameter: str = "init_checkpoint") -> dict:
    """Copy the Video DiT weights of a drivelaw video-model checkpoint (stage 1 or 2) into ``dit``.

    ``parameter`` is the setting that named the file, for the error messages. Returns the
    checkpoint's ``drivelaw`` record (the fingerprint of the VAE it was trained with, if saved).
    """
    import os

    from drivelaw.commands.export import checkpoint_kind

    expected = "a stage-1 checkpoint" if parameter == "init_checkpoint" else "a stage-2 checkpoint"
    checkpoint_path = checkpoint_file(checkpoint_path)  # a sharded (FSDP2) folder: its consolidated copy
    if not os.path.isfile(checkpoint_path):
        raise FileNotFoundError(
            f"{parameter} {checkpoint_path!r} does not exist; set it to {expected} (a drivelaw VideoWorldModel .ckpt) "
            "or to none"
        )
    try:
        # Memory-mapped: only the DiT's tensors are read, not the AdamW moments beside them, on every DDP rank.
        checkpoint = load_checkpoint_file(checkpoint_path)
    except Exception as error:  # noqa: BLE001 - any unreadable file gets the same one-line answer
        reason = f"{type(error).__name__}: {str(error).splitlines()[0][:80]}"
        raise ValueError(
            f"{parameter} {checkpoint_path!r} is not a readable checkpoint ({reason}); set it to {expected} or to none"
        ) from None
    kind = checkpoint_kind(checkpoint) if isinstance(checkpoint, dict) else "unknown"
    if kind != "video":
        what = {"vae": "a stage-0 VAE checkpoint (give it as `vae` after `drivelaw export`)",
                "planner": "a stage-3 planner checkpoint"}.get(kind, "not a drivelaw checkpoint")
        raise ValueError(f"{parameter} {checkpoint_path!r} is {what}; set it to {expected} (a VideoWorldModel .ckpt) or to none")
    prefix = "dit."
    state = {k[len(prefix) :]: v for k, v in checkpoint["state_dict"].items() if k.startswith(prefix)}
    missing, unexpected = dit.load_state_dict(state, strict=False)
    if missing or unexpected:
        preset = checkpoint.get("hyper_parameters", {}).get("preset")
        raise ValueError(
            f"{parameter} {checkpoint_path!r} does not fit this Video DiT (missing {missing[:2]}, unexpected "
            f"{unexpected[:2]}); it was trained with preset {preset!r}: use the same preset / pretrained folder"
        )
    return checkpoint.get("drivelaw", {})


def check_same_vae(record: dict, vae: torch.nn.Module, parameter: str) -> None:
    """Refuse a parent checkpoint whose Video DiT learned another VAE's latents."""
    theirs = record.get("vae_fingerprint")
    if theirs is not None and theirs != model_fingerprint(vae):
        raise ValueError(
            f"{parameter}: that checkpoint's Video DiT was trained on another VAE's latents (VAE {theirs}, this run's "
            f"{model_fingerprint(vae)}); set the same `vae` / `pretrained` / `preset` as the run that wrote it"
        )
