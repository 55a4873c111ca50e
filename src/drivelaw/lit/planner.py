"""``ChainedPlanner``: DriveLaW-Act (stage 3), a flow-matching Action DiT on Video DiT features.

Loss (paper eq. 10, in drivelaw's sign convention): with normalized GT poses a0, eps ~ N(0, I)
and t ~ U[0, 1] (or logit-normal, as the released trainer draws it: ``action_time_sampling``),
a_t = (1 - t) a0 + t eps, and the Action DiT predicts v = eps - a0 (the paper's target a0 - eps is
-v). Inference integrates 5 Euler steps from t = 1 to 0; the features are computed once and reused
by every action step. With ``ema`` the planner is evaluated with a moving average of the weights
it trains (``drivelaw.lit.planner_ema``).

``video_mode`` says how the Video DiT takes part:

- ``frozen``: no gradient anywhere in it; features can also come from feature shards
  (``drivelaw cache-features``), in which case the DiT never runs;
- ``isolated`` (the paper's gradient isolation): features reach the planner detached, and the DiT
  keeps training on its own flow loss over history + future frames (``future`` in the batch);
- ``joint``: the action loss flows into the DiT as well; with ``video_loss_weight: 0`` it is the
  only loss (the released code's stage 3), and the video loss's DiT pass is skipped; at denoise
  step 1 it then never reaches the blocks after the last one read nor the output head, which are
  frozen (trained by nothing either way; DDP expects a gradient for every trained parameter).

``representation`` picks the feature source of the ablation: ``video`` (default), ``image`` (a
ResNet's perspective features: the paper's "BEV features" row) or ``vlm`` (LLaVA or Qwen2.5-VL
hidden states).
Trajectory normalization statistics are fitted on training batches at the start of the first
fit and saved in the checkpoint as buffers.
"""

from __future__ import annotations

import itertools
from typing import Literal

import lightning as L
import torch
import torch.nn.functional as F
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from lightning.pytorch.utilities import move_data_to_device, rank_zero_warn

from drivelaw.data.padding import batch_weight, real_rows, real_values
from drivelaw.diffusion.flow import add_noise, flow_matching_loss, sample_token_sigmas, velocity_target
from drivelaw.diffusion.flow_times import FlowTimeSampling, check_flow_time_sampling, draw_flow_times
from drivelaw.diffusion.keyed_noise import (
    KeyedDraws,
    check_training_noise,
    draw_rand,
    draw_randn,
    training_draws,
)
from drivelaw.diffusion.schedules import SamplingSchedule
from drivelaw.distributed import parallelize_for_trainer, sharded_init_device
from drivelaw.errors import ConfigError
from drivelaw.lit.frozen_parts import keep_out_of_state_dict
from drivelaw.lit.lr_schedules import step_schedule
from drivelaw.lit.nonfinite import NonFiniteLossGuard, check_max_nonfinite_steps
from drivelaw.lit.planner_ema import PlannerEMA
from drivelaw.metrics.planning.reliance import derangement
from drivelaw.models.ego_prior import EgoPrior, KinematicPrior
from drivelaw.models.feature_norm import FeatureNormalizer
from drivelaw.models.official_action import OfficialActionExpert
from drivelaw.models.planning_policy import (
    FROZEN_PARTS,
    ActionArch,
    build_action_model,
    build_ego_prior,
    build_feature_source,
    build_kinematic_prior,
    euler_plan,
    source_features,
)
from drivelaw.models.presets import PresetName
from drivelaw.models.video_features import VideoDiTFeatures

Representation = Literal["video", "image", "vlm", "pixels"]
VideoMode = Literal["frozen", "isolated", "joint"]


def l2_at_horizons(prediction: torch.Tensor, target: torch.Tensor, steps: tuple[int, ...] = (1, 3, 5)) -> dict[str, torch.Tensor]:
    """UniAD-style L2 (m) at the given pose indices (0.5 s steps: 1 s, 2 s, 3 s) and the average."""
    error = (prediction[..., :2] - target[..., :2]).norm(dim=-1)  # (B, H)
    out = {f"l2_{(i + 1) / 2:g}s": error[:, i].mean() for i in steps}
    out["l2_avg"] = torch.stack(list(out.values())).mean()
    return out


