"""Provenance fingerprints of the frozen models, so a latent cache can say which models made it.

:func:`model_fingerprint` is a sha256 (16 hex chars) over

- the JSON of the model's architecture config (:func:`fingerprint_config`: the diffusers / transformers
  config without private or runtime-only keys, plus the tokenizer's vocabulary for the prompt
  encoder), and
- a cheap weight digest: for every tensor of ``state_dict()`` in order, its name, shape and 256 values
  at evenly spaced positions (the first and last included), as float32 bytes.

So the same config with other weights (another seed, a fine-tuned VAE) gives another fingerprint,
while the cost stays at a few hundred small reads per tensor: no full pass over multi-billion
parameter models. The weights are read as they are (a VAE cast to bf16 gets another fingerprint,
which is right: its latents differ). A change that touches none of the sampled values goes
unnoticed; the sample is meant against mix-ups of models, not against adversaries.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import torch
from torch import nn

from drivelaw.models.text import PromptEncoder
from drivelaw.models.vae import VideoVAE

VALUES_PER_TENSOR = 256
"""Values of each tensor that enter the weight digest."""

# Config keys that do not change what a model computes, or that change between library versions.
_RUNTIME_KEYS = frozenset(
    {
        "transformers_version",
        "architectures",
        "dtype",
        "torch_dtype",
        "use_cache",
        "output_hidden_states",
        "output_attentions",
        "return_dict",
        "id2label",
        "label2id",
        "problem_type",
        "chunk_size_feed_forward",
    }
)


def _clean_config(config: Any) -> dict:
    items = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    return {k: v for k, v in items.items() if not k.startswith("_") and k not in _RUNTIME_KEYS}


def fingerprint_config(module: nn.Module) -> dict:
    """The architecture config that :func:`model_fingerprint` hashes when none is given."""
    if isinstance(module, VideoVAE):
        return {"class": type(module.vae).__name__, **_clean_config(module.vae.config)}
    if isinstance(module, PromptEncoder):
        vocab = sorted(module.tokenizer.get_vocab().items())
        return {
            "class": type(module.encoder).__name__,
            **_clean_config(module.encoder.config),
            "max_tokens": module.max_tokens,
            "tokenizer_vocab": hashlib.sha256(json.dumps(vocab).encode()).hexdigest(),
            # Only when set, so that the fingerprints of caches written before the option stay as they were.
            **({"mask_in_encoder": True} if module.mask_in_encoder else {}),
        }
    config = getattr(module, "config", None)
    return {"class": type(module).__name__, **(_clean_config(config) if config is not None else {})}


def weight_digest(module: nn.Module, hasher: Any) -> None:
    """Feed name, shape and :data:`VALUES_PER_TENSOR` evenly spaced values of every tensor to ``hasher``."""
    for name, tensor in module.state_dict().items():
        if tensor.is_meta:
            raise ValueError(f"cannot fingerprint {type(module).__name__}: {name} is on the meta device (not loaded yet)")
        flat = tensor.detach().reshape(-1)
        count = min(VALUES_PER_TENSOR, flat.numel())
        positions = torch.linspace(0, flat.numel() - 1, count, device=flat.device).round().long()
        values = flat.index_select(0, positions).float().cpu().numpy()
        hasher.update(f"{name}:{list(tensor.shape)};".encode())
        hasher.update(values.tobytes())


def model_fingerprint(module: nn.Module, config: dict | None = None) -> str:
    """16 hex chars identifying ``module``'s config and weights (see the module docstring).

    ``config`` defaults to :func:`fingerprint_config` of the module; it must be JSON-serializable
    (tuples become lists, other objects their ``str``).
    """
    hasher = hashlib.sha256()
    config = fingerprint_config(module) if config is None else config
    hasher.update(json.dumps(config, sort_keys=True, default=str).encode())
    with torch.no_grad():
        weight_digest(module, hasher)
    return hasher.hexdigest()[:16]


def check_latent_provenance(provenance: dict | None, vae: nn.Module, text_encoder: nn.Module) -> None:
    """Refuse latent shards (``provenance`` = their ``json["latents"]``) made by other frozen models."""
    if not provenance:
        return
    wrong = []
    for name, module in (("vae", vae), ("text_encoder", text_encoder)):
        mine = model_fingerprint(module)
        if provenance.get(name) != mine:
            wrong.append(f"{name} differs (shards: {provenance.get(name)}, this model: {mine})")
    if wrong:
        raise ValueError(
            f"the latent shards were made by other frozen models than this one's: {'; '.join(wrong)}. Rerun "
            "`drivelaw preprocess` with this model's config, or point the data at matching shards"
        )


def encoder_fingerprint(vae: VideoVAE) -> str:
    """:func:`model_fingerprint` of what encoding uses: the config and every tensor but the decoder's.

    What a planner depends on (it encodes history frames, never decodes). It also holds across
    diffusers versions whose decoders differ in buffers only (0.43 adds
    ``decoder.timestep_scale_multiplier``, which 0.32 lacks), so an agent in another environment can check it.
    """
    hasher = hashlib.sha256()
    hasher.update(json.dumps(fingerprint_config(vae), sort_keys=True, default=str).encode())

    class Encoding(nn.Module):
        def state_dict(self, *args, **kwargs):  # the VAE's tensors without the decoder's
            return {k: v for k, v in vae.state_dict().items() if ".decoder." not in f".{k}"}

    with torch.no_grad():
        weight_digest(Encoding(), hasher)
    return hasher.hexdigest()[:16]
