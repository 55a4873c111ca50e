"""``drivelaw import-official``: the released DriveLaW weights as a drivelaw planner checkpoint.

The release has two diffusers folders. DriveLaW-Video is an LTX-Video pipeline folder (``vae/``,
``text_encoder/``, ``tokenizer/``, ``transformer/``, ``scheduler/``). DriveLaW-Act holds
``transformer/diffusion_pytorch_model.safetensors`` (or a sharded ``.index.json``): the stock LTX
transformer keys, fine-tuned, plus the action expert's ``action_*`` keys (no prefix). This command
splits that file: the stock keys become the planner's Video DiT (``features.dit.transformer.*``),
the ``action_*`` keys its :class:`~drivelaw.models.official_action.OfficialActionExpert`
(``action_dit.*``). Both sets are checked key for key and shape for shape against the models that
the folders' configs describe (built on the meta device, nothing allocated), so the checkpoint loads
with nothing missing and nothing unexpected. The VAE and T5 are not copied: the checkpoint names the
DriveLaW-Video folder as ``pretrained``, and every consumer (``drivelaw test|predict --ckpt_path``,
``drivelaw navsim plan``, the NAVSIM agent) rebuilds them from it.

The official NAVSIM agent conditions T5 on one constant prompt, written in its source
(:data:`OFFICIAL_PROMPT_SOURCE`), not on a per-sample motion prompt. drivelaw does not ship that text:
``--constant-prompt`` (or ``--constant-prompt-file``) stores it as the planner's ``constant_prompt``;
without it the planner reads the batch's motion prompts, and official sampling warns.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from drivelaw.integrations.navsim import OFFICIAL_PROMPT_SOURCE

LAYOUT = """expected layout:
  DRIVELAW_VIDEO_DIR/                 the DriveLaW-Video diffusers LTX-Video pipeline folder
      vae/  text_encoder/  tokenizer/  transformer/  scheduler/
  DRIVELAW_ACT_DIR/
      transformer/config.json
      transformer/diffusion_pytorch_model.safetensors   (or .safetensors.index.json and its shards):
          the stock LTX transformer keys plus the action expert's action_* keys (721 at the released sizes)
  or DRIVELAW_ACT_DIR = a transformer folder itself (the weights, config.json or not), e.g. the official
      trainer's step_<N>_ema/: its EMA copy
  or DRIVELAW_ACT_DIR = that .safetensors file itself
  (the Act folder's config.json is not read: the Video DiT's layout comes from --video's transformer/config.json)"""

ACTION_PREFIX = "action_"
WEIGHT_FILES = ("diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.safetensors.index.json")
NAVSIM_FRAMES = {"width": 1344, "height": 768, "history_frames": 4, "history_rate_hz": 2.0, "future_poses": 8, "future_rate_hz": 2.0}
"""The official NAVSIM input: 4 front-camera frames at 2 Hz, 1344 x 768; 8 poses at 0.5 s."""

def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drivelaw import-official", description=__doc__.split("\n\n")[0], epilog=LAYOUT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--video", required=True, type=Path, help="the DriveLaW-Video folder (diffusers LTX-Video pipeline)")
    parser.add_argument("--act", required=True, type=Path,
                        help="the DriveLaW-Act folder (transformer/ with the action_* keys), a transformer folder, or its .safetensors file")
    parser.add_argument("--out", required=True, type=Path, help="the drivelaw planner checkpoint to write (.ckpt)")
    parser.add_argument("--preset", choices=("paper", "tiny"), default="paper",
                        help="sizes the folders do not state: the action expert's heads, the prompt length (paper: the release, "
                        "whose --video must be the LTX-Video 0.9.5 layout; tiny: small test models of any layout)")
    prompt = parser.add_mutually_exclusive_group()
    prompt.add_argument("--constant-prompt", metavar="TEXT",
                        help="the one prompt the planner conditions T5 on, stored as its constant_prompt: the official agent's, "
                        f"copied from {OFFICIAL_PROMPT_SOURCE} (without it: the batch's motion prompts)")
    prompt.add_argument("--constant-prompt-file", metavar="PATH", type=Path,
                        help="as --constant-prompt, read from a text file (taken as it is, less one final line break)")
    return parser


