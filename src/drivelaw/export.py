"""``drivelaw export --ckpt CKPT --out DIR``: a trained video model as a diffusers folder.

Writes ``DIR/transformer`` (the Video DiT; its EMA weights when the run kept an EMA, unless
``--weights raw``) and ``DIR/vae`` with ``save_pretrained`` (safetensors), which diffusers' own
``LTXVideoTransformer3DModel`` / ``AutoencoderKLLTXVideo`` load back unchanged; ``--full`` also
writes ``text_encoder/`` and ``tokenizer/`` so that ``DIR`` can serve as a ``pretrained`` folder.
The checkpoint is read with ``weights_only=True``.
"""

from __future__ import annotations

import argparse
import inspect
import json
import sys
from pathlib import Path

import torch


def load_video_model(checkpoint_path: str | Path):
    """Rebuild the ``VideoWorldModel`` of a drivelaw checkpoint (frozen parts from its preset/pretrained)."""
    from drivelaw.lit.video import FROZEN_PREFIXES, VideoWorldModel

    path = Path(checkpoint_path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    hparams = dict(checkpoint.get("hyper_parameters", {}))
    if "history_frames" not in hparams or "preset" not in hparams:
        raise ValueError(f"{str(path)!r} is not a drivelaw video-model checkpoint (no VideoWorldModel hyper-parameters)")
    accepted = inspect.signature(VideoWorldModel.__init__).parameters
    hparams = {k: v for k, v in hparams.items() if k in accepted}  # LightningCLI adds e.g. _class_path
    hparams["init_checkpoint"] = None  # the weights come from this checkpoint
    model = VideoWorldModel(**hparams)
    missing, unexpected = model.load_state_dict(checkpoint["state_dict"], strict=False)
    missing = [k for k in missing if not k.startswith(FROZEN_PREFIXES)]
    if missing or unexpected:
        raise ValueError(f"checkpoint does not fit its own model: missing {missing[:3]}, unexpected {unexpected[:3]}")
    return model.eval()


def export_video_model(checkpoint_path: str | Path, out_dir: str | Path, weights: str = "auto", full: bool = False) -> dict:
    model = load_video_model(checkpoint_path)
    out = Path(out_dir)
    use_ema = model.ema is not None and weights in ("auto", "ema")
    if weights == "ema" and model.ema is None:
        raise ValueError("--weights ema: this run kept no EMA (ema_decay was null)")
    dit = model.ema.module if use_ema else model.dit
    dit.transformer.save_pretrained(out / "transformer", safe_serialization=True)
    model.vae.vae.save_pretrained(out / "vae", safe_serialization=True)
    if full:
        model.text.encoder.save_pretrained(out / "text_encoder", safe_serialization=True)
        model.text.tokenizer.save_pretrained(out / "tokenizer")
    record = {
        "checkpoint": str(checkpoint_path),
        "weights": "ema" if use_ema else "raw",
        "parts": ["transformer", "vae"] + (["text_encoder", "tokenizer"] if full else []),
        "hyper_parameters": {k: v for k, v in model.hparams.items()},
    }
    (out / "drivelaw_export.json").write_text(json.dumps(record, indent=1, default=str))
    return record


def export_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="drivelaw export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True, help="a drivelaw video-model checkpoint (.ckpt)")
    parser.add_argument("--out", required=True, help="output folder (diffusers layout)")
    parser.add_argument("--weights", choices=("auto", "ema", "raw"), default="auto", help="auto: EMA if the run kept one")
    parser.add_argument("--full", action="store_true", help="also write text_encoder/ and tokenizer/")
    args = parser.parse_args(argv)
    try:
        record = export_video_model(args.ckpt, args.out, args.weights, args.full)
    except (FileNotFoundError, ValueError) as error:
        print(f"drivelaw export: {error}", file=sys.stderr)
        return 2
    print(f"exported {', '.join(record['parts'])} ({record['weights']} weights) to {args.out}")
    return 0
