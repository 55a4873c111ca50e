"""Build the video-side models from a preset (random init) or a local diffusers LTX-Video folder.

A pretrained folder has the diffusers pipeline layout::

    <folder>/vae/           AutoencoderKLLTXVideo   (config.json + safetensors)
    <folder>/transformer/   LTXVideoTransformer3DModel
    <folder>/text_encoder/  T5EncoderModel
    <folder>/tokenizer/     the T5 tokenizer

Nothing is ever downloaded (``local_files_only=True``); a missing piece is named in the error.
A separate ``vae`` folder (one diffusers ``vae/`` folder: ``config.json`` + weights, such as a
stage-0 export) replaces the VAE of the preset or of the pretrained folder.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from drivelaw.models.presets import VideoModelPreset, video_preset
from drivelaw.models.text import PromptEncoder, prompt_tokenizer
from drivelaw.models.vae import VideoVAE
from drivelaw.models.video_dit import VideoDiT

PRETRAINED_PARTS = ("vae", "transformer", "text_encoder", "tokenizer")


FROZEN_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def frozen_torch_dtype(name: str) -> torch.dtype:
    """The ``frozen_dtype`` setting as a torch dtype; another name is refused, naming the choices."""
    if name not in FROZEN_DTYPES:
        raise ValueError(f"frozen_dtype={name!r}; choose one of {sorted(FROZEN_DTYPES)}")
    return FROZEN_DTYPES[name]


@dataclass
class VideoModels:
    vae: VideoVAE
    dit: VideoDiT
    text: PromptEncoder


def check_pretrained_folder(folder: str | Path, parts: tuple[str, ...] = PRETRAINED_PARTS, option: str | None = None) -> Path:
    """``folder`` as a path, or a ``FileNotFoundError`` naming ``option`` (the setting the user
    gives it by: ``--video`` for ``import-official``; default the model's ``pretrained``)."""
    path = Path(folder).expanduser()
    if not path.is_dir():
        null = ", or set it to null for random init" if option is None else ""
        raise FileNotFoundError(
            f"pretrained folder {str(path)!r} does not exist; point `{option or 'pretrained'}` at a local diffusers LTX-Video "
            f"folder with {', '.join(p + '/' for p in parts)} (nothing is downloaded){null}"
        )
    missing = [part for part in parts if not (path / part).is_dir()]
    if missing:
        raise FileNotFoundError(
            f"pretrained folder {str(path)!r} lacks {', '.join(m + '/' for m in missing)}; a diffusers LTX-Video "
            f"folder has {', '.join(p + '/' for p in parts)}"
        )
    return path


def check_vae_folder(folder: str | Path) -> Path:
    path = Path(folder).expanduser()
    if not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"vae {str(path)!r} is not a diffusers VAE folder (no config.json); point `vae` at a folder that "
            "`AutoencoderKLLTXVideo.save_pretrained` wrote (e.g. `drivelaw export` of a stage-0 checkpoint, or "
            "<LTX-Video folder>/vae), or set it to null"
        )
    return path


def _is_meta(device: torch.device | None) -> bool:
    return device is not None and torch.device(device).type == "meta"


def _structure_only(model_class, folder: Path):
    """A diffusers model of ``folder``'s config on the meta device: its shapes, no weights read."""
    with torch.device("meta"):
        return model_class.from_config(model_class.load_config(folder))


def build_vae(
    preset: VideoModelPreset,
    pretrained: str | None = None,
    vae: str | Path | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | None = None,
) -> VideoVAE:
    """The VAE of the ``vae`` folder if given, else of ``pretrained``, else random ``preset`` weights;
    in ``dtype`` (a folder is read in it directly; None: as stored, float32 for random weights).
    On ``device: meta`` only its structure (a folder's config, no weights read), as :func:`build_dit`."""
    from diffusers import AutoencoderKLLTXVideo

    folder = None
    if vae:
        folder = check_vae_folder(vae)
    elif pretrained:
        folder = check_pretrained_folder(pretrained, ("vae",)) / "vae"
    if folder is not None and _is_meta(device):
        autoencoder = _structure_only(AutoencoderKLLTXVideo, folder)
    elif folder is not None:
        return VideoVAE(AutoencoderKLLTXVideo.from_pretrained(folder, torch_dtype=dtype, **_diffusers_loading()))
    else:
        with torch.device(device) if device is not None else nullcontext():
            autoencoder = AutoencoderKLLTXVideo(**preset.vae)
    # Random weights are float32 already; diffusers 0.43 warns at every ``to(dtype)``, a no-op included.
    return VideoVAE(autoencoder if dtype in (None, torch.float32) else autoencoder.to(dtype))


def _diffusers_loading() -> dict[str, bool]:
    """``from_pretrained`` keywords of a diffusers model: local files only, and low-CPU-memory
    loading only where accelerate is installed (without it diffusers falls back and warns at every
    load, which on a CPU install is every run)."""
    from diffusers.utils import is_accelerate_available

    return {"local_files_only": True, "low_cpu_mem_usage": is_accelerate_available()}