def _constant_prompt(args: argparse.Namespace) -> str | None:
    if args.constant_prompt_file is None:
        prompt = args.constant_prompt
    else:
        prompt = args.constant_prompt_file.read_text(encoding="utf-8").removesuffix("\n").removesuffix("\r")
    if prompt is not None and not prompt.strip():
        raise ValueError("the constant prompt is empty")
    return prompt


def import_official_main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    try:
        report = import_official(args.video, args.act, args.out, args.preset, _constant_prompt(args))
    except (OSError, ValueError) as error:
        print(f"drivelaw import-official: {error}", file=sys.stderr)
        return 2
    print(
        f"import-official: {report['video_keys']} Video DiT keys and {report['action_keys']} action-expert keys "
        f"({report['action_parameters'] / 1e6:.1f}M parameters; LTX-Video {report['ltx_version']} VAE layout) into {args.out}; "
        "nothing missing, nothing unexpected"
    )
    if report["constant_prompt"] is None:
        print(f"import-official: no --constant-prompt: the planner reads the batch's motion prompts, not the official agent's "
              f"constant one ({OFFICIAL_PROMPT_SOURCE})")
    return 0


def act_weights(act: Path) -> Path:
    """The transformer weights that ``--act`` names: a ``.safetensors`` file as it is; else the folder
    holding ``diffusion_pytorch_model.safetensors`` (or its index), ``act`` itself or ``act/transformer``."""
    if act.is_file():
        if act.suffix != ".safetensors":
            raise ValueError(f"{act} is not a .safetensors file\n{LAYOUT}")
        return act
    for folder in (act, act / "transformer"):
        if any((folder / name).is_file() for name in WEIGHT_FILES):
            return folder
    raise FileNotFoundError(f"neither {act} nor {act / 'transformer'} holds {' or '.join(WEIGHT_FILES)}: --act is not a DriveLaW-Act folder\n{LAYOUT}")


def read_transformer_file(folder: Path) -> dict[str, torch.Tensor]:
    """Every tensor of ``folder``'s ``diffusion_pytorch_model.safetensors`` (or its sharded index);
    ``folder`` may also be one ``.safetensors`` file."""
    from safetensors.torch import load_file

    if folder.is_file():
        return load_file(folder)
    single, index = folder / "diffusion_pytorch_model.safetensors", folder / "diffusion_pytorch_model.safetensors.index.json"
    if single.is_file():
        return load_file(single)
    if index.is_file():
        shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        state: dict[str, torch.Tensor] = {}
        for shard in shards:
            state.update(load_file(folder / shard))
        return state
    raise FileNotFoundError(f"{folder} holds no diffusion_pytorch_model.safetensors (nor its .index.json)\n{LAYOUT}")


def _compare(what: str, expected: dict[str, torch.Size], found: dict[str, torch.Tensor], fix: str) -> None:
    missing = sorted(expected.keys() - found.keys())
    unexpected = sorted(found.keys() - expected.keys())
    reshaped = sorted(k for k in expected.keys() & found.keys() if tuple(expected[k]) != tuple(found[k].shape))
    if missing or unexpected or reshaped:
        detail = "; ".join(
            f"{label} {len(keys)} (e.g. {keys[:3]})" for label, keys in (("missing", missing), ("unexpected", unexpected), ("other shape", reshaped)) if keys
        )
        raise ValueError(f"{what}: {detail}. {fix}")


