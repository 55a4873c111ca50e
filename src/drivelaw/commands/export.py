"""``drivelaw export --ckpt CKPT --out DIR``: a trained model as diffusers folders.

A video-model checkpoint (stages 1-2) becomes a complete diffusers ``LTXPipeline`` folder:
``model_index.json``, ``scheduler/`` (the schedule the run sampled with), ``transformer/`` (the
Video DiT; its EMA weights when the run kept an EMA, unless ``--weights raw``), ``vae/``,
``text_encoder/`` and ``tokenizer/``, all written by ``save_pretrained`` (safetensors). So
``LTXPipeline.from_pretrained(DIR)`` loads and runs it, and ``DIR`` works as a ``pretrained``
folder of any drivelaw stage. A stage-0 checkpoint (``VideoAutoencoder``) becomes ``DIR/vae``,
which any stage takes as ``model.init_args.vae``. Checkpoints are read with ``weights_only=True``.
"""

from __future__ import annotations

import argparse
import inspect
import json
import sys
from pathlib import Path

from drivelaw.checkpoint_files import read_checkpoint


def rebuild(module_class, checkpoint: dict, path: str | Path, **overrides):
    """``module_class(**hyper_parameters)`` of ``checkpoint`` with its state dict loaded (frozen parts rebuilt)."""
    accepted = inspect.signature(module_class.__init__).parameters
    hparams = {k: v for k, v in checkpoint.get("hyper_parameters", {}).items() if k in accepted}  # LightningCLI adds e.g. _class_path
    model = module_class(**{**hparams, **overrides})
    missing, unexpected = model.load_state_dict(checkpoint["state_dict"], strict=False)  # frozen parts are never missing
    if missing or unexpected:
        raise ValueError(f"{str(path)!r} does not fit its own model: missing {missing[:3]}, unexpected {unexpected[:3]}")
    return model.eval()


def checkpoint_kind(checkpoint: dict) -> str:
    """``video`` (VideoWorldModel), ``vae`` (VideoAutoencoder) or ``planner`` (ChainedPlanner), from its hyper-parameters."""
    hparams = checkpoint.get("hyper_parameters", {})
    if "history_frames" in hparams and "init_checkpoint" in hparams:
        return "video"
    if "kl_weight" in hparams:
        return "vae"
    if "video_mode" in hparams:
        return "planner"
    return "unknown"


def load_video_model(checkpoint_path: str | Path):
    """Rebuild the ``VideoWorldModel`` of a drivelaw checkpoint (frozen parts from its preset/pretrained)."""
    from drivelaw.lit.video import VideoWorldModel

    checkpoint = read_checkpoint(checkpoint_path)
    if checkpoint_kind(checkpoint) != "video":
        raise ValueError(f"{str(checkpoint_path)!r} is not a drivelaw video-model checkpoint (no VideoWorldModel hyper-parameters)")
    return rebuild(VideoWorldModel, checkpoint, checkpoint_path, init_checkpoint="none")  # the weights come from this checkpoint


def export_pipeline(model, out: Path, weights: str = "auto") -> dict:
    """Write ``model`` (a ``VideoWorldModel``) as an ``LTXPipeline`` folder."""
    from diffusers import FlowMatchEulerDiscreteScheduler, LTXPipeline

    use_ema = model.ema is not None and weights in ("auto", "ema")
    if weights == "ema" and model.ema is None:
        raise ValueError("--weights ema: this run kept no EMA (ema_decay was null)")
    dit = model.ema.module if use_ema else model.dit
    pipeline = LTXPipeline(
        scheduler=FlowMatchEulerDiscreteScheduler(**model.schedule.to_config()),
        vae=model.vae.vae,
        text_encoder=model.text.encoder,
        tokenizer=model.text.tokenizer,
        transformer=dit.transformer,
    )
    pipeline.save_pretrained(out, safe_serialization=True)
    return {"weights": "ema" if use_ema else "raw", "parts": ["scheduler", "transformer", "vae", "text_encoder", "tokenizer"]}


def export_checkpoint(checkpoint_path: str | Path, out_dir: str | Path, weights: str = "auto") -> dict:
    """Export a video-model checkpoint as a pipeline folder, or a stage-0 checkpoint as ``out/vae``."""
    out = Path(out_dir)
    checkpoint = read_checkpoint(checkpoint_path)
    kind = checkpoint_kind(checkpoint)
    if kind == "video":
        model = load_video_model(checkpoint_path)
        record = export_pipeline(model, out, weights)
    elif kind == "vae":
        from drivelaw.lit.vae import VideoAutoencoder

        model = rebuild(VideoAutoencoder, checkpoint, checkpoint_path)
        model.vae.save_pretrained(out / "vae", safe_serialization=True)
        record = {"weights": "raw", "parts": ["vae"]}
    else:
        raise ValueError(
            f"{str(checkpoint_path)!r} is a {kind} checkpoint; drivelaw export takes a video-model (stage 1-2) "
            "or VAE (stage 0) checkpoint"
        )
    record = {"checkpoint": str(checkpoint_path), "kind": kind, **record, "hyper_parameters": dict(model.hparams)}
    (out / "drivelaw_export.json").write_text(json.dumps(record, indent=1, default=str))
    return record


def export_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="drivelaw export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True, help="a drivelaw video-model (stage 1-2) or VAE (stage 0) checkpoint (.ckpt)")
    parser.add_argument("--out", required=True, help="output folder (diffusers layout)")
    parser.add_argument("--weights", choices=("auto", "ema", "raw"), default="auto", help="auto: EMA if the run kept one")
    args = parser.parse_args(argv)
    try:
        record = export_checkpoint(args.ckpt, args.out, args.weights)
    except (FileNotFoundError, ValueError) as error:
        print(f"drivelaw export: {error}", file=sys.stderr)
        return 2
    print(f"exported {', '.join(record['parts'])} ({record['weights']} weights) to {args.out}")
    return 0
