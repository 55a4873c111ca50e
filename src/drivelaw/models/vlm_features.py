"""VLM hidden states for the representation ablation (the paper's "VLM hidden states" row).

The model is a transformers LLaVA (``LlavaModel``: a CLIP vision tower, a projector and a Llama
language model). It was picked because it is the simplest vision-language model in transformers
5.x that builds from a tiny random config completely offline: its image placeholders are plain
token ids that the model fills with projected CLIP patch features, so no processor, tokenizer or
chat template is needed to make inputs. Qwen2.5-VL, the VLM of the paper's table (as in
ReCogDrive), is :mod:`drivelaw.models.vlm_qwen`; :func:`build_vlm_features` picks either.

Inputs: every history frame is one image. The frames are resized to the vision tower's square
input (bilinear, the whole view squashed, no crop), mapped from [-1, 1] to [0, 1] and standardized
with the CLIP mean/std (or the ``image_mean``/``image_std`` of a pretrained folder's
``preprocessor_config.json``). The token sequence is fixed for every sample, so the batch needs no
padding:

- tiny / random weights: ``[bos] + T x (image placeholders) + prompt_ids``;
- pretrained: the LLaVA-1.5 format ``"USER: " + T x (image placeholders) + "\\n" + prompt +
  " ASSISTANT:"``, tokenized with the tokenizer of the same local folder.

Each image contributes ``(image_size / patch_size)^2`` placeholders (one more with the ``"full"``
feature strategy). The output levels are a configurable subset of the language model's hidden
states ``(B, N, D)``: index 0 is the embedding output, ``i`` the output of decoder layer ``i``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

VLM_PRESETS: dict[str, dict[str, Any]] = {
    # CPU-sized: a 2-layer CLIP on 32x32 images with 8x8 patches (16 tokens per frame) and a
    # 3-layer Llama of width 64 over a 128-token vocabulary (placeholder id 127).
    "tiny": dict(
        vision=dict(
            hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
            image_size=32, patch_size=8, projection_dim=32,
        ),
        text=dict(
            vocab_size=128, hidden_size=64, intermediate_size=128, num_hidden_layers=3,
            num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=512,
            bos_token_id=1, eos_token_id=2, pad_token_id=0,
        ),
        image_token_id=127,
        vision_feature_layer=-2,
        vision_feature_select_strategy="default",
        projector_hidden_act="gelu",
    ),
}

DEFAULT_PROMPT = "Describe the driving scene and plan the ego vehicle's motion for the next 4 seconds."


def build_llava_config(spec: dict[str, Any]):
    """A ``LlavaConfig`` from ``{"vision": CLIPVisionConfig kwargs, "text": LlamaConfig kwargs, ...}``."""
    from transformers import CLIPVisionConfig, LlamaConfig, LlavaConfig

    spec = dict(spec)
    vision = CLIPVisionConfig(**spec.pop("vision")).to_dict()
    text = LlamaConfig(**spec.pop("text")).to_dict()
    image_tokens = (vision["image_size"] // vision["patch_size"]) ** 2
    spec.setdefault("image_seq_length", image_tokens)
    return LlavaConfig(vision_config=vision, text_config=text, **spec)


def load_pretrained_vlm(model_class, pretrained: str, family: str, dtype: str | None):
    """``model_class.from_pretrained(folder).model`` (the LM head is unused: the hidden states are the
    output), the folder's tokenizer and its image mean / std (CLIP's unless its
    ``preprocessor_config.json`` says otherwise). Nothing is downloaded."""
    from transformers import AutoTokenizer

    folder = Path(pretrained).expanduser()
    if not (folder / "config.json").is_file():
        raise FileNotFoundError(
            f"pretrained VLM folder {str(folder)!r} does not exist or has no config.json; point `pretrained` "
            f"at a local transformers {family} folder with its tokenizer (nothing is downloaded), or set it to null"
        )
    load_kwargs = {"dtype": getattr(torch, dtype)} if dtype else {}
    model = model_class.from_pretrained(folder, local_files_only=True, **load_kwargs).model
    tokenizer = AutoTokenizer.from_pretrained(folder, local_files_only=True)
    mean, std = CLIP_MEAN, CLIP_STD
    processor_file = folder / "preprocessor_config.json"
    if processor_file.is_file():
        processor = json.loads(processor_file.read_text())
        mean, std = processor.get("image_mean", mean), processor.get("image_std", std)
    return model, tokenizer, mean, std


class LanguageHiddenStates(nn.Module):
    """What every VLM feature source shares: ``self.model`` (set by the subclass, with a
    ``config.text_config``), the selected language-model hidden states as levels, frozen by default."""

    def setup_levels(self, layers: list[int] | None, prompt: str, prompt_ids: list[int] | None, freeze: bool, mean, std) -> None:
        text_layers = self.model.config.text_config.num_hidden_layers
        self.layers = tuple(range(1, text_layers + 1)) if layers is None else tuple(layers)
        for layer in self.layers:
            if not 0 <= layer <= text_layers:
                raise ValueError(f"layers has {layer}; the language model has hidden states 0..{text_layers}")
        self.prompt = prompt
        self.prompt_ids = tuple(prompt_ids) if prompt_ids is not None else (3, 4, 5, 6)
        self.freeze = freeze
        self.register_buffer("pixel_mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        if freeze:
            self.model.requires_grad_(False)
            self.model.eval()

    @property
    def feature_dims(self) -> tuple[int, ...]:
        return (self.model.config.text_config.hidden_size,) * len(self.layers)

    @property
    def levels(self) -> int:
        return len(self.layers)

    def train(self, mode: bool = True) -> LanguageHiddenStates:
        super().train(mode)
        if self.freeze:
            self.model.eval()
        return self


class VLMHiddenStates(LanguageHiddenStates):
    """Language-model hidden states of a LLaVA VLM that sees the history frames.

    Args:
        config: a :data:`VLM_PRESETS` name or spec dict (see :func:`build_llava_config`); ``None``
            is ``"tiny"``. Ignored when ``pretrained`` is given.
        pretrained: a local transformers LLaVA folder (config, weights, tokenizer, optionally
            ``preprocessor_config.json``); never downloaded.
        layers: hidden-state indices that become levels (0 = embeddings, i = decoder layer i);
            ``None`` takes every decoder layer ``1..num_layers``.
        prompt: the instruction after the images (pretrained path only).
        prompt_ids: token ids after the images on the random-weights path.
        freeze: keep the VLM fixed (no gradients, eval mode).
        dtype: weight dtype for ``pretrained`` (e.g. ``"bfloat16"``); ``None`` keeps the checkpoint's.
    """

    def __init__(
        self,
        config: dict[str, Any] | str | None = None,
        pretrained: str | None = None,
        layers: list[int] | None = None,
        prompt: str = DEFAULT_PROMPT,
        prompt_ids: list[int] | None = None,
        freeze: bool = True,
        dtype: str | None = None,
    ):
        super().__init__()
        mean, std = CLIP_MEAN, CLIP_STD
        self.tokenizer = None
        if pretrained:
            from transformers import LlavaForConditionalGeneration

            self.model, self.tokenizer, mean, std = load_pretrained_vlm(LlavaForConditionalGeneration, pretrained, "LLaVA", dtype)
        else:
            from transformers import LlavaModel

            if config is None or isinstance(config, str):
                name = config or "tiny"
                if name not in VLM_PRESETS:
                    raise ValueError(f"unknown VLM preset {name!r}; choose one of {sorted(VLM_PRESETS)}")
                config = VLM_PRESETS[name]
            self.model = LlavaModel(build_llava_config(config))
        llava = self.model.config
        self.image_size = llava.vision_config.image_size
        self.image_tokens = (self.image_size // llava.vision_config.patch_size) ** 2
        if llava.vision_feature_select_strategy == "full":
            self.image_tokens += 1  # the CLS token is kept
        self.image_token_id = llava.image_token_id
        self.setup_levels(layers, prompt, prompt_ids, freeze, mean, std)

    @classmethod
    def from_config(cls, config: dict[str, Any] | str | None = None, **kwargs) -> VLMHiddenStates:
        """Random weights from a spec (``None``: the tiny preset)."""
        return cls(config=config, **kwargs)

    def input_ids(self, frames: int) -> list[int]:
        """The fixed token sequence for ``frames`` images (see the module docstring)."""
        images = [self.image_token_id] * (self.image_tokens * frames)
        if self.tokenizer is None:
            bos = self.model.config.text_config.bos_token_id
            return ([bos] if bos is not None else []) + images + list(self.prompt_ids)
        prefix = self.tokenizer("USER: ").input_ids  # with the tokenizer's BOS
        suffix = self.tokenizer(f"\n{self.prompt} ASSISTANT:", add_special_tokens=False).input_ids
        return prefix + images + suffix

    def forward(self, history: Tensor, **kwargs: Any) -> list[Tensor]:
        """``history (B, 3, T, H, W)`` in [-1, 1] -> one ``(B, N, D)`` tensor per selected layer,
        ``N = len(input_ids(T))`` (the image placeholders and the text tokens)."""
        batch, _, frames, height, width = history.shape
        images = history.permute(0, 2, 1, 3, 4).reshape(batch * frames, 3, height, width)  # (B*T, 3, H, W)
        images = F.interpolate(images, size=(self.image_size, self.image_size), mode="bilinear", antialias=True)
        images = ((images + 1) / 2 - self.pixel_mean) / self.pixel_std  # (B*T, 3, S, S), images of sample b are rows b*T..
        ids = torch.tensor(self.input_ids(frames), device=history.device).expand(batch, -1)  # (B, N)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze):
            out = self.model(
                input_ids=ids,
                pixel_values=images.to(self.model.dtype),
                attention_mask=torch.ones_like(ids),
                output_hidden_states=True,
                use_cache=False,
                return_dict=True,
            )
        return [out.hidden_states[layer] for layer in self.layers]  # L x (B, N, D)


def build_vlm_features(vlm: str | None = None, pretrained: str | None = None, **kwargs: Any) -> nn.Module:
    """The VLM feature source for ``vlm`` (a preset name) or a local ``pretrained`` folder.

    LLaVA (:class:`VLMHiddenStates`; presets :data:`VLM_PRESETS`) or Qwen2.5-VL
    (:class:`~drivelaw.models.vlm_qwen.Qwen25VLHiddenStates`; presets ``QWEN_PRESETS``). A folder
    is recognized by its ``config.json`` ``model_type``; ``vlm`` null is the tiny LLaVA.
    """
    from drivelaw.models.vlm_qwen import QWEN_PRESETS, Qwen25VLHiddenStates

    if pretrained:
        config_file = Path(pretrained).expanduser() / "config.json"
        if not config_file.is_file():
            raise FileNotFoundError(
                f"pretrained VLM folder {pretrained!r} does not exist or has no config.json; point vlm_pretrained at a "
                "local transformers LLaVA or Qwen2.5-VL folder with its tokenizer (nothing is downloaded)"
            )
        model_type = json.loads(config_file.read_text()).get("model_type")
        families = {"llava": VLMHiddenStates, "qwen2_5_vl": Qwen25VLHiddenStates}
        if model_type not in families:
            raise ValueError(f"{config_file} has model_type {model_type!r}; VLM features read {sorted(families)} folders")
        return families[model_type](pretrained=pretrained, **kwargs)
    name = vlm or "tiny"
    if name in QWEN_PRESETS:
        return Qwen25VLHiddenStates(name, **kwargs)
    if name in VLM_PRESETS:
        return VLMHiddenStates(name, **kwargs)
    raise ValueError(f"unknown VLM preset {name!r}; choose one of {sorted(VLM_PRESETS) + sorted(QWEN_PRESETS)}")
