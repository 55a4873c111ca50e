"""DriveLaW-Act at inference, without Lightning: feature source -> Action DiT -> trajectories.

:class:`~drivelaw.lit.planner.ChainedPlanner` trains the planner; this module holds what a plan
needs, shared with it: building the feature source from the planner's hyperparameters
(:func:`build_feature_source`), computing features (:func:`source_features`) and the Euler
integration of the flow (:func:`euler_plan`). :func:`load_planning_policy` rebuilds a trained
planner from its checkpoint with torch, diffusers and transformers alone (no Lightning, no
WebDataset, no OpenCV), which is how the NAVSIM agent runs inside NAVSIM's environment.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any, Literal

import torch
from torch import nn

from drivelaw.diffusion.keyed_noise import keyed_randn
from drivelaw.errors import ConfigError
from drivelaw.models.action_dit import ActionDiT, build_action_dit
from drivelaw.models.ego_prior import EgoPrior, KinematicPrior
from drivelaw.models.feature_norm import FeatureNormalizer
from drivelaw.models.official_action import (
    OFFICIAL_ACTION_PRESETS,
    OfficialActionExpert,
    OfficialTrajectoryNormalizer,
    official_sample,
)
from drivelaw.models.trajectory_norm import TrajectoryNormalizer

if TYPE_CHECKING:
    from drivelaw.models.vae import VideoVAE

ActionArch = Literal["paper", "official"]
"""``paper``: drivelaw's :class:`~drivelaw.models.action_dit.ActionDiT` as the paper describes it;
``official``: the released code's action expert (:mod:`drivelaw.models.official_action`)."""

FROZEN_PARTS = ("features.vae.", "features.text.")
"""State-dict prefixes of a ``representation: video`` planner that are rebuilt from the config, never saved."""

EMA_PREFIX = "ema.averaged.module."
"""State-dict prefix of a planner's EMA weights (``ChainedPlanner(ema=...)``, :mod:`drivelaw.lit.planner_ema`)."""
EMA_PART_PREFIXES = {"action_dit": "action_dit.", "ego_prior": "ego_prior.", "video_dit": "features.dit."}
"""The parts an EMA averages, by their names under :data:`EMA_PREFIX`, and their live state-dict prefixes."""


