"""A planner checked against the shards it reads: the provenance of its feature source, and its
refusal of feature or planning-latent shards that another model or other settings made.

The shard side (what a record holds, :data:`~drivelaw.data.features.PLANNER_FIELDS`, reading the
first sample's record) lives in :mod:`drivelaw.data`; the model side (fingerprints of this
planner's frozen parts) here, so that the data package never imports the models.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import TYPE_CHECKING

from drivelaw.data.features import FEATURE_SCHEMA, PLANNER_FIELDS
from drivelaw.errors import ConfigError
from drivelaw.models.fingerprint import fingerprint_config, model_fingerprint

if TYPE_CHECKING:
    from drivelaw.lit.planner import ChainedPlanner


def feature_source_provenance(planner: ChainedPlanner) -> dict:
    """The :data:`PLANNER_FIELDS` of a ``ChainedPlanner``'s feature source, as they stand now."""
    hp, source = planner.hparams, planner.features
    if hp.representation != "video":  # no video fields: every other one None
        return {**dict.fromkeys(PLANNER_FIELDS), "representation": hp.representation, "dit": model_fingerprint(source)}
    dit = source.dit
    dit_config = {**fingerprint_config(dit.transformer), "spatial_compression": dit.spatial_compression,
                  "temporal_compression": dit.temporal_compression}  # fmt: skip
    return {
        "representation": "video",
        "dit": model_fingerprint(dit, dit_config),
        "vae": model_fingerprint(source.vae),
        "text_encoder": model_fingerprint(source.text),
        "denoise_step": int(source.denoise_step),
        "sampling_steps": int(hp.sampling_steps),
        "blocks": [int(b) for b in source.blocks],
        "pool": int(source.pool),
        "future_latent_frames": int(source.future_frames),
        "history_rate_hz": float(source.history_rate_hz),
        # The schedule the denoise step sits on (video generation's own): its config and shift rule.
        "sampling_shift": None if source.sampling_shift is None else float(source.sampling_shift),
        "schedule": asdict(source.sampler.schedule),
        "feature_tokens": source.tokens,
        "constant_prompt": source.constant_prompt,  # None (the batch's prompts) in caches written before it existed
    }


def check_feature_provenance(provenance: dict | None, planner: ChainedPlanner) -> None:
    """Refuse feature shards (``provenance`` = their ``json["features"]``) of another feature source."""
    if not provenance:
        return
    if provenance.get("schema") != FEATURE_SCHEMA:
        raise ConfigError(
            f"the data module's shards are {provenance.get('schema')!r}; ChainedPlanner reads {FEATURE_SCHEMA} "
            "feature shards (drivelaw.data.FeatureDataModule) or clip shards (PlanningDataModule)"
        )
    if planner.hparams.video_mode != "frozen":
        raise ConfigError(
            f"video_mode={planner.hparams.video_mode!r} trains the Video DiT, which feature shards cannot: add "
            "--config configs/ablations/video_mode_frozen.yaml (model.init_args.video_mode: frozen)"
        )
    mine = feature_source_provenance(planner)
    differ = [name for name in PLANNER_FIELDS if provenance.get(name) != mine[name]]
    if not differ:
        return
    wrong = "; ".join(f"{name} differs (shards: {provenance.get(name)}, this planner: {mine[name]})" for name in differ)
    settings = [
        f"--model.init_args.{PLANNER_FIELDS[name]}={'null' if provenance.get(name) is None else provenance[name]}".replace(" ", "")
        for name in differ
        if PLANNER_FIELDS[name] is not None
    ]
    fix = "rerun `drivelaw cache-features` with this model's config"
    if any(PLANNER_FIELDS[name] is None for name in differ):
        fix += " (a fingerprint differs: the cache was made with other weights or another model config)"
    if settings:
        fix += f", or train with the cache's settings: {' '.join(settings)}"
    raise ConfigError(f"the feature shards were made by another feature source than this planner's: {wrong}. Fix: {fix}")


def check_planning_latent_provenance(record: dict, planner: ChainedPlanner) -> None:
    """Refuse planning-latent shards that a ``ChainedPlanner`` would misread, saying which field and the fix."""
    hp = planner.hparams
    if hp.representation != "video":
        raise ConfigError(f"planning-latent shards feed the Video DiT; representation={hp.representation!r} reads clip shards")
    source = planner.features
    mine = {"vae": model_fingerprint(source.vae), "text_encoder": model_fingerprint(source.text),
            "history_rate_hz": float(hp.history_rate_hz)}  # fmt: skip
    differ = [name for name in mine if record.get(name) != mine[name]]
    if differ:
        wrong = "; ".join(f"{name} differs (shards: {record.get(name)}, this planner: {mine[name]})" for name in differ)
        raise ConfigError(
            f"the planning-latent shards were made by another model: {wrong}. Fix: rerun `drivelaw preprocess` "
            "with this run's config (model preset / pretrained folder)"
        )
    if hp.video_mode != "frozen" and not record.get("future_frames"):
        raise ConfigError(
            f"video_mode={hp.video_mode!r} trains the Video DiT on future frames, and these shards have no "
            "future_latent.npy: rerun `drivelaw preprocess` with --data.init_args.with_future_frames=true "
            "(or use video_mode: frozen)"
        )
