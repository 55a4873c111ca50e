"""``VideoAutoencoder``: stage 0, training or fine-tuning the LTX-Video VAE (diffusers
``AutoencoderKLLTXVideo``) on driving clips.

Losses (LTX-Video's VAE recipe as the DriveLaW appendix lists it), on clips ``(B, 3, T, H, W)``:

- pixel reconstruction: ``l1_weight * L1 + mse_weight * MSE``, where the L1 may weight detailed
  pixels up (``detail_weight``, :func:`~drivelaw.models.vae_losses.detail_weighted_l1`: 0 is
  LTX's plain L1);
- KL of the posterior to N(0, I), per latent element, times ``kl_weight`` (the encoder's log-variance
  is one value shared by all channels: LTX's "uniform log-variance");
- video-DWT: L1 per 3D Haar sub-band, averaged over the eight (``dwt_weight``);
- reconstruction GAN: a :class:`~drivelaw.models.vae_losses.PairedDiscriminator` sees
  (input, reconstruction) pairs in both orders, hinge loss, from step ``gan_start_step`` with
  weight ``gan_weight`` (0: no discriminator is built).

The decoder is timestep-conditioned (hybrid decoding, paper sec. 3.2): from step
``decode_noise_start_step`` on, with probability ``decode_noise_probability`` a clip's raw latents
are noised, ``z = (1 - t) z + t eps`` with ``t ~ U[0, max_decode_timestep]``, and decoded at
``temb = t``, so that at inference the decoder can take the last denoising step itself;
otherwise it decodes clean latents at ``temb = 0``. A VAE trained from scratch starts with the
decoder's timestep embeddings at zero (their last linear layer zero-initialized, as adaLN-zero
does), so the timestep has no effect until training gives it one. Measured on the tiny preset
(1200 steps, 8 held-out clips): noised decoding (t <= 0.05) from step 0 ended at 17.2 dB
against 23.3 dB without it (zero-initialized embeddings did not help in the first 300 steps
either); started at step 900 it ended at 23.4 dB, and decoding with LTX's 0.025 noise at
t = 0.05 then costs 0.1 dB. Train it late (``decode_noise_start_step``).

The VAE's ``latents_mean`` / ``latents_std`` buffers (what the diffusion models normalize latents
with) follow an exponential moving average of the per-channel statistics of the posterior means
seen in training, so an exported VAE hands its DiT unit-scale latents. Fine-tuning a loaded VAE
(``pretrained`` / ``vae``), the average starts from its own buffers; from scratch, from the first batch.

Validation and test report ``psnr`` (dB, clean decode of the posterior mean, over all pixels of
the clip) and ``detail_psnr`` (the same over the high-contrast pixels only: objects and edges);
``drivelaw predict`` returns input | reconstruction pairs for ``VideoPredictionWriter``.
Optimization is manual (two optimizers when the GAN is on), so gradient clipping is this module's
``gradient_clip`` and not the trainer's ``gradient_clip_val``. Under DDP the GAN needs
``find_unused_parameters: true``: the discriminator's backward pass reaches its own parameters only.
"""

from __future__ import annotations

import lightning as L
import torch
import torch.nn.functional as F
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from torch.nn.parallel import DistributedDataParallel

from drivelaw.data.padding import batch_weight
from drivelaw.distributed import (
    average_replicated_grads,
    parallel_config,
    parallelize_for_trainer,
    sharded_init_device,
)
from drivelaw.errors import ConfigError
from drivelaw.lit.lr_schedules import scheduler_config
from drivelaw.lit.nonfinite import NonFiniteLossGuard, check_max_nonfinite_steps
from drivelaw.lit.vae_cache import resolve_vae
from drivelaw.models.build import build_vae
from drivelaw.models.presets import PresetName, video_preset
from drivelaw.models.vae_losses import (
    PairedDiscriminator,
    detail_psnr,
    detail_weighted_l1,
    generator_adversarial_loss,
    hinge_discriminator_loss,
    video_dwt_loss,
)