def import_official(video: Path, act: Path, out: Path, preset: str = "paper", constant_prompt: str | None = None) -> dict:
    """Write the planner checkpoint ``out`` from the released folders; returns the key counts.

    ``constant_prompt``: the planner's one prompt for every sample (the official agent's; null: the
    batch's motion prompts)."""
    from dataclasses import replace

    from diffusers import LTXVideoTransformer3DModel

    from drivelaw.models.build import check_pretrained_folder
    from drivelaw.models.official_action import OFFICIAL_ACTION_PRESETS, OfficialActionExpert
    from drivelaw.models.presets import ltx_version

    check_pretrained_folder(video, option="--video")
    vae_config = json.loads((video / "vae" / "config.json").read_text()) if (video / "vae" / "config.json").is_file() else {}
    version = ltx_version(vae_config)
    if preset == "paper" and version != "0.9.5":
        raise ValueError(
            f"{video / 'vae'} is the LTX-Video {version} VAE layout; DriveLaW-Video fine-tunes LTX-Video 0.9.5 "
            "(five encoder widths, typed downsamplings): pass the DriveLaW-Video folder as --video"
        )
    # A DriveLaW-Act pipeline folder holds transformer/; a transformer folder itself (the official trainer's
    # step_<N>/ and step_<N>_ema/ checkpoints, the EMA copy) or its weights file is taken as it is.
    weights = act_weights(act)
    state = read_transformer_file(weights)
    action = {k: v for k, v in state.items() if k.startswith(ACTION_PREFIX)}
    stock = {k: v for k, v in state.items() if not k.startswith(ACTION_PREFIX)}
    if not action:
        raise ValueError(f"{weights} has no action_* keys: that is a plain LTX-Video transformer, not DriveLaW-Act\n{LAYOUT}")

    # The Video DiT the planner builds from --video, and the one the Act file's stock keys describe, must agree.
    config = LTXVideoTransformer3DModel.load_config(video / "transformer")
    with torch.device("meta"):
        dit = LTXVideoTransformer3DModel.from_config(config)
    expected = {k: v.shape for k, v in dit.state_dict().items()}
    _compare(f"the stock keys of {weights}", expected, stock,
             "The DriveLaW-Act transformer and the DriveLaW-Video transformer config differ (another LTX-Video version or size)")
    width = config["num_attention_heads"] * config["attention_head_dim"]
    expert_config = replace(OFFICIAL_ACTION_PRESETS[preset], depth=config["num_layers"], video_width=width)
    with torch.device("meta"):
        expert = OfficialActionExpert(expert_config)
    _compare(f"the action_* keys of {weights}", {k: v.shape for k, v in expert.state_dict().items()}, action,
             f"They do not fit the official action expert of preset {preset!r} ({expert_config.heads} heads x {expert_config.head_dim})")

    from drivelaw.lit.planner import ChainedPlanner

    hyper_parameters = _defaults(ChainedPlanner) | {
        "representation": "video", "video_mode": "frozen", "preset": "paper-0.9.5" if preset == "paper" else preset,
        "pretrained": str(video.resolve()),
        "vae": None, "video_checkpoint": None, "denoise_step": 1, "feature_blocks": None, "feature_tokens": "all",
        # RoPE: the official pass places latent frame f at f / 20 (its video_coords, no fps scaling), which is
        # the stock rope's f * (8 / fps) / 20 at fps = 8 x history_rate_hz = 8 (tests/test_official_action.py checks it).
        "future_latent_frames": 2, "history_rate_hz": 1.0, "feature_norm": False, "action_arch": "official",
        "action_preset": preset, "action_steps": 10, "action_noise_scale": 1.0, "reliance_checks": True,
        # The official agent's video schedule (pipe.infer(num_inference_steps=10), linear-quadratic levels on
        # 0.9.5's unshifted scheduler); the features are read at its first level, 1, either way.
        "sampling_schedule": "linear_quadratic", "sampling_steps": 10, "sampling_shift": None,
        "constant_prompt": constant_prompt,
    }
    state_dict = {f"features.dit.transformer.{k}": v.float() for k, v in stock.items()}
    state_dict |= {f"action_dit.{k}": v.float() for k, v in action.items()}
    import lightning

    checkpoint = {
        "state_dict": state_dict, "hyper_parameters": hyper_parameters, "datamodule_hyper_parameters": dict(NAVSIM_FRAMES),
        "pytorch-lightning_version": lightning.__version__, "epoch": 0, "global_step": 0,
        "drivelaw": {"imported_from": {"video": str(video.resolve()), "act": str(act.resolve())}},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.partial")
    torch.save(checkpoint, partial)
    partial.replace(out)
    return {"video_keys": len(stock), "action_keys": len(action), "action_parameters": sum(v.numel() for v in action.values()),
            "ltx_version": version, "constant_prompt": constant_prompt}


def _defaults(module_class) -> dict:
    """The plain default values of ``module_class.__init__`` (what ``save_hyperparameters`` records)."""
    import inspect

    skip = {"self", "optimizer", "lr_scheduler"}
    return {
        name: p.default for name, p in inspect.signature(module_class.__init__).parameters.items()
        if name not in skip and p.default is not inspect.Parameter.empty
    }
