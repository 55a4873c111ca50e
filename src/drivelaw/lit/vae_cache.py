"""A trained VAE for the embedded default: ``vae: synthetic`` trains one on synthetic clips on
first use and caches it, the way ``source: synthetic`` caches shards.

A random frozen VAE makes every generated frame static, whatever the Video DiT learns, so the
tiny overlay points ``model.init_args.vae`` here. :func:`synthetic_vae_folder` runs stage 0
(:class:`~drivelaw.lit.vae.VideoAutoencoder` on :class:`~drivelaw.data.VideoClipDataModule` with
``source: synthetic``) with :class:`SyntheticVAE`'s recipe, with a progress bar, and saves the
VAE with ``save_pretrained`` into ``<cache>/vae/<preset>-<digest>/`` (a diffusers ``vae/`` folder;
the digest covers the recipe, the preset's VAE config, the synthetic data spec and the world version), plus
``drivelaw_vae.json`` with the recipe and the held-out reconstruction PSNR. The folder is
written under a temporary name and renamed when complete, so an interrupted run leaves nothing
that a later run would trust, and processes that ask at once take turns on a lock file beside it.
"""

from __future__ import annotations

import contextvars
import hashlib
import json
import logging
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

from drivelaw.data.datamodules import SyntheticData
from drivelaw.data.synthetic import WORLD_VERSION, cache_lock, default_cache_dir

log = logging.getLogger(__name__)

SYNTHETIC = "synthetic"
"""The ``vae`` value that asks for this cache."""
RECORD = "drivelaw_vae.json"


@dataclass(frozen=True)
class SyntheticVAE:
    """The stage-0 recipe behind ``vae: synthetic`` (defaults, tiny preset at 16x16x8: about 4.5
    minutes on 2 CPU cores, rendering included; 23.2 dB held-out PSNR, 21.4 dB on the detailed
    pixels).

    Measured while choosing it (tiny preset, 128x64, PSNR on 8 held-out clips): the number of
    distinct scenes is what matters at these budgets (1500 steps on the 32x preset: 160 scenes x
    17 frames: 19.4 dB, 320 x 9: 21.1 dB, 640 x 9: 24.0 dB); a sampled posterior only slowed
    learning, and so did noised decoding from the first step (see VideoAutoencoder). On the 16x
    preset, 640 scenes: 1500 steps at lr 5e-4 reached 25.7 / 22.8 dB in 15 minutes, 500 steps at
    5e-4 23.2 / 21.1 dB, 400 steps at 1e-3 23.2 / 21.4 dB in 3.5 minutes of training (the
    default: the test suite trains it once, and a first run waits for it).

    Neither keeps the objects: on the pixels that show a vehicle, the signal or a stop line
    (``val_object_psnr_db``, :mod:`drivelaw.lit.vae_objects`) the default scores 12.8 dB and the
    1500-step one 14.3 dB, what keeping only each 16 x 16 / 8 x 8 cell's mean colour scores (12.8 /
    14.0 dB; the shards' mp4 codec: 26.2 dB). Weighting the object pixels 21x in the L1 loss
    (an in-memory copy of this recipe, 400 steps) moved them by -0.2 to +0.5 dB
    (``scripts/vae_objects.py``; docs/tiny_chain.md, section 3), and 2048 scenes at 3e-4 reach
    14.6 dB after 3500 steps. ``configs/vae_synthetic_long.yaml`` runs this recipe through the CLI
    for 20000 steps (a GPU run).
    """

    steps: int = 400
    batch_size: int = 4
    num_frames: int = 9
    """Frames per training clip (1 + 8: one causal first frame and one 8-frame latent group)."""
    width: int = 128
    height: int = 64
    lr: float = 1e-3
    """Learning rate after a linear warm-up over ``warmup_steps``; constant, then a tenth for the
    last ``cooldown_steps`` (a cosine decay over the whole run was no better: 19.1 against 19.4 dB
    at 160 scenes, 1500 steps)."""
    warmup_steps: int = 50
    cooldown_steps: int = 100
    dwt_weight: float = 0.1
    detail_weight: float = 4.0
    """Extra L1 weight of detailed pixels (``VideoAutoencoder.detail_weight``). With plain L1 (0)
    the same run ended at 19.3 dB, 16.5 dB on detailed pixels (the 23.3 dB of an earlier run of
    it shows how much a plain-L1 run varies); with 4: 24.2 / 21.9 dB. Both still decode every
    frame as a straight road whatever the curve, and lose most cars and lamps at this budget."""
    sample_posterior: bool = False
    """Decode the posterior mean in training: at this scale a sampled posterior only slows learning."""
    decode_noise_start_step: int = 300
    """Noised decoding (hybrid decoding's training) in the last steps only; see VideoAutoencoder."""
    max_decode_timestep: float = 0.1
    data: SyntheticData = field(
        default_factory=lambda: SyntheticData(
            train_scenes=640, val_scenes=8, frames=9, width=128, height=64, seed=7, scenes_per_shard=16, workers=2
        )
    )
    """Synthetic clips the VAE learns from (their own world seed: the DiT's data is not reused)."""
    val_batches: int = 2
    seed: int = 0

    def digest(self, preset: str) -> str:
        from drivelaw.models.presets import video_preset

        # The world version too: a VAE trained on an older synthetic world is never reused.
        payload = json.dumps(
            {"recipe": asdict(self), "preset": preset, "vae": video_preset(preset).vae, "world_version": WORLD_VERSION},
            sort_keys=True, default=str,
        )
        return hashlib.sha256(payload.encode()).hexdigest()[:12]

    def lr_factor(self, step: int) -> float:
        """Multiplier of ``lr`` at ``step``: linear warm-up, 1, then 0.1 for the last steps."""
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        return 0.1 if step >= self.steps - self.cooldown_steps else 1.0