def psnr(reconstruction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-clip PSNR in dB ``(B,)`` of videos in [-1, 1] (peak-to-peak 2)."""
    mse = (reconstruction.float() - target.float()).pow(2).flatten(1).mean(dim=1)
    return 10.0 * torch.log10(4.0 / mse.clamp_min(1e-10))


def zero_timestep_embeddings(vae) -> None:
    """Zero the last linear layer of every decoder timestep embedding: the timestep starts without effect."""
    for name, module in vae.decoder.named_modules():
        if name.endswith("timestep_embedder.linear_2"):
            torch.nn.init.zeros_(module.weight)
            torch.nn.init.zeros_(module.bias)


def vae_fsdp_units(vae) -> list[tuple[torch.nn.Module, list[torch.nn.Module]]]:
    """The FSDP2 units of a diffusers LTX VAE: ``(encoder, its down blocks)``, ``(decoder, its up blocks)``.

    The decoder and each up block take the raw decode timestep ``temb`` (0..1, scaled x1000 and
    embedded inside): they keep it float32 (``uncast_inputs``, :func:`~drivelaw.distributed.parallelize`),
    where FSDP2's bf16 input cast would round t = 0.1987 to timestep 198."""
    for unit in (vae.decoder, *vae.decoder.up_blocks):
        unit.uncast_inputs = ("temb",)
    return [(vae.encoder, list(vae.encoder.down_blocks)), (vae.decoder, list(vae.decoder.up_blocks))]


class VideoAutoencoder(NonFiniteLossGuard, L.LightningModule):
    def __init__(
        self,
        preset: PresetName = "paper",
        pretrained: str | None = None,
        vae: str | None = None,
        optimizer: OptimizerCallable = torch.optim.AdamW,
        lr_scheduler: LRSchedulerCallable | None = None,
        l1_weight: float = 1.0,
        mse_weight: float = 0.0,
        kl_weight: float = 1e-6,
        detail_weight: float = 0.0,
        dwt_weight: float = 0.1,
        gan_weight: float = 0.0,
        gan_start_step: int = 0,
        discriminator_channels: int = 64,
        discriminator_optimizer: OptimizerCallable | None = None,
        sample_posterior: bool = True,
        decode_noise_probability: float = 0.5,
        max_decode_timestep: float = 0.2,
        decode_noise_start_step: int = 0,
        latent_stats_momentum: float = 0.99,
        gradient_clip: float | None = 1.0,
        seed: int = 0,
        max_nonfinite_steps: int = 10,
    ) -> None:
        """
        Args:
            preset: VAE sizes when ``pretrained`` is null (``tiny`` | ``paper`` = LTX-Video 0.9.1).
            pretrained: Local diffusers LTX-Video folder whose ``vae/`` is fine-tuned.
            vae: A diffusers VAE folder to fine-tune instead (``synthetic``: the cached tiny VAE).
            optimizer: Optimizer of the VAE.
            lr_scheduler: Optional learning-rate scheduler of the VAE, stepped every step.
            l1_weight: Weight of the pixel L1 loss.
            mse_weight: Weight of the pixel MSE loss.
            kl_weight: Weight of the KL term (per latent element).
            detail_weight: Extra L1 weight of detailed pixels (0: plain L1; see ``detail_weighted_l1``).
            dwt_weight: Weight of the video-DWT loss (eight 3D Haar sub-bands).
            gan_weight: Weight of the reconstruction-GAN loss (0: no discriminator).
            gan_start_step: Step from which the GAN terms are on (the discriminator waits too).
            discriminator_channels: Width of the paired discriminator's first layer.
            discriminator_optimizer: Optimizer of the discriminator (default: the VAE's).
            sample_posterior: Decode a posterior sample (true) or its mean in training.
            decode_noise_probability: Share of clips decoded from noised latents at ``temb = t``.
            max_decode_timestep: Upper bound of that ``t`` (LTX-Video 0.9.1 decodes at 0.05).
            decode_noise_start_step: Step from which noised decoding is trained.
            latent_stats_momentum: EMA momentum of the per-channel latent statistics.
            gradient_clip: Max gradient norm of each optimizer step (null: no clipping).
            seed: Seed of the random initialization when ``pretrained`` is null.
            max_nonfinite_steps: Non-finite training losses in a row that stop the run (each one
                skips its step, the discriminator's too; ``drivelaw.lit.nonfinite``).
        """
        super().__init__()
        self.save_hyperparameters(ignore=["optimizer", "lr_scheduler", "discriminator_optimizer"])
        check_max_nonfinite_steps(max_nonfinite_steps)
        for name, value in (("l1_weight", l1_weight), ("mse_weight", mse_weight), ("kl_weight", kl_weight),
                            ("detail_weight", detail_weight), ("dwt_weight", dwt_weight), ("gan_weight", gan_weight)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if not 0.0 <= decode_noise_probability <= 1.0:
            raise ValueError(f"decode_noise_probability must be in [0, 1], got {decode_noise_probability}")
        if not 0.0 <= max_decode_timestep < 1.0:
            raise ValueError(f"max_decode_timestep must be in [0, 1), got {max_decode_timestep}")
        if not 0.0 <= latent_stats_momentum < 1.0:
            raise ValueError(f"latent_stats_momentum must be in [0, 1), got {latent_stats_momentum}")
        self.automatic_optimization = False
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            # An FSDP2 rank but 0 builds the VAE on the meta device; configure_model fills it from rank 0.
            start = build_vae(video_preset(preset), pretrained, resolve_vae(vae, preset), device=sharded_init_device())
            self.vae = start.vae.requires_grad_(True)  # the diffusers model itself, trainable
            if not pretrained and not vae:
                zero_timestep_embeddings(self.vae)
            self.discriminator = PairedDiscriminator(discriminator_channels) if gan_weight > 0 else None
        self.vae.train()
        self.register_buffer("latent_stats_updates", torch.zeros((), dtype=torch.long))
        self.optimizer = optimizer
        self.lr_scheduler = lr_scheduler
        self.discriminator_optimizer = discriminator_optimizer or optimizer

    # -- pieces ---------------------------------------------------------------------------------

    @property
    def gan_active(self) -> bool:
        return self.discriminator is not None and self.global_step >= self.hparams.gan_start_step

    def decode_timesteps(self, batch_size: int, generator: torch.Generator | None = None) -> torch.Tensor | None:
        """``(B,)`` decoder timesteps: ``U[0, max]`` on a ``decode_noise_probability`` share, else 0."""
        if not self.vae.config.timestep_conditioning:
            return None
        hp = self.hparams
        t = torch.rand(batch_size, generator=generator, device=self.device) * hp.max_decode_timestep
        noised = torch.rand(batch_size, generator=generator, device=self.device) < hp.decode_noise_probability
        noised &= self.global_step >= hp.decode_noise_start_step
        return torch.where(noised, t, torch.zeros_like(t))

    @property
    def fine_tunes_a_loaded_vae(self) -> bool:
        """A ``pretrained`` or ``vae`` folder's VAE (its latent statistics are the ones its DiT knows)."""
        return bool(self.hparams.pretrained or self.hparams.vae)

    @torch.no_grad()
    def update_latent_stats(self, means: torch.Tensor) -> None:
        """EMA of the per-channel mean / std of posterior means ``(B, C, F, h, w)`` into the VAE's buffers,
        with ``latent_stats_momentum``. A loaded VAE's EMA starts from its own statistics (a pretrained
        DiT was trained on latents normalized with them); a VAE trained from scratch has none worth
        keeping, so its first update copies the batch's."""
        if self._trainer is not None and self.trainer.world_size > 1:  # the same statistics on every rank: those of the global batch
            means = self.all_gather(means).flatten(0, 1)
        per_channel = means.float().transpose(0, 1).flatten(1)  # (C, N)
        mean, std = per_channel.mean(dim=1), per_channel.std(dim=1).clamp_min(1e-6)
        first = int(self.latent_stats_updates) == 0 and not self.fine_tunes_a_loaded_vae
        weight = 1.0 if first else 1.0 - self.hparams.latent_stats_momentum
        self.vae.latents_mean.lerp_(mean.to(self.vae.latents_mean), weight)
        self.vae.latents_std.lerp_(std.to(self.vae.latents_std), weight)
        self.latent_stats_updates += 1

    def reconstruct(self, video: torch.Tensor, generator: torch.Generator | None = None, train: bool = True) -> dict:
        """Encode, (sample,) noise, decode: ``reconstruction`` ``(B, 3, T, H, W)``, ``posterior``, ``means``."""
        posterior = self.vae.encode(video).latent_dist
        sample = self.hparams.sample_posterior and train
        latents = posterior.sample(generator=generator) if sample else posterior.mode()  # (B, C, F, h, w)
        temb = self.decode_timesteps(video.shape[0], generator) if train else None
        if temb is not None:
            noise = torch.randn(latents.shape, generator=generator, device=latents.device, dtype=latents.dtype)
            t = temb.view(-1, 1, 1, 1, 1).to(latents.dtype)
            latents = (1 - t) * latents + t * noise
        elif self.vae.config.timestep_conditioning:
            temb = torch.zeros(video.shape[0], device=video.device, dtype=video.dtype)
        reconstruction = self.vae.decode(latents, temb=temb).sample
        return {"reconstruction": reconstruction, "posterior": posterior, "means": posterior.mode()}

    def reconstruction_losses(self, video: torch.Tensor, out: dict) -> dict[str, torch.Tensor]:
        hp = self.hparams
        rec = out["reconstruction"].float()
        target = video.float()
        posterior = out["posterior"]
        kl = 0.5 * (posterior.mean.float().pow(2) + posterior.var.float() - 1.0 - posterior.logvar.float())
        terms = {"l1": detail_weighted_l1(rec, target, hp.detail_weight), "mse": F.mse_loss(rec, target), "kl": kl.mean()}  # KL per element
        terms["dwt"] = video_dwt_loss(rec, target) if hp.dwt_weight > 0 else rec.new_zeros(())
        terms["loss"] = hp.l1_weight * terms["l1"] + hp.mse_weight * terms["mse"] + hp.kl_weight * terms["kl"] + hp.dwt_weight * terms["dwt"]
        return terms

    # -- training ---------------------------------------------------------------------------------

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        video = batch["video"]
        optimizers = self.optimizers()
        vae_optimizer, disc_optimizer = optimizers if isinstance(optimizers, list) else (optimizers, None)
        out = self.reconstruct(video)
        terms = self.reconstruction_losses(video, out)
        loss = terms["loss"]
        gan = self.gan_active
        if gan:
            real_first, fake_first = self.discriminator.logits_for(video, out["reconstruction"])
            terms["adversarial"] = generator_adversarial_loss(real_first, fake_first)
            loss = loss + self.hparams.gan_weight * terms["adversarial"]
        if self.finite_loss(loss, batch) is None:
            return None
        self.update_latent_stats(out["means"].detach())
        vae_optimizer.zero_grad(set_to_none=True)
        self.manual_backward(loss)
        self._clip(vae_optimizer)
        vae_optimizer.step()
        if gan:
            real_first, fake_first = self.discriminator.logits_for(video, out["reconstruction"].detach())
            terms["discriminator"] = hinge_discriminator_loss(real_first, fake_first)
            disc_optimizer.zero_grad(set_to_none=True)
            self.manual_backward(terms["discriminator"])
            self._clip(disc_optimizer)
            self._step_uncounted(disc_optimizer)
        scheduler = self.lr_schedulers()
        if scheduler is not None:
            (scheduler[0] if isinstance(scheduler, list) else scheduler).step()
        batch_size = video.shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=batch_size)
        self.log("train/psnr", psnr(out["reconstruction"].detach().clamp(-1, 1), video).mean(), prog_bar=True, batch_size=batch_size)
        self.log_dict({f"train/{k}": v for k, v in terms.items() if k != "loss"}, batch_size=batch_size)
        return loss

    def _step_uncounted(self, optimizer) -> None:
        """Step ``optimizer`` as ``optimizer.step()`` does (through the strategy and its precision),
        without counting a training step: in manual optimization Lightning counts every optimizer's
        steps in ``global_step`` (Lightning issue #17958), so the discriminator's made each batch
        count twice once the GAN was on, and ``max_steps``, ``every_n_train_steps`` and the
        ``*_start_step`` options ran on a clock twice as fast (20000 steps trained 12500 batches)."""
        self.trainer.strategy.optimizer_step(optimizer.optimizer, closure=lambda: None, model=self)

    def _clip(self, optimizer) -> None:
        if self.hparams.gradient_clip:
            self.clip_gradients(optimizer, gradient_clip_val=self.hparams.gradient_clip, gradient_clip_algorithm="norm")

    def _evaluate(self, batch: dict, prefix: str) -> dict:
        video = batch["video"]
        out = self.reconstruct(video, train=False)
        reconstruction = out["reconstruction"].clamp(-1, 1)
        terms = self.reconstruction_losses(video, out)
        values = {
            "loss": terms["loss"], "l1": terms["l1"], "psnr": psnr(reconstruction, video).mean(),
            "detail_psnr": detail_psnr(reconstruction, video),
        }
        weight = batch_weight(batch)  # means over the batch: a batch of padding rows (drivelaw.data.padding) logs nothing
        if weight:
            self.log_dict({f"{prefix}/{k}": v for k, v in values.items()}, prog_bar=prefix == "val", batch_size=weight, sync_dist=True)
        return {"reconstruction": reconstruction, **values}

    def validation_step(self, batch: dict, batch_idx: int) -> dict:
        return self._evaluate(batch, "val")

    def test_step(self, batch: dict, batch_idx: int) -> dict:
        return self._evaluate(batch, "test")

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        """Input | reconstruction pairs, in the layout ``VideoPredictionWriter`` writes."""
        out = self.reconstruct(batch["video"], train=False)
        fps = batch["fps"]
        return {
            "key": batch["key"],
            "prompt": batch.get("prompt", [""] * len(batch["key"])),
            "fps": float(fps[0] if isinstance(fps, (list, tuple, torch.Tensor)) else fps),
            "history_frames": 0,
            "generated": out["reconstruction"].clamp(-1, 1),
            "ground_truth": batch["video"],
            "dit_calls": 0,
        }

    def configure_model(self) -> None:
        """Under :class:`~drivelaw.distributed.FSDP2Strategy`: one FSDP unit per encoder down block and
        decoder up block of the VAE, the encoder and the decoder each a root (the training step
        calls them through ``vae.encode`` / ``vae.decode``, not one ``forward``), the discriminator whole."""
        config = parallel_config(self._trainer)
        if config is not None and config.activation_checkpointing:
            self.vae.enable_gradient_checkpointing()  # diffusers' own switch, on the encoder and the decoder
        parallelize_for_trainer(self._trainer, vae_fsdp_units(self.vae), whole=self.vae)  # with the latent statistics
        if self.discriminator is not None:
            parallelize_for_trainer(self._trainer, [(self.discriminator, [])])

    def on_fit_start(self) -> None:
        """Refuse, before the first step, a GAN under DDP that would stop once the GAN is on: the
        discriminator's step is a second backward pass a batch that reaches only its parameters, and
        Lightning readies DDP for each manual backward expecting every parameter's gradient unless
        DDP finds the unused ones (``Expected to have finished reduction`` at the next step)."""
        ddp = self.trainer.strategy.model
        if self.discriminator is not None and isinstance(ddp, DistributedDataParallel) and not ddp.find_unused_parameters:
            raise ConfigError(
                f"gan_weight={self.hparams.gan_weight} under DDP needs find_unused_parameters (the discriminator's backward "
                f"pass reaches its own parameters only; without it the run stops at the step after gan_start_step="
                f"{self.hparams.gan_start_step}): add --trainer.strategy.init_args.find_unused_parameters=true after "
                "configs/trainer/ddp.yaml, or use configs/trainer/fsdp.yaml"
            )

    def on_after_backward(self) -> None:
        # Under FSDP2 the decoder's 0-d parameters stay whole on every rank: average their gradients.
        average_replicated_grads(self.vae.decoder)

    def configure_optimizers(self):
        vae_optimizer = self.optimizer(self.vae.parameters())
        optimizers = [vae_optimizer]
        if self.discriminator is not None:
            optimizers.append(self.discriminator_optimizer(self.discriminator.parameters()))
        if self.lr_scheduler is None:
            return optimizers
        return optimizers, [scheduler_config(vae_optimizer, self.lr_scheduler, self.trainer.max_steps)]