def scored_plan(plan: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The plan's first poses, as many as the ground truth ``target`` ``(B, F, 3)`` has: a planner
    trained on 8 poses (4 s) is scored on nuScenes' 6 (3 s) by its first 6, the same poses it plans
    anyway. A ground truth longer than the plan cannot be scored and is refused."""
    if plan.shape[1] < target.shape[1]:
        raise ValueError(
            f"the planner plans {plan.shape[1]} poses but the data has {target.shape[1]} ground-truth poses: it "
            f"cannot be scored past its own horizon; set data.init_args.future_poses to at most {plan.shape[1]}"
        )
    return plan[:, : target.shape[1]]  # (B, F, 3)


def first_training_examples(module: L.LightningModule, batches: int) -> dict[str, torch.Tensor]:
    """``trajectory`` ``(N, H, 3)`` and ``ego_status`` ``(N, 8)`` of the first ``batches`` training
    batches of every rank, gathered (on CPU), so that statistics fitted on them agree across ranks.

    A datamodule with ``fit_trajectories`` reads them from ``ego.npy`` / ``json`` alone (no frame or
    feature decoded); derived shards (features, latents) carry them in their batches."""
    datamodule = module.trainer.datamodule
    if callable(getattr(datamodule, "fit_trajectories", None)):
        local = datamodule.fit_trajectories(batches * int(getattr(datamodule, "batch_size", 1)))
    else:
        loaded = list(itertools.islice(datamodule.train_dataloader(), batches))
        local = {name: torch.cat([batch[name] for batch in loaded]) for name in ("trajectory", "ego_status")}
    return {name: module.all_gather(value.to(module.device)).reshape(-1, *value.shape[1:]).cpu() for name, value in local.items()}


class ChainedPlanner(NonFiniteLossGuard, L.LightningModule):
    def __init__(
        self,
        representation: Representation = "video",
        video_mode: VideoMode = "isolated",
        preset: PresetName = "paper",
        pretrained: str | None = None,
        vae: str | None = None,
        video_checkpoint: str | None = None,
        denoise_step: int = 1,
        sampling_steps: int = 30,
        sampling_shift: float | None = None,
        sampling_schedule: SamplingSchedule = "scheduler",
        feature_blocks: list[int] | None = None,
        feature_pool: int = 1,
        feature_tokens: Literal["all", "history", "future"] = "all",
        constant_prompt: str | None = None,
        future_latent_frames: int = 8,
        history_rate_hz: float = 2.0,
        image_backbone: str | None = None,
        image_pretrained: str | None = None,
        vlm: str | None = None,
        vlm_pretrained: str | None = None,
        allow_random_weights: bool = False,
        pixel_patch: int = 16,
        feature_norm: bool = False,
        feature_dropout: float = 0.0,
        action_preset: Literal["tiny", "paper"] | None = None,
        action_arch: ActionArch = "paper",
        action_steps: int = 5,
        action_noise_scale: float = 1.0,
        action_time_sampling: FlowTimeSampling = "uniform",
        action_time_logit_mean: float = 0.0,
        action_time_logit_std: float = 1.0,
        prompt_dropout: float = 0.0,
        dropout_prompt: str = "",
        ema: dict[str, bool | int | float] | None = None,
        ego_prior: bool = False,
        kinematic_residual: bool = False,
        video_loss_weight: float = 1.0,
        normalizer_batches: int = 50,
        reliance_checks: bool = True,
        optimizer: OptimizerCallable = torch.optim.AdamW,
        lr_scheduler: LRSchedulerCallable | None = None,
        seed: int = 0,
        max_nonfinite_steps: int = 10,
        training_noise: Literal["batch", "keyed"] = "batch",
        frozen_dtype: Literal["float32", "bfloat16"] = "float32",
        gradient_checkpointing: bool = False,
    ) -> None:
        """
        Args:
            representation: Feature source: ``video`` (Video DiT latents), ``image`` (ResNet), ``vlm`` (LLaVA or Qwen2.5-VL),
                or ``pixels`` (raw patches of the history frames: the control, see ``pixel_features``).
            video_mode: ``frozen``, ``isolated`` (paper: detached features + video loss) or ``joint``.
            preset: Sizes of the video model (when ``pretrained`` is null) and, unless
                ``action_preset`` says otherwise, of the Action DiT: ``tiny`` or ``paper``.
            pretrained: Local diffusers LTX-Video folder (VAE, DiT, T5).
            vae: A diffusers VAE folder replacing the preset's / pretrained folder's VAE, or
                ``synthetic`` (trained on synthetic clips on first use; see ``VideoWorldModel``).
            video_checkpoint: Stage-2 drivelaw checkpoint whose Video DiT weights are loaded; ``none``
                (or null) plans on the ``preset`` / ``pretrained`` DiT; ``auto`` (the stage-3 config) is
                resolved by the CLI to the newest stage-2 checkpoint of the same output root.
            denoise_step: Video denoise step whose block features feed the planner (1 = first step).
            sampling_steps: Length of the video schedule the denoise step belongs to.
            sampling_shift: That schedule's time shift; null: the scheduler config's rule, as video
                generation uses (LTX: from the token count), so step k sits where generation has it.
            sampling_schedule: ``scheduler`` (the folder's scheduler config, as above) or
                ``linear_quadratic``: LTX's linear-quadratic levels, unshifted, on which the official
                pipeline computes the planner's features (10 steps: step 1 at sigma 1, 5 at 0.98, 10
                at 0.347; ``sampling_shift`` must be null).
            feature_blocks: Video DiT blocks to read (null: all).
            feature_pool: Average-pool video tokens spatially by this factor.
            feature_tokens: Which latent frames' tokens the planner reads: ``all`` (history and the
                future being denoised), ``history`` or ``future``.
            constant_prompt: One prompt for every sample instead of the batch's motion prompts (the
                official code plans with a constant one, written in its agent; README "Official
                weights"); applies where prompts are encoded, not to cached prompt embeddings.
            future_latent_frames: Noise latent frames after the history (one per future pose).
            history_rate_hz: Rate of the history frames (Hz), for RoPE's temporal coordinates.
            image_backbone: ResNet preset for ``representation: image`` (tiny | paper); null follows
                ``preset``, so the ablation overlay keeps the tiny overlay's sizes.
            image_pretrained: Local transformers ResNet folder.
            vlm: VLM preset for ``representation: vlm``: ``tiny`` (LLaVA) or ``tiny-qwen2.5-vl``
                (null: tiny; real runs give ``vlm_pretrained``).
            vlm_pretrained: Local transformers LLaVA or Qwen2.5-VL folder (the paper's VLM row: Qwen2.5-VL,
                as in ReCogDrive); the family is read from its ``config.json``.
            allow_random_weights: Let a non-tiny image / VLM feature source run on random weights
                (refused otherwise: such a row of the representation table measures a random
                projection); the test report says so either way.
            pixel_patch: Patch side in pixels of ``representation: pixels``.
            feature_norm: Standardize every feature token and channel with statistics of the
                first ``normalizer_batches`` training batches (``models.feature_norm``: lets a
                weak VAE's latents count; mind the buffer size at the paper preset).
            feature_dropout: In training, the share of samples whose features are replaced by blank
                ones (as the reliance check's "zeroed"), so that the planner keeps an ego-status
                plan and reads the scene as a correction; 0 (default, the paper) never. On the tiny
                chain at 8000 steps, 0.3 planned 1.32-1.36 m at 3 s in three runs against 1.37 m in
                one without: within the run-to-run spread, not yet a measured gain.
            action_preset: Action DiT sizes (paper: ~133M parameters); null follows ``preset``.
            action_arch: ``paper`` (drivelaw's Action DiT as the paper describes it) or ``official``
                (the released code's action expert, ``drivelaw.models.official_action``: one block per
                Video DiT block, its fixed trajectory range and sampling schedule; use it with
                ``feature_blocks: null``, ``feature_norm: false`` and ``action_steps: 10``, as the
                released weights do; README "Official weights").
            action_steps: Euler steps of the planner at inference (paper: 5).
            action_noise_scale: Scale of the noise a plan starts from: 1 draws a sample of the
                learned trajectory distribution (paper); 0 integrates from the noise's mean, one
                deterministic plan near the distribution's centre. L2 scores a sample with the
                distribution's spread added (about sqrt(2) x the error of its mean where the future is
                uncertain), so the two settings answer different questions; the test report says which.
            action_time_sampling: Distribution of the flow times t of the action loss (``drivelaw.diffusion.flow_times``):
                ``uniform`` (default; the paper gives none) or ``logit_normal``, t = sigmoid(mean + std n),
                the released trainer's (``configs/stage3.yaml``: mean 0.586, std 1).
            action_time_logit_mean: The logit-normal's mean (``action_time_sampling: logit_normal``).
            action_time_logit_std: The logit-normal's standard deviation.
            prompt_dropout: In training, the share of samples whose prompt the Video DiT reads as
                ``dropout_prompt`` instead, in the feature pass and the video loss alike (the released
                trainer's ``caption_dropout_p``: 0.06); 0 (default) never. Needs prompts or prompt
                embeddings in the batch, not cached features.
            dropout_prompt: The text a dropped prompt becomes (default: empty; the released trainer
                drops to a fixed negative prompt written in its trainer, not copied here).
            ema: Keep an exponential moving average of the trained weights (the Action DiT, the ego
                prior, and the Video DiT unless frozen) and evaluate, test and predict with it; keys
                are diffusers ``EMAModel``'s (``decay``, ``min_decay``, ``update_after_step``,
                ``use_ema_warmup``, ``inv_gamma``, ``power``; ``configs/stage3.yaml`` holds the
                released trainer's). Null (default): none. An EMA of a trained Video DiT holds a
                float copy of it (about 8 GB for the paper's 2B).
            ego_prior: Plan ego prior + flow residual: an :class:`~drivelaw.models.ego_prior.EgoPrior`
                (kinematic plan + an Ego Status MLP on standardized ego status, its own L1 loss)
                plans from ego status, and the Action DiT's flow learns only the rest
                (``trajectory - prior``, the prior detached), so its job is what the scene adds.
                Off (the paper): the flow learns the whole trajectory. ``action_arch: paper`` only.
            kinematic_residual: Plan the kinematic plan (present velocity, a present braking kept until
                standstill: :class:`~drivelaw.models.ego_prior.KinematicPrior`) + the flow's residual,
                nothing learned beside the flow, so whatever it adds beyond present motion comes from
                the features and ego status. The near poses, nearly fixed by present motion, are then
                standardized by the residual's small spread and planned precisely. Off (the paper):
                the whole trajectory. ``ego_prior`` includes it. ``action_arch: paper`` only.
            video_loss_weight: Weight of the Video DiT's own flow loss (isolated / joint); 0 skips that
                loss's DiT pass altogether, so no future frames are needed. ``joint`` with 0 is the
                released code's stage 3 (every Video DiT weight trained by the action loss alone;
                ``configs/ablations/video_mode_official.yaml``).
            normalizer_batches: Training batches used to fit the trajectory statistics (and the
                ego prior's ego-status moments).
            reliance_checks: ``drivelaw test`` also plans with deranged / zeroed features and zeroed
                ego status and reports the paired differences (feature reliance).
            optimizer: Optimizer over the trainable parameters (paper: AdamW, lr 3e-5, wd 1e-5).
            lr_scheduler: Optional scheduler, stepped every optimizer step (``configs/stage3.yaml``: the released
                trainer's 1000-step linear warm-up to the paper's fixed rate).
            seed: Seed of random initializations.
            max_nonfinite_steps: Non-finite training losses in a row that stop the run (each one
                skips its step; ``drivelaw.lit.nonfinite``).
            training_noise: How training draws the flow times, action noise, feature dropout and the
                Video DiT's noise: ``batch`` (torch's generator, once per batch) or ``keyed`` (per sample
                key and step, ``drivelaw.diffusion.keyed_noise``): with ``data.init_args.rank_split:
                batch``, N ranks at batch b then train exactly as one process at batch N x b.
            frozen_dtype: Dtype of the frozen VAE and T5 encoder of ``representation: video`` (``bfloat16`` halves their memory on
                the host and on every GPU; a VAE in another dtype makes other latents, so latent
                shards written by the float32 VAE no longer match its fingerprint).
            gradient_checkpointing: Recompute the Video DiT's block activations in the backward pass of its
                training (``isolated``: its video loss; ``joint``: the action loss too), as the released
                stage 3 does (``gradient_checkpointing: True``). At the paper's sizes that pass holds 4 + 8
                latent frames of 16 x 32 tokens (1024x512) = 6144 tokens per sample, 147k at batch 24: about
                28 blocks x 100 KiB of saved activations per token (bf16) without it, far beyond one GPU.
                Same gradients either way; no effect without a trained Video DiT (``frozen``, other representations).
        """
        super().__init__()
        self.save_hyperparameters(ignore=["optimizer", "lr_scheduler"])
        check_max_nonfinite_steps(max_nonfinite_steps)
        check_training_noise(training_noise)
        if action_steps < 1 or normalizer_batches < 1:
            raise ValueError(f"action_steps={action_steps} and normalizer_batches={normalizer_batches} must be >= 1")
        if not 0.0 <= feature_dropout < 1.0:
            raise ValueError(f"feature_dropout={feature_dropout} must be in [0, 1): the share of training samples planned on blank features")
        if video_loss_weight < 0:
            raise ValueError(f"video_loss_weight={video_loss_weight} must be >= 0 (0: no video loss and no video pass)")
        if action_noise_scale < 0:
            raise ValueError(f"action_noise_scale={action_noise_scale} must be >= 0 (1: sample a plan, 0: the deterministic plan)")
        if representation != "video" and video_mode != "frozen":
            raise ValueError(f"video_mode={video_mode!r} needs representation: video; image and vlm features are frozen")
        check_flow_time_sampling(action_time_sampling, action_time_logit_std)
        if not 0.0 <= prompt_dropout < 1.0:
            raise ValueError(f"prompt_dropout={prompt_dropout} must be in [0, 1): the share of training samples whose prompt is dropped")
        if prompt_dropout > 0 and representation != "video":
            raise ValueError(f"prompt_dropout={prompt_dropout} needs representation: video (only the Video DiT reads prompts); set it to 0")
        torch.manual_seed(seed)
        self.features = self._build_features()
        if representation == "video":  # the frozen VAE and T5 are rebuilt from the config, not saved
            keep_out_of_state_dict(self, FROZEN_PARTS)
        if action_arch == "official" and feature_norm:
            raise ConfigError("action_arch: official reads the Video DiT's block outputs as they are; set feature_norm: false")
        if action_arch == "official" and (ego_prior or kinematic_residual):
            raise ConfigError(
                "action_arch: official samples the whole trajectory in its fixed range; set ego_prior: false and kinematic_residual: false"
            )
        if ego_prior and kinematic_residual:
            raise ConfigError("ego_prior: true already plans from the kinematic plan (and corrects it); set kinematic_residual: false")
        action_preset = action_preset or ("tiny" if preset == "tiny" else "paper")
        self.action_dit, self.normalizer = build_action_model(action_arch, action_preset, self.features.feature_dims)
        self.feature_normalizer = FeatureNormalizer(len(self.features.feature_dims)) if feature_norm else None
        self.ego_prior = build_ego_prior(ego_prior, self.action_dit)
        self.kinematic_prior = build_kinematic_prior(kinematic_residual, self.action_dit)
        self.optimizer, self.lr_scheduler = optimizer, lr_scheduler
        if video_mode == "frozen" and representation == "video":
            self.features.dit.requires_grad_(False)
        if representation == "video" and video_mode == "joint" and video_loss_weight == 0 and denoise_step == 1:
            # The action loss alone, on the block outputs of one DiT pass, never reaches the later blocks
            # and the output head: trained by nothing, they are frozen (DDP expects a gradient for every
            # trained parameter; from denoise step 2 the earlier Euler steps reach them all).
            for parameter in self.features.dit.parameters_after(max(self.features.blocks)):
                parameter.requires_grad_(False)
        if representation == "video":
            self.features.dit.set_gradient_checkpointing(gradient_checkpointing)
        self.ema = PlannerEMA(self.ema_parts(), ema) if ema is not None else None

    @property
    def plan_prior(self) -> EgoPrior | KinematicPrior | None:
        """What the flow's residual plan is added to: the ego prior, the kinematic plan or nothing."""
        return self.ego_prior if self.ego_prior is not None else self.kinematic_prior

    def ema_parts(self) -> dict[str, torch.nn.Module]:
        """The parts stage 3 trains, by their :class:`~drivelaw.lit.planner_ema.PlannerEMA` names."""
        parts = {"action_dit": self.action_dit}
        if self.ego_prior is not None:
            parts["ego_prior"] = self.ego_prior
        if self.hparams.representation == "video" and self.hparams.video_mode != "frozen":
            parts["video_dit"] = self.features.dit
        return parts

    def use_averaged_weights(self, on: bool = True) -> None:
        """Plan with the EMA weights (``on``) or the trained ones; nothing without an EMA. Lightning's
        evaluation loops switch them; ``drivelaw.api`` calls it after loading a checkpoint."""
        if self.ema is not None and self.ema.in_use != on:
            self.ema.swap(self.ema_parts())

    def _build_features(self):
        hp = self.hparams
        self.vae_folder = None
        if hp.representation == "video":
            from drivelaw.lit.vae_cache import resolve_vae
            from drivelaw.lit.video import check_same_vae, checkpoint_path_or_none, load_dit_weights

            self.vae_folder = resolve_vae(hp.vae, hp.preset)
            # An FSDP2 rank but 0 builds the DiT on the meta device; configure_model fills it from rank 0.
            dit_device = sharded_init_device()
            source, self.random_feature_weights = build_feature_source(hp, self.vae_folder, dit_device)
            video_checkpoint = checkpoint_path_or_none(hp.video_checkpoint, "video_checkpoint")
            if video_checkpoint and dit_device is None:
                record = load_dit_weights(source.dit, video_checkpoint, "video_checkpoint")
                check_same_vae(record, source.vae, "video_checkpoint")
            return source
        source, self.random_feature_weights = build_feature_source(hp)
        return source

    # -- features -----------------------------------------------------------------------------

    def compute_features(
        self, batch: dict, generator: torch.Generator | None = None, keyed: bool = False, draws: KeyedDraws | None = None
    ) -> list[torch.Tensor]:
        """Per-level features ``[(B, N, C)]``: from the batch (feature shards) or the source.

        ``keyed`` draws the Video DiT's future-latent noise per sample key (evaluation, prediction);
        ``draws`` per sample key and training step (``training_noise: keyed``)."""
        if "features" in batch:
            return [f.to(self.dtype) for f in batch["features"]]
        with_grad = self.hparams.video_mode == "joint" and self.training
        with torch.set_grad_enabled(with_grad and torch.is_grad_enabled()):
            features = source_features(
                self.features, self.hparams.representation, batch, generator,
                noise_keys=list(batch["key"]) if keyed or draws is not None else None,
                noise_salt=f"{draws.salt}/video-features" if draws is not None else "video-features",
            )
        return features if with_grad else [f.detach() for f in features]

    def feature_sigma(self) -> float | None:
        """Noise level of the future latent tokens in the Video DiT pass the features come from: the
        source's last pass, else the feature shards' record (None: not video features, or not recorded)."""
        if self.hparams.representation != "video":
            return None
        if self.features.last_feature_sigma is not None:
            return self.features.last_feature_sigma
        provenance = getattr(getattr(self._trainer, "datamodule", None), "provenance", None) or {}
        return provenance.get("feature_sigma")

    def scene_features(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        """What the Action DiT reads: the features, standardized when ``feature_norm`` is on."""
        return features if self.feature_normalizer is None else self.feature_normalizer.normalize(features)

    def blank_features(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        """Features without information (the reliance check's "zeroed"): zeros, or with
        ``feature_norm`` the training mean, which the Action DiT then reads as zeros."""
        if self.feature_normalizer is None:
            return [torch.zeros_like(f) for f in features]
        return self.feature_normalizer.blank(features)

    def drop_features(
        self, features: list[torch.Tensor], generator: torch.Generator | None = None, draws: KeyedDraws | None = None
    ) -> list[torch.Tensor]:
        """In training, each sample's features ``[(B, N, C)]`` replaced by :meth:`blank_features` with
        probability ``feature_dropout``; unchanged in evaluation."""
        share = self.hparams.feature_dropout
        if not self.training or share == 0:
            return features
        keep = draw_rand((features[0].shape[0],), "feature_dropout", draws, generator, features[0].device) >= share  # (B,)
        return [torch.where(keep[:, None, None], f, blank) for f, blank in zip(features, self.blank_features(features))]

    # -- losses ---------------------------------------------------------------------------------

    def action_loss(
        self, batch: dict, features: list[torch.Tensor], generator: torch.Generator | None = None, draws: KeyedDraws | None = None
    ) -> torch.Tensor:
        """The flow-matching loss of the Action DiT; noise from ``draws`` (keyed) when given, else ``generator``.
        With ``ego_prior`` the flow's target is the trajectory minus the prior's plan, and the prior's L1
        loss is added (the two share no parameter); with ``kinematic_residual`` the target is the
        trajectory minus the kinematic plan."""
        trajectory = batch["trajectory"].to(self.dtype)  # (B, H, 3)
        prior_loss = 0.0
        if self.ego_prior is not None:
            prior = self.ego_prior(batch["ego_status"].to(self.dtype))  # (B, H, 3)
            prior_loss = F.l1_loss(prior, trajectory)
            trajectory = trajectory - prior.detach()
        elif self.kinematic_prior is not None:
            trajectory = trajectory - self.kinematic_prior(batch["ego_status"].to(self.dtype))
        a0 = self.normalizer.normalize(trajectory)  # (B, H, 3)
        hp = self.hparams
        t = draw_flow_times(
            a0.shape[0], hp.action_time_sampling, hp.action_time_logit_mean, hp.action_time_logit_std, draws, generator, a0.device, a0.dtype
        )  # (B,)
        noise = draw_randn(a0.shape, "action_noise", draws, generator, a0.device, a0.dtype)
        a_t = add_noise(a0, noise, t)
        features = self.scene_features(self.drop_features(features, generator, draws))
        ego_status = batch["ego_status"].to(a0.dtype)
        if isinstance(self.action_dit, OfficialActionExpert):  # integer timesteps round(1000 t), as it samples
            t = (t * 1000).round() / 1000
            a_t = add_noise(a0, noise, t)
            timesteps = (t * 1000).long()[:, None].expand(a0.shape[:2])  # (B, H)
            velocity = self.action_dit(a_t, timesteps, ego_status, features)  # (B, H, 3)
        else:
            velocity = self.action_dit(a_t, t, ego_status, features)  # (B, H, 3)
        return F.mse_loss(velocity.float(), velocity_target(a0, noise).float()) + prior_loss

    def video_loss(self, batch: dict, generator: torch.Generator | None = None, draws: KeyedDraws | None = None) -> torch.Tensor:
        """The Video DiT's own flow loss on history + future frames (one latent frame each)."""
        if "future" not in batch and "future_latents" not in batch:
            raise ValueError(
                f"video_mode={self.hparams.video_mode!r} trains the Video DiT on future frames: set "
                "data.init_args.with_future_frames: true (or use video_mode: frozen)"
            )
        source: VideoDiTFeatures = self.features
        with torch.no_grad():  # the VAE and T5 are frozen; planning-latent shards bring their outputs
            history = batch.get("history_latents")
            history = source.encode_history(batch["history"]) if history is None else history  # (B, C, T, h, w)
            future = batch.get("future_latents")
            future = source.encode_history(batch["future"]) if future is None else future  # (B, C, F, h, w)
            if "prompt_embeds" in batch:
                prompt_embeds, prompt_mask = batch["prompt_embeds"], batch["prompt_mask"]
            else:
                prompt_embeds, prompt_mask = source.text(list(batch["prompt"]))
        latents = torch.cat([history, future], dim=2).to(self.dtype)
        batch_size, _, frames, height, width = latents.shape
        token_shape = (batch_size, frames, height, width)
        uniform = draw_rand(token_shape, "video_sigma", draws, generator, latents.device)
        sigma, loss_mask = sample_token_sigmas(token_shape, history.shape[2], device=latents.device, uniform=uniform)
        noise = draw_randn(latents.shape, "video_noise", draws, generator, latents.device, latents.dtype)
        velocity = source.dit(add_noise(latents, noise, sigma), sigma.to(latents.dtype), prompt_embeds.to(latents.dtype), prompt_mask, source.fps)
        return flow_matching_loss(velocity, velocity_target(latents, noise), loss_mask)

    def drop_prompts(self, batch: dict, draws: KeyedDraws | None = None) -> dict:
        """In training, the batch with each sample's prompt embedding ``(B, L, D)`` and mask ``(B, L)``
        replaced by ``dropout_prompt``'s with probability ``prompt_dropout``; as it is otherwise.
        The feature pass and the video loss then both read the embeddings it carries."""
        share = self.hparams.prompt_dropout
        if share == 0:
            return batch
        if "features" in batch:
            raise ConfigError(
                f"prompt_dropout={share} changes the prompts the Video DiT reads, but this batch brings cached features "
                "(computed with the prompts): set model.init_args.prompt_dropout: 0, or train from frames or planning latents"
            )
        source: VideoDiTFeatures = self.features
        size = len(batch["key"])
        with torch.no_grad():  # T5 is frozen
            if "prompt_embeds" in batch:
                embeds, mask = batch["prompt_embeds"], batch["prompt_mask"]
            else:
                prompts = [source.constant_prompt] * size if source.constant_prompt is not None else list(batch["prompt"])
                embeds, mask = source.text(prompts)
            dropped_embeds, dropped_mask = source.text([self.hparams.dropout_prompt])  # (1, L, D), (1, L)
        drop = draw_rand((size,), "prompt_dropout", draws, None, embeds.device) < share  # (B,)
        embeds = torch.where(drop[:, None, None], dropped_embeds.to(embeds.device, embeds.dtype), embeds)
        mask = torch.where(drop[:, None], dropped_mask.to(mask.device, mask.dtype), mask)
        return {**batch, "prompt_embeds": embeds, "prompt_mask": mask}

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        draws = training_draws(self.hparams.training_noise, batch["key"], self.global_step)
        batch = self.drop_prompts(batch, draws)
        features = self.compute_features(batch, draws=draws)
        loss = self.action_loss(batch, features, draws=draws)
        self.log("train/action_loss", loss, prog_bar=True, batch_size=len(batch["key"]))
        trains_video = self.hparams.video_mode in ("isolated", "joint") and self.hparams.video_loss_weight != 0
        if self.hparams.representation == "video" and trains_video and "features" not in batch:
            video = self.video_loss(batch, draws=draws)
            self.log("train/video_loss", video, batch_size=len(batch["key"]))
            loss = loss + self.hparams.video_loss_weight * video
        loss = self.finite_loss(loss, batch)
        if loss is not None:
            self.log("train/loss", loss, batch_size=len(batch["key"]))
        return loss

    # -- EMA: updated after every optimizer step, swapped in for evaluation -------------------------

    def optimizer_step(self, *args, **kwargs) -> None:
        super().optimizer_step(*args, **kwargs)
        # Here, once per optimizer step, not in on_train_batch_end: ModelCheckpoint saves in its own
        # on_train_batch_end, which runs before the module's, and would miss this step's update.
        if self.ema is not None:
            self.ema.update(self.ema_parts())

    def on_validation_model_eval(self) -> None:
        super().on_validation_model_eval()
        self.use_averaged_weights(True)

    def on_validation_epoch_end(self) -> None:
        # After the callbacks' epoch end (the trajectory plots plan with the EMA), before any checkpoint.
        self.use_averaged_weights(False)

    def on_test_model_eval(self) -> None:
        super().on_test_model_eval()
        self.use_averaged_weights(True)

    def on_test_end(self) -> None:
        self.use_averaged_weights(False)

    def on_predict_model_eval(self) -> None:
        super().on_predict_model_eval()
        self.use_averaged_weights(True)

    def on_predict_end(self) -> None:
        self.use_averaged_weights(False)

    def _evaluate(self, batch: dict, prefix: str) -> dict:
        # Noise per sample key: a sample's plan does not depend on its batch (see keyed_noise.py).
        # Every forward runs on the whole batch, padding rows too (under FSDP2 all ranks run the same
        # ones); the logged means take the real rows only (drivelaw.data.padding).
        features = self.compute_features(batch, keyed=True)
        plan = scored_plan(self.plan(batch, features=features), batch["trajectory"])  # (B, F, 3)
        real_plan, real_truth = real_values(batch, plan, batch["trajectory"])  # (R, F, 3): the real rows
        metrics = l2_at_horizons(real_plan, real_truth) if len(real_plan) else {}
        if plan.shape[1] == self.action_dit.config.horizon:  # the flow loss needs the whole horizon's ground truth
            draws = KeyedDraws.of(batch["key"], f"{prefix}-action-loss")  # as the plans: per sample
            loss = self.action_loss(batch, features, draws=draws)
            if batch_weight(batch):  # a mean over the whole batch: logged for batches of real rows only
                metrics["action_loss"] = loss
        sigma = self.feature_sigma()
        if sigma is not None and metrics:  # where on the video schedule the features were read (the denoise-step ablation's rows)
            metrics["feature_sigma"] = sigma
        if metrics:  # a padding batch logs nothing: a weight of 0 would still make its NaN the mean's
            self.log_dict({f"{prefix}/{k}": v for k, v in metrics.items()}, batch_size=len(real_plan), sync_dist=True)
        return {"plan": plan, "features": features, **metrics}

    def validation_step(self, batch: dict, batch_idx: int) -> dict:
        out = self._evaluate(batch, "val")
        out.pop("features")
        return out

    def test_step(self, batch: dict, batch_idx: int) -> dict:
        """The plan, and with ``reliance_checks`` the plans of :data:`~drivelaw.metrics.planning.reliance.VARIANTS`
        (same action noise) under ``variants``, which ``PlanningMetricsReport`` turns into paired differences."""
        out = self._evaluate(batch, "test")
        features = out.pop("features")
        if self.hparams.reliance_checks and len(batch["key"]) >= 2:
            variants = self.reliance_plans(batch, features)
            out["variants"] = {name: scored_plan(plan, batch["trajectory"]) for name, plan in variants.items()}
        elif self.hparams.reliance_checks and real_rows(batch) is not None:
            # Several ranks, a last batch of one: its variants cannot be scored (no other sample to
            # take features from), but under FSDP2 its forwards must match the other ranks' at this step.
            self.reliance_plans(batch, features, order=torch.zeros(1, dtype=torch.long, device=features[0].device))
        return out

    def reliance_plans(self, batch: dict, features: list[torch.Tensor], order: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Plans ``(B, H, 3)`` with another sample's features (``order`` ``(B,)``: whose; default a
        derangement), zeroed features, zeroed ego status."""
        order = derangement(len(batch["key"]), features[0].device) if order is None else order
        return {
            "deranged_features": self.plan(batch, features=[f[order] for f in features]),
            "zero_features": self.plan(batch, features=self.blank_features(features)),
            "zero_ego_status": self.plan({**batch, "ego_status": torch.zeros_like(batch["ego_status"])}, features=features),
        }

    # -- planning -------------------------------------------------------------------------------

    @torch.no_grad()
    def plan(
        self,
        batch: dict,
        features: list[torch.Tensor] | None = None,
        steps: int | None = None,
        reuse_features: bool = True,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Trajectories ``(B, H, 3)`` (x, y in m, heading in rad; anchor ego frame) by Euler steps
        from noise: drawn from ``generator`` if given, else per sample key when the batch has
        ``key`` (the same plan for a sample at any batch size). ``reuse_features=False`` recomputes the features at every action
        step (what public implementations do; kept for the benchmark)."""
        keyed = generator is None and "key" in batch
        if features is None:
            features = self.compute_features(batch, generator, keyed=keyed)
        refresh = None
        if not reuse_features:
            def refresh() -> list[torch.Tensor]:
                return self.scene_features(self.compute_features(batch, generator, keyed=keyed))
        return euler_plan(
            self.action_dit, self.normalizer, self.scene_features(features), batch["ego_status"],
            steps or self.hparams.action_steps, self.hparams.action_noise_scale,
            keys=list(batch["key"]) if keyed else None, generator=generator, refresh=refresh, ego_prior=self.plan_prior,
        )

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        """``key``, ``plan`` ``(B, H, 3)``, the ``features`` it planned from (``[(B, N, D)]``) and the ``batch``.

        Noise is drawn per sample key, as in ``drivelaw test``, so the plans are the scored ones.
        A planner whose trajectory statistics are not fitted yet (not trained: what
        ``drivelaw cache-features`` runs) returns no ``plan``, only the features."""
        features = self.compute_features(batch, keyed=True)
        out = {"key": batch["key"], "features": features, "batch": batch}
        if bool(self.normalizer.fitted):
            out["plan"] = self.plan(batch, features=features)
        else:
            rank_zero_warn("ChainedPlanner.predict_step: the planner is not trained (trajectory statistics not fitted); no plan, features only")
        return out

    # -- set-up ---------------------------------------------------------------------------------

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Record the frozen VAE and T5 the planner saw (they are rebuilt, not saved): their fingerprints,
        and the folder ``vae: synthetic`` resolved to, so that ``load_planning_policy`` rebuilds and
        checks the same ones (random preset weights differ between library versions). Also the
        planning view of the data module (frame size, history and future rates; the shards' record for
        feature and planning-latent shards), from which the NAVSIM agent builds its input."""
        super().on_save_checkpoint(checkpoint)  # the non-finite step counts
        if self.ema is not None and self.ema.in_use:  # saved mid-evaluation: each weight back where it belongs
            self.ema.swap_in_state_dict(checkpoint["state_dict"])
        record = {}
        if self.hparams.representation == "video":
            from drivelaw.models.fingerprint import encoder_fingerprint, model_fingerprint

            record = {
                "vae_fingerprint": model_fingerprint(self.features.vae),
                "vae_encoder_fingerprint": encoder_fingerprint(self.features.vae),
                "text_fingerprint": model_fingerprint(self.features.text),
                "vae_folder": self.vae_folder,
            }
        view = getattr(getattr(self._trainer, "datamodule", None), "planning_view", None)
        if view:
            record["planning_view"] = dict(view)
        if record:
            checkpoint["drivelaw"] = record

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        """A checkpoint without EMA weights gives an EMA planner its own as the average's start; one
        with them, loaded into a planner without an EMA (``ema: null``), leaves them out."""
        super().on_load_checkpoint(checkpoint)  # the non-finite step counts
        state = checkpoint.get("state_dict")
        if state is None:  # a sharded checkpoint is read elsewhere
            return
        if self.ema is None:
            for key in [key for key in state if key.startswith("ema.")]:
                del state[key]
        elif self.ema.fill_missing(state):
            rank_zero_warn("ChainedPlanner: the checkpoint holds no EMA weights; the EMA starts from its weights")

    def setup(self, stage: str) -> None:
        # Feature shards (FeatureDataModule) must come from this planner's feature source and settings,
        # planning-latent shards (PlanningLatentDataModule) must come from this planner's VAE and T5.
        provenance = getattr(getattr(self._trainer, "datamodule", None), "provenance", None)
        if provenance is None:
            return
        from drivelaw.data.planning_latents import PLANNING_LATENT_SCHEMA
        from drivelaw.lit.shard_provenance import check_feature_provenance, check_planning_latent_provenance

        if provenance.get("schema") == PLANNING_LATENT_SCHEMA:
            check_planning_latent_provenance(provenance, self)
        else:
            check_feature_provenance(provenance, self)

    def on_fit_start(self) -> None:
        if not bool(self.normalizer.fitted):
            self.fit_trajectory_statistics()
        if self.feature_normalizer is not None and not bool(self.feature_normalizer.fitted):
            self.fit_feature_statistics()

    @torch.no_grad()
    def fit_feature_statistics(self) -> None:
        """Fit ``feature_normalizer`` on the first ``normalizer_batches`` training batches, summed over
        ranks, once at fit start (in isolated / joint mode the Video DiT's features drift from them)."""
        datamodule = self.trainer.datamodule
        batches = itertools.islice(datamodule.train_dataloader(), self.hparams.normalizer_batches)
        total = FeatureNormalizer.summed_moments(
            self.compute_features(datamodule.on_after_batch_transfer(move_data_to_device(batch, self.device), 0), keyed=True)
            for batch in batches
        )
        if self.trainer.world_size > 1:
            total = [self.all_gather(m).sum(0) for m in total]
        self.feature_normalizer.fit_moments([m.cpu() for m in total])
        self.feature_normalizer.to(self.device)

    def fit_trajectory_statistics(self) -> None:
        """:meth:`fit_plan_statistics` on the first ``normalizer_batches`` training batches of every rank."""
        self.fit_plan_statistics(first_training_examples(self, self.hparams.normalizer_batches))

    def fit_plan_statistics(self, examples: dict[str, torch.Tensor]) -> None:
        """Fit the trajectory normalizer (and the ego prior's moments) on ``trajectory`` ``(N, H, 3)``
        and ``ego_status`` ``(N, 8)``.

        With ``ego_prior`` the normalizer standardizes the flow's target, so it is fitted on the
        trajectories minus the prior's kinematic plan (its MLP is untrained yet and learns the rest),
        as with ``kinematic_residual``."""
        trajectories = examples["trajectory"]
        if self.ego_prior is not None:
            self.ego_prior.fit(examples["ego_status"]).to(self.device)
        if self.plan_prior is not None:
            trajectories = trajectories - self.plan_prior.kinematic(examples["ego_status"])
        self.normalizer.fit(trajectories)
        self.normalizer.to(self.device)

    def configure_model(self) -> None:
        """Under :class:`~drivelaw.distributed.FSDP2Strategy`: shard the Action DiT per block, and the
        Video DiT per block when this planner runs it (not on cached features alone)."""
        sharded = [(self.action_dit, self.action_dit.blocks)]
        if self.ego_prior is not None:
            sharded.append((self.ego_prior, []))
        if self.hparams.representation == "video":
            sharded.append((self.features.dit, self.features.dit.blocks))
        if self.ema is not None:
            sharded += [(part, getattr(part, "blocks", [])) for part in self.ema.averaged.module.values()]
        parallelize_for_trainer(self._trainer, sharded)

    def configure_optimizers(self):
        parameters = [p for p in self.parameters() if p.requires_grad]
        return step_schedule(self.optimizer(parameters), self.lr_scheduler, self.trainer.max_steps)