def synthetic_vae_folder(preset: str = "tiny", recipe: SyntheticVAE | None = None, cache_dir: str | os.PathLike | None = None) -> Path:
    """The cached VAE folder for ``preset`` trained with ``recipe``; trains it first if missing."""
    recipe = recipe or SyntheticVAE()
    root = Path(cache_dir or default_cache_dir()) / "vae"
    folder = root / f"{preset}-{recipe.digest(preset)}"
    if (folder / RECORD).is_file():
        return folder
    with cache_lock(folder):  # one process trains; the others wait and then load its folder
        if (folder / RECORD).is_file():
            return folder
        return _train_into(folder, preset, recipe)


def _train_into(folder: Path, preset: str, recipe: SyntheticVAE) -> Path:
    """Train under a temporary name, then rename to ``folder`` (the caller holds its lock)."""
    log.warning(
        "vae: synthetic: training the %s VAE once on synthetic clips (%d steps, a few minutes on a CPU); "
        "it is cached in %s", preset, recipe.steps, folder,
    )
    partial = folder.with_name(f"{folder.name}.tmp-{os.getpid()}")
    # A fresh context: this often runs inside LightningCLI's instantiation of another module, whose
    # given-hyper-parameters context would otherwise become the VideoAutoencoder's hparams.
    record = contextvars.Context().run(train_synthetic_vae, preset, recipe, partial)
    shutil.rmtree(folder, ignore_errors=True)  # a folder without its record is incomplete
    partial.rename(folder)
    log.warning(
        "vae: synthetic: held-out reconstruction PSNR %.1f dB, %.1f dB on the object pixels; saved to %s",
        record["val_psnr_db"], record["val_object_psnr_db"]["objects"] or float("nan"), folder,
    )
    return folder


def train_synthetic_vae(preset: str, recipe: SyntheticVAE, out: Path) -> dict:
    """Run stage 0 with ``recipe`` and save the VAE and its record into ``out``; returns the record."""
    import lightning as L
    import torch

    from drivelaw.callbacks.progress import step_progress_bar
    from drivelaw.data.datamodules import VideoClipDataModule
    from drivelaw.data.synth.render import OBJECT_CLASSES
    from drivelaw.lit.vae import VideoAutoencoder
    from drivelaw.lit.vae_objects import object_reconstruction
    from drivelaw.models.vae import VideoVAE

    data = VideoClipDataModule(
        num_frames=recipe.num_frames, width=recipe.width, height=recipe.height, history_frames=1,
        source="synthetic", synthetic=recipe.data, batch_size=recipe.batch_size, num_workers=1, seed=recipe.seed,
    )
    model = VideoAutoencoder(
        preset=preset,
        optimizer=lambda params: torch.optim.AdamW(params, lr=recipe.lr, weight_decay=0.0),
        lr_scheduler=lambda optimizer: torch.optim.lr_scheduler.LambdaLR(optimizer, recipe.lr_factor),
        dwt_weight=recipe.dwt_weight,
        detail_weight=recipe.detail_weight,
        sample_posterior=recipe.sample_posterior,
        decode_noise_start_step=recipe.decode_noise_start_step,
        max_decode_timestep=recipe.max_decode_timestep,
        seed=recipe.seed,
    )
    common = dict(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False, enable_model_summary=False, default_root_dir=str(out))
    trainer = L.Trainer(max_steps=recipe.steps, limit_val_batches=0, callbacks=[step_progress_bar()], **common)
    with torch.random.fork_rng():
        torch.manual_seed(recipe.seed)
        trainer.fit(model, datamodule=data)
    metrics = L.Trainer(limit_val_batches=recipe.val_batches, enable_progress_bar=False, **common).validate(
        model, datamodule=data, verbose=False
    )[0]
    out.mkdir(parents=True, exist_ok=True)
    model.vae.save_pretrained(out, safe_serialization=True)
    objects = object_reconstruction(VideoVAE(model.vae.eval()), recipe.data)["vae"]
    record = {"recipe": asdict(recipe), "preset": preset, "val_psnr_db": float(metrics["val/psnr"]),
              "val_detail_psnr_db": float(metrics["val/detail_psnr"]), "steps": trainer.global_step,
              # The same held-out clips, on the pixels that show a vehicle, the signal or a stop line.
              "val_object_psnr_db": {name: objects[name] for name in ("objects", *OBJECT_CLASSES)}}
    (out / RECORD).write_text(json.dumps(record, indent=1, default=str))
    return record


def resolve_vae(vae: str | None, preset: str) -> str | None:
    """A ``vae`` value as a folder: ``synthetic`` becomes :func:`synthetic_vae_folder` of ``preset``."""
    if vae == SYNTHETIC:
        return str(synthetic_vae_folder(preset))
    return vae