def build_dit(
    preset: VideoModelPreset, pretrained: str | None = None, vae: VideoVAE | None = None, device: torch.device | None = None
) -> VideoDiT:
    """The Video DiT of ``pretrained`` (else random ``preset`` weights); on ``device: meta`` only its
    structure (the pretrained config, no weights read), to be filled later (an FSDP2 rank but 0)."""
    from diffusers import LTXVideoTransformer3DModel

    if pretrained:
        folder = check_pretrained_folder(pretrained, ("transformer",)) / "transformer"
        if _is_meta(device):
            transformer = _structure_only(LTXVideoTransformer3DModel, folder)
        else:
            transformer = LTXVideoTransformer3DModel.from_pretrained(folder, **_diffusers_loading())
    else:
        with torch.device(device) if device is not None else nullcontext():
            transformer = LTXVideoTransformer3DModel(**preset.transformer)
    spatial, temporal = (vae.spatial_compression, vae.temporal_compression) if vae is not None else (32, 8)
    return VideoDiT(transformer, spatial_compression=spatial, temporal_compression=temporal)


def _dtype_argument() -> str:
    """``from_pretrained``'s dtype keyword: ``dtype`` from transformers 4.56 on, ``torch_dtype`` before
    (NAVSIM's environment runs 4.46, see README "NAVSIM")."""
    import transformers
    from packaging.version import Version

    return "dtype" if Version(transformers.__version__) >= Version("4.56") else "torch_dtype"


def build_text_encoder(
    preset: VideoModelPreset, pretrained: str | None = None, dtype: torch.dtype | None = None, mask_in_encoder: bool = False
) -> PromptEncoder:
    """The T5 encoder of ``pretrained`` (read in ``dtype``), else random ``preset`` weights (cast to it);
    prompts padded to ``preset.max_prompt_tokens`` (``mask_in_encoder``: see :class:`PromptEncoder`)."""
    from transformers import AutoTokenizer, T5Config, T5EncoderModel

    if pretrained:
        folder = check_pretrained_folder(pretrained, ("text_encoder", "tokenizer"))
        tokenizer = AutoTokenizer.from_pretrained(folder / "tokenizer", local_files_only=True)
        as_stored = {} if dtype is None else {_dtype_argument(): dtype}
        encoder = T5EncoderModel.from_pretrained(folder / "text_encoder", local_files_only=True, **as_stored)
    else:
        tokenizer = prompt_tokenizer()
        config = T5Config(vocab_size=len(tokenizer), pad_token_id=tokenizer.pad_token_id, eos_token_id=tokenizer.eos_token_id, **preset.text_encoder)
        encoder = T5EncoderModel(config)
        encoder = encoder if dtype is None else encoder.to(dtype)
    return PromptEncoder(encoder, tokenizer, max_tokens=preset.max_prompt_tokens, mask_in_encoder=mask_in_encoder)


def build_video_models(
    preset: str = "tiny",
    pretrained: str | None = None,
    seed: int | None = 0,
    vae: str | Path | None = None,
    dit_device: torch.device | None = None,
    frozen_dtype: torch.dtype | None = None,
    prompt_tokens: int | None = None,
    prompt_mask_in_encoder: bool = False,
) -> VideoModels:
    """The VAE, Video DiT and prompt encoder: random ``preset`` weights (seeded) or ``pretrained``;
    ``vae`` (a diffusers VAE folder) replaces the VAE. ``prompt_tokens`` replaces the preset's prompt
    length (null: keep it); ``prompt_mask_in_encoder`` runs T5 with the padding mask. ``dit_device: meta`` builds the Video DiT's
    structure only (:func:`build_dit`); the other two are built as usual, in ``frozen_dtype`` when
    given (they stay frozen; their outputs are float32 whatever it is).

    The prompt encoder draws from its own seeded stream, so building the DiT on the meta device
    (which draws nothing) leaves its random weights those of every other rank."""
    spec = video_preset(preset)
    if prompt_tokens is not None:
        spec = replace(spec, max_prompt_tokens=prompt_tokens)
    if pretrained:
        check_pretrained_folder(pretrained)
    with torch.random.fork_rng(enabled=seed is not None):
        if seed is not None:
            torch.manual_seed(seed)
        autoencoder = build_vae(spec, pretrained, vae, frozen_dtype)
        dit = build_dit(spec, pretrained, autoencoder, device=dit_device)
    with torch.random.fork_rng(enabled=seed is not None):
        if seed is not None:
            torch.manual_seed(seed)
        text = build_text_encoder(spec, pretrained, frozen_dtype, mask_in_encoder=prompt_mask_in_encoder)
    if dit.transformer.config.in_channels != autoencoder.latent_channels:
        raise ValueError(
            f"the transformer takes {dit.transformer.config.in_channels} latent channels, the VAE makes "
            f"{autoencoder.latent_channels}" + (f" (vae {str(vae)!r}: was it trained for another preset?)" if vae else "")
        )
    if dit.transformer.config.caption_channels != text.hidden_size:
        raise ValueError(
            f"the transformer expects {dit.transformer.config.caption_channels}-d prompt embeddings, "
            f"the text encoder gives {text.hidden_size}"
        )
    return VideoModels(autoencoder, dit, text)