def averaged_planning_state(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A planner state dict with its EMA weights (if it holds any) in place of the live ones and no
    ``ema.`` entries: the weights the planner is evaluated with."""
    out = {key: value for key, value in state.items() if not key.startswith("ema.")}
    for key, value in state.items():
        if key.startswith(EMA_PREFIX):
            part, rest = key[len(EMA_PREFIX):].split(".", 1)
            out[EMA_PART_PREFIXES[part] + rest] = value
    return out


def build_feature_source(hp: Mapping[str, Any], vae: str | None = None, dit_device: torch.device | None = None) -> tuple[nn.Module, bool]:
    """The planner's feature source from ``ChainedPlanner``'s hyperparameters, and whether its
    weights are random (an image / VLM source without pretrained weights).

    ``vae`` is the VAE folder that replaces the preset's or pretrained folder's VAE (``vae:
    synthetic`` already resolved to its folder); ``dit_device: meta`` builds the Video DiT's
    structure only (FSDP2 ranks but 0). A video checkpoint's weights are not loaded here.
    """
    representation = hp["representation"]
    if representation == "video":
        from drivelaw.diffusion.schedules import FlowSchedule, build_sampling_schedule
        from drivelaw.models.build import build_video_models, frozen_torch_dtype
        from drivelaw.models.video_features import VideoDiTFeatures

        models = build_video_models(
            hp["preset"], hp["pretrained"], seed=hp["seed"], vae=vae, dit_device=dit_device,
            frozen_dtype=frozen_torch_dtype(hp.get("frozen_dtype", "float32")),
        )
        source = VideoDiTFeatures(
            models.vae, models.dit, models.text, hp["feature_blocks"], hp["denoise_step"], hp["sampling_steps"],
            future_frames=hp["future_latent_frames"], history_rate_hz=hp["history_rate_hz"], pool=hp["feature_pool"],
            schedule=build_sampling_schedule(  # checkpoints saved before sampling_schedule existed: the folder's
                hp.get("sampling_schedule", "scheduler"), FlowSchedule.from_folder(hp["pretrained"], hp["preset"]), hp["sampling_shift"]
            ),
            sampling_shift=hp["sampling_shift"], tokens=hp["feature_tokens"],
            constant_prompt=hp.get("constant_prompt"),
        )
        return source, False
    if representation == "image":
        from drivelaw.models.image_features import ImageBackboneFeatures

        backbone = hp["image_backbone"] or ("tiny" if hp["preset"] == "tiny" else "paper")
        random_weights = hp["image_pretrained"] is None
        if random_weights and backbone != "tiny" and not hp["allow_random_weights"]:
            raise ConfigError(
                f"representation: image with a random {backbone!r} ResNet measures a random projection; set "
                "model.init_args.image_pretrained to a local transformers ResNet folder, or allow_random_weights: true"
            )
        return ImageBackboneFeatures(backbone, pretrained=hp["image_pretrained"]), random_weights
    if representation == "pixels":
        from drivelaw.models.pixel_features import PixelPatchFeatures

        return PixelPatchFeatures(hp["pixel_patch"]), False
    if representation == "vlm":
        from drivelaw.models.vlm_features import build_vlm_features

        random_weights = hp["vlm_pretrained"] is None
        if random_weights and hp["preset"] != "tiny" and not hp["allow_random_weights"]:
            raise ConfigError(
                "representation: vlm without vlm_pretrained runs a random tiny VLM; set model.init_args.vlm_pretrained "
                "to a local LLaVA or Qwen2.5-VL folder, or allow_random_weights: true"
            )
        return build_vlm_features(hp["vlm"], pretrained=hp["vlm_pretrained"]), random_weights
    raise ValueError(f"representation must be video, image, vlm or pixels, got {representation!r}")


def build_action_model(arch: ActionArch, preset: str, feature_dims: Sequence[int]) -> tuple[nn.Module, nn.Module]:
    """The action model that reads features of ``feature_dims`` and its trajectory normalizer.

    ``paper``: :class:`ActionDiT` of ``ACTION_PRESETS[preset]`` with a fitted per-pose standardization;
    ``official``: :class:`OfficialActionExpert` of ``OFFICIAL_ACTION_PRESETS[preset]``, one block per
    feature level (each a Video DiT block's output, all of one width) and the official fixed range.
    """
    if arch == "paper":
        action_dit = build_action_dit(preset, feature_dims=feature_dims)
        return action_dit, TrajectoryNormalizer(horizon=action_dit.config.horizon)
    if arch != "official":
        raise ConfigError(f"action_arch must be paper or official, got {arch!r}")
    if preset not in OFFICIAL_ACTION_PRESETS:
        raise ConfigError(f"unknown action preset {preset!r} for action_arch: official; choose one of {sorted(OFFICIAL_ACTION_PRESETS)}")
    if len(set(feature_dims)) != 1:
        raise ConfigError(
            f"action_arch: official reads one Video DiT block output per action block, all of one width; got feature "
            f"widths {sorted(set(feature_dims))} (use representation: video with feature_blocks: null)"
        )
    config = replace(OFFICIAL_ACTION_PRESETS[preset], depth=len(feature_dims), video_width=int(feature_dims[0]))
    return OfficialActionExpert(config), OfficialTrajectoryNormalizer()


def source_features(
    source: nn.Module,
    representation: str,
    batch: Mapping[str, Any],
    generator: torch.Generator | None = None,
    noise_keys: list[str] | None = None,
    noise_salt: str = "video-features",
) -> list[torch.Tensor]:
    """Per-level features ``[(B, N, C)]`` of ``batch`` from ``source``. A video source reads the
    history frames (or their latents) and the prompt (or its embedding); its future-latent noise is
    drawn per sample key when ``noise_keys`` are given, else from ``generator``."""
    if representation != "video":
        return source(batch["history"])
    return source(
        history=batch.get("history"),
        prompts=batch.get("prompt"),
        history_latents=batch.get("history_latents"),
        prompt_embeds=batch.get("prompt_embeds"),
        prompt_mask=batch.get("prompt_mask"),
        generator=generator,
        noise_keys=noise_keys,
        noise_salt=noise_salt,
    )


def euler_plan(
    action_dit: ActionDiT | OfficialActionExpert,
    normalizer: TrajectoryNormalizer | OfficialTrajectoryNormalizer,
    scene_features: list[torch.Tensor],
    ego_status: torch.Tensor,
    steps: int,
    noise_scale: float,
    keys: list[str] | None = None,
    generator: torch.Generator | None = None,
    refresh: Callable[[], list[torch.Tensor]] | None = None,
    ego_prior: EgoPrior | KinematicPrior | None = None,
) -> torch.Tensor:
    """Trajectories ``(B, H, 3)`` (x, y in m, heading in rad; anchor ego frame): ``steps`` Euler
    steps of the Action DiT's flow from t = 1 to 0 (uniform in t; an :class:`OfficialActionExpert`
    steps on the official schedule, :func:`~drivelaw.models.official_action.official_sample`).

    The start is ``noise_scale`` x noise drawn per sample key when ``keys`` are given (a sample's
    plan does not depend on its batch), else from ``generator``. ``scene_features`` are what the
    Action DiT reads (already standardized); their keys and values are projected once for all
    steps, unless ``refresh`` gives new ones before every step after the first. With ``ego_prior``
    (an :class:`EgoPrior`, or the :class:`KinematicPrior` of ``kinematic_residual``) the flow plans
    the residual and the prior's plan is added to it.
    """
    dtype = next(action_dit.parameters()).dtype
    ego_status = ego_status.to(dtype)
    shape = (ego_status.shape[0], action_dit.config.horizon, action_dit.config.pose_dim)
    if keys is not None:
        actions = keyed_randn(list(keys), shape[1:], "action", ego_status.device, dtype)
    else:
        actions = torch.randn(shape, generator=generator, device=ego_status.device, dtype=dtype)
    actions = actions * noise_scale
    if isinstance(action_dit, OfficialActionExpert):  # the official schedule, clamp and range
        if refresh is not None:
            raise ValueError("action_arch: official reads the features of one Video DiT pass; reuse_features=False is not supported")
        if ego_prior is not None:
            raise ValueError("action_arch: official samples the whole trajectory; it takes no ego prior")
        return normalizer.denormalize(official_sample(action_dit, ego_status, scene_features, actions, steps))
    times = torch.linspace(1.0, 0.0, steps + 1, device=ego_status.device)
    projected = action_dit.project_features(scene_features)
    for index in range(steps):
        if refresh is not None and index > 0:
            projected = action_dit.project_features(refresh())
        t = times[index].expand(shape[0]).to(dtype)
        velocity = action_dit(actions, t, ego_status, projected=projected)
        actions = actions + (times[index + 1] - times[index]) * velocity
    plan = normalizer.denormalize(actions)
    return plan if ego_prior is None else plan + ego_prior(ego_status)


def build_ego_prior(enabled: bool, action_dit: nn.Module) -> EgoPrior | None:
    """The planner's ego prior (``ego_prior: true``) at its Action DiT's horizon, or None."""
    return EgoPrior(action_dit.config.horizon, action_dit.config.pose_dim) if enabled else None


def build_kinematic_prior(enabled: bool, action_dit: nn.Module) -> KinematicPrior | None:
    """The plan a ``kinematic_residual: true`` planner's flow is added to, at its Action DiT's horizon, or None."""
    return KinematicPrior(action_dit.config.horizon) if enabled else None


class PlanningPolicy(nn.Module):
    """A trained planner for inference: ``plan(batch) -> (B, H, 3)``.

    Its submodules carry ``ChainedPlanner``'s names (``features``, ``action_dit``, ``normalizer``,
    ``feature_normalizer``, ``ego_prior``), so a planner checkpoint's state dict loads into it as it is.
    """

    def __init__(
        self,
        features: nn.Module,
        action_dit: ActionDiT | OfficialActionExpert,
        normalizer: TrajectoryNormalizer | OfficialTrajectoryNormalizer,
        feature_normalizer: FeatureNormalizer | None = None,
        representation: str = "video",
        action_steps: int = 5,
        action_noise_scale: float = 1.0,
        ego_prior: EgoPrior | KinematicPrior | None = None,
    ) -> None:
        super().__init__()
        self.features, self.action_dit, self.normalizer = features, action_dit, normalizer
        self.feature_normalizer, self.ego_prior = feature_normalizer, ego_prior
        self.representation, self.action_steps, self.action_noise_scale = representation, action_steps, action_noise_scale

    @property
    def device(self) -> torch.device:
        return next(self.action_dit.parameters()).device

    @torch.no_grad()
    def plan(self, batch: Mapping[str, Any], generator: torch.Generator | None = None) -> torch.Tensor:
        """Trajectories ``(B, H, 3)`` for a planning batch (``history``, ``prompt``, ``ego_status``;
        ``key`` draws the noise per sample, as ``drivelaw test`` does; else ``generator``)."""
        keys = list(batch["key"]) if generator is None and "key" in batch else None
        features = source_features(self.features, self.representation, batch, generator, noise_keys=keys)
        if self.feature_normalizer is not None:
            features = self.feature_normalizer.normalize(features)
        return euler_plan(
            self.action_dit, self.normalizer, features, batch["ego_status"], self.action_steps, self.action_noise_scale,
            keys=keys, generator=generator, ego_prior=self.ego_prior,
        )


def load_planning_policy(
    path: str | os.PathLike, device: str | torch.device = "cpu", vae: str | None = None, pretrained: str | os.PathLike | None = None
) -> PlanningPolicy:
    """A ``ChainedPlanner`` checkpoint (file or FSDP2 folder) as a :class:`PlanningPolicy` in eval mode.

    Read with ``weights_only=True`` (a checkpoint cannot run code). A planner trained with an EMA
    plans with its averaged weights, as its evaluation did. The frozen VAE and T5 are rebuilt
    as training built them: from ``pretrained`` / the preset's seed, and the VAE from ``vae`` when
    given, else from the folder the checkpoint names (``vae:`` a folder, or the ``vae: synthetic``
    cache folder it recorded); the VAE's fingerprint must match the one recorded at training.
    ``pretrained``: the pretrained LTX-Video folder in place of the one the checkpoint names (its
    path on the machine that wrote it, e.g. ``drivelaw import-official``'s DriveLaW-Video).
    """
    from drivelaw.checkpoint_files import read_checkpoint

    checkpoint = read_checkpoint(path)
    hp = dict(checkpoint.get("hyper_parameters") or {})
    if pretrained is not None:
        hp["pretrained"] = os.fspath(pretrained)
    elif hp.get("pretrained") and not os.path.isdir(os.path.expanduser(hp["pretrained"])):
        raise FileNotFoundError(
            f"{os.fspath(path)!r} names pretrained={hp['pretrained']!r}, which is not a folder on this machine: pass that "
            "folder's copy here as pretrained (DriveLawAgent(pretrained=...), drivelaw navsim plan --pretrained)"
        )
    state = checkpoint.get("state_dict", {})
    if not {"action_dit.final_layer.proj.weight", "action_dit.action_proj_out.weight"} & state.keys() or "representation" not in hp:
        raise ValueError(f"{os.fspath(path)!r} is not a drivelaw planner checkpoint (no Action DiT weights or planner hyperparameters)")
    record = checkpoint.get("drivelaw") or {}
    vae_folder = vae or _recorded_vae_folder(hp, record, path)
    source, _ = build_feature_source(hp, vae_folder)
    action_preset = hp.get("action_preset") or ("tiny" if hp["preset"] == "tiny" else "paper")
    action_dit, normalizer = build_action_model(hp.get("action_arch", "paper"), action_preset, source.feature_dims)
    feature_normalizer = FeatureNormalizer(len(source.feature_dims)) if hp.get("feature_norm") else None
    ego_prior = build_ego_prior(bool(hp.get("ego_prior")), action_dit)
    if ego_prior is None:
        ego_prior = build_kinematic_prior(bool(hp.get("kinematic_residual")), action_dit)
    policy = PlanningPolicy(
        source, action_dit, normalizer, feature_normalizer, hp["representation"], hp["action_steps"], hp["action_noise_scale"],
        ego_prior,
    )
    frozen = FROZEN_PARTS if hp["representation"] == "video" else ()
    incompatible = policy.load_state_dict(averaged_planning_state(checkpoint["state_dict"]), strict=False)
    missing = [key for key in incompatible.missing_keys if not key.startswith(frozen)]
    if missing or incompatible.unexpected_keys:
        raise ValueError(
            f"{os.fspath(path)!r} does not fit the planner its hyperparameters describe: missing {missing[:5]}, "
            f"unexpected {incompatible.unexpected_keys[:5]}"
        )
    if not bool(normalizer.fitted):
        raise ValueError(f"{os.fspath(path)!r} holds an untrained planner (trajectory statistics not fitted)")
    if hp["representation"] == "video":
        check_rebuilt_parts(source, record, path)
    return policy.to(device).eval()


def check_rebuilt_parts(source: nn.Module, record: Mapping[str, Any], path: str | os.PathLike) -> None:
    """Refuse a rebuilt VAE encoder that is not the one the planner was trained with; warn for a T5
    whose fingerprint differs. Random preset weights are seeded, but their draws differ between
    torch / diffusers / transformers versions, so only weights from folders (``pretrained``, ``vae``)
    rebuild the same in another environment. The T5's fingerprint also covers its config and
    tokenizer vocabulary, which transformers writes differently across versions (4.46 against 5.x),
    so a mismatch there warns instead of refusing."""
    import warnings

    from drivelaw.models.fingerprint import encoder_fingerprint, model_fingerprint

    recorded = record.get("vae_encoder_fingerprint")
    if recorded and encoder_fingerprint(source.vae) != recorded:
        raise ValueError(
            f"the VAE encoder rebuilt for {os.fspath(path)!r} is not the one it was trained with (fingerprint "
            f"{encoder_fingerprint(source.vae)}, trained with {recorded}): pass the training run's VAE folder as vae"
        )
    recorded = record.get("text_fingerprint")
    if recorded and model_fingerprint(source.text) != recorded:
        warnings.warn(
            f"the T5 encoder rebuilt for {os.fspath(path)!r} has another fingerprint than at training ({model_fingerprint(source.text)}, "
            f"trained with {recorded}): the same `pretrained` folder under another transformers version, or random tiny weights "
            "drawn by another torch; plans may differ from those of the training environment",
            stacklevel=2,
        )


def _recorded_vae_folder(hp: Mapping[str, Any], record: Mapping[str, Any], path: str | os.PathLike) -> str | None:
    if hp["representation"] != "video" or hp.get("vae") in (None, "none"):
        return None
    if hp["vae"] != "synthetic":
        return hp["vae"]
    folder = record.get("vae_folder")
    if folder and os.path.isdir(folder):
        return folder
    raise FileNotFoundError(
        f"{os.fspath(path)!r} was trained with vae: synthetic, whose cached folder ({folder!r}) is not on this machine; "
        "pass that VAE folder (<cache>/vae/<preset>-<digest>/ of the training machine) as vae"
    )


@torch.no_grad()
def official_sample_policy(
    policy: PlanningPolicy, batch: Mapping[str, Any], seed: int = 42, noise_seed: int = 42, clip: float | None = 1.0
) -> torch.Tensor:
    """The official NAVSIM inference's own random draws, for exact reproduction of its plans: normalized
    actions ``(B, H, 3)`` (clamped to ``[-clip, clip]``; ``clip=None``: raw).

    The official pipeline (``LTXConditionPipeline.infer`` as its agent calls it) encodes the prompt as
    :func:`official_prompt_embeds` does, encodes frames with the VAE's tiling on
    (:func:`official_vae_tiling`), and draws, from one generator
    seeded ``seed``, first the noise of all ``T + F`` latent frames, then each history frame's VAE posterior
    sample (frames encoded one at a time); the history latents replace the first ``T`` frames. The action
    noise comes from a second generator seeded ``noise_seed``. Then one Video DiT pass (history at
    timestep 0, future at 1000) and :func:`~drivelaw.models.official_action.official_sample`.
    ``tests/test_official_action.py`` checks it against the official pipeline's output.
    """
    source, expert = policy.features, policy.action_dit
    if not isinstance(expert, OfficialActionExpert):
        raise ValueError("official_sample_policy needs action_arch: official")
    history = batch["history"]  # (B, 3, T, H, W) in [-1, 1]
    batch_size, _, past, height, width = history.shape
    device = history.device
    generator = torch.Generator(device).manual_seed(seed)
    latent_shape = (batch_size, source.vae.latent_channels, past + source.future_frames,
                    height // source.vae.spatial_compression, width // source.vae.spatial_compression)  # fmt: skip
    noise = torch.randn(latent_shape, generator=generator, device=device, dtype=torch.float32)
    with official_vae_tiling(source.vae):  # the official agent encodes with diffusers' VAE tiling on
        history_latents = source.encode_history(history, generator=generator)  # posterior samples, after the noise
    latents = torch.cat([history_latents, noise[:, :, past:]], dim=2)
    prompts = [source.constant_prompt] * batch_size if source.constant_prompt is not None else list(batch["prompt"])
    prompt_embeds, prompt_mask = official_prompt_embeds(source.text, prompts)
    features = source.features_from_latents(latents, past, prompt_embeds, prompt_mask)
    shape = (batch_size, expert.config.horizon, expert.config.pose_dim)
    action_noise = torch.randn(shape, generator=torch.Generator(device).manual_seed(noise_seed), device=device)
    return official_sample(expert, batch["ego_status"], features, action_noise, policy.action_steps, clip)


def official_prompt_embeds(text: nn.Module, prompts: list[str], max_length: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """Prompt embeddings ``(B, max_length, D)`` and mask as the official pipeline makes them: padded to 256
    tokens and T5 run **with** the attention mask (drivelaw's own encoding follows diffusers' LTX pipeline:
    128 tokens, no mask; the real tokens' states differ between the two)."""
    return text.encode(prompts, max_tokens=max_length, mask_in_encoder=True)


def official_vae_tiling(vae: VideoVAE):
    """diffusers' VAE tiling (its default tiles) on inside the block, as the official agent sets it
    (``pipe.vae.enable_tiling()``); the VAE's own setting afterwards (:meth:`VideoVAE.tiled`). Frames up
    to the tile size (512 pixels) encode the same either way; at 1344 x 768 the latents differ."""
    return vae.tiled()
