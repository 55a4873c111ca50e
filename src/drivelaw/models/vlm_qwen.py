"""Qwen2.5-VL hidden states for the representation ablation (the VLM of the paper's Table 5, as
ReCogDrive uses it).

transformers' ``Qwen2_5_VLModel`` takes images as flat patch rows with a ``(t, h, w)`` patch grid
per image and finds them in the token sequence by their placeholder id, with 3D rotary positions
computed from the grid. Its image processor needs nothing downloaded, but it works on PIL/NumPy
images one at a time; the history frames are already tensors on the device, so this module builds
the same inputs itself (a test holds them equal to ``Qwen2VLImageProcessorPil``'s):

- every history frame is one still image, resized (bilinear, the whole view, no crop) to
  ``image_size`` = (height, width), both multiples of ``patch_size x spatial_merge_size``, mapped
  from [-1, 1] to [0, 1] and standardized with the CLIP mean / std (or the folder's
  ``preprocessor_config.json``);
- each image becomes ``(h / p) * (w / p)`` patch rows of ``3 x temporal_patch_size x p x p``
  numbers (the still image repeated over the temporal patch), in the processor's order: merge
  windows row-major, the ``merge x merge`` patches of a window together;
- its placeholders are ``<|vision_start|>``, ``(h / p) * (w / p) / merge^2`` image tokens,
  ``<|vision_end|>``.

The token sequence is the same for every sample, so the batch needs no padding:

- tiny / random weights: ``T x (vision_start, image tokens, vision_end) + prompt_ids``;
- pretrained: Qwen's chat format, ``<|im_start|>user\\n`` + the images + the prompt +
  ``<|im_end|>\\n<|im_start|>assistant\\n``, tokenized with the folder's tokenizer.

Levels are a subset of the language model's hidden states ``(B, N, D)`` (0 = embeddings).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from drivelaw.models.vlm_features import CLIP_MEAN, CLIP_STD, LanguageHiddenStates, load_pretrained_vlm

QWEN_PRESETS: dict[str, dict[str, Any]] = {
    # CPU-sized: a 2-block vision tower on 32x64 frames with 8x8 patches merged 2x2 (8 tokens per
    # frame) and a 3-layer Qwen2 language model of width 64 over a 160-token vocabulary.
    "tiny-qwen2.5-vl": dict(
        vision=dict(
            depth=2, hidden_size=32, intermediate_size=64, num_heads=4, patch_size=8, spatial_merge_size=2,
            temporal_patch_size=2, out_hidden_size=64, window_size=16, fullatt_block_indexes=[1],
        ),
        text=dict(
            vocab_size=160, hidden_size=64, intermediate_size=128, num_hidden_layers=3, num_attention_heads=4,
            num_key_value_heads=2, max_position_embeddings=1024, bos_token_id=1, eos_token_id=2, pad_token_id=0,
            rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3]},
        ),
        image_token_id=151, video_token_id=152, vision_start_token_id=153, vision_end_token_id=154,
        bos_token_id=1, eos_token_id=2, pad_token_id=0, image_size=(32, 64),
    ),
}

DEFAULT_PROMPT = "Describe the driving scene and plan the ego vehicle's motion for the next 4 seconds."
PRETRAINED_IMAGE_SIZE = (252, 448)
"""Frame size fed to a pretrained Qwen2.5-VL (16:9, multiples of 28: 9 x 16 merged tokens per frame)."""


def build_qwen_config(spec: dict[str, Any]):
    """A ``Qwen2_5_VLConfig`` from ``{"vision": ..., "text": ..., token ids}`` (``image_size`` is ours)."""
    from transformers import Qwen2_5_VLConfig

    spec = {k: v for k, v in spec.items() if k != "image_size"}
    return Qwen2_5_VLConfig(vision_config=spec.pop("vision"), text_config=spec.pop("text"), **spec)


def patchify(images: Tensor, patch: int, merge: int, temporal: int) -> Tensor:
    """``(N, 3, H, W)`` -> ``(N * H/p * W/p, 3 * temporal * p * p)`` in Qwen2-VL's patch order."""
    count, channels, height, width = images.shape
    grid_h, grid_w = height // patch, width // patch
    rows = images.reshape(count, channels, grid_h // merge, merge, patch, grid_w // merge, merge, patch)
    rows = rows.permute(0, 2, 5, 3, 6, 1, 4, 7)  # (N, h/m, w/m, m, m, C, p, p)
    rows = rows.unsqueeze(6).expand(-1, -1, -1, -1, -1, -1, temporal, -1, -1)  # the still image over t
    return rows.reshape(count * grid_h * grid_w, channels * temporal * patch * patch)


class Qwen25VLHiddenStates(LanguageHiddenStates):
    """Language-model hidden states of a Qwen2.5-VL that sees the history frames.

    Args:
        config: a :data:`QWEN_PRESETS` name or spec dict; ignored when ``pretrained`` is given.
        pretrained: a local transformers Qwen2.5-VL folder (config, weights, tokenizer, optionally
            ``preprocessor_config.json``); never downloaded.
        layers: hidden-state indices that become levels; ``None`` takes every decoder layer.
        prompt: the instruction after the images (pretrained path only).
        prompt_ids: token ids after the images on the random-weights path.
        image_size: (height, width) the frames are resized to; ``None``: the preset's, or
            :data:`PRETRAINED_IMAGE_SIZE` for a pretrained folder.
        freeze: keep the VLM fixed (no gradients, eval mode).
        dtype: weight dtype for ``pretrained`` (e.g. ``"bfloat16"``).
    """

    def __init__(
        self,
        config: dict[str, Any] | str | None = None,
        pretrained: str | None = None,
        layers: list[int] | None = None,
        prompt: str = DEFAULT_PROMPT,
        prompt_ids: list[int] | None = None,
        image_size: tuple[int, int] | None = None,
        freeze: bool = True,
        dtype: str | None = None,
    ):
        super().__init__()
        mean, std = CLIP_MEAN, CLIP_STD
        self.tokenizer = None
        if pretrained:
            from transformers import Qwen2_5_VLForConditionalGeneration

            self.model, self.tokenizer, mean, std = load_pretrained_vlm(Qwen2_5_VLForConditionalGeneration, pretrained, "Qwen2.5-VL", dtype)
            size = image_size or PRETRAINED_IMAGE_SIZE
        else:
            from transformers import Qwen2_5_VLModel

            if config is None or isinstance(config, str):
                name = config or "tiny-qwen2.5-vl"
                if name not in QWEN_PRESETS:
                    raise ValueError(f"unknown Qwen2.5-VL preset {name!r}; choose one of {sorted(QWEN_PRESETS)}")
                config = QWEN_PRESETS[name]
            self.model = Qwen2_5_VLModel(build_qwen_config(config))
            size = image_size or tuple(config["image_size"])
        vision = self.model.config.vision_config
        self.patch, self.merge, self.temporal = int(vision.patch_size), int(vision.spatial_merge_size), int(vision.temporal_patch_size)
        self.image_size = (int(size[0]), int(size[1]))
        window = self.patch * self.merge
        if self.image_size[0] % window or self.image_size[1] % window:
            raise ValueError(
                f"image_size {self.image_size} must be multiples of patch_size x spatial_merge_size = {window} "
                f"(e.g. {tuple(max(window, round(s / window) * window) for s in self.image_size)})"
            )
        self.grid = (self.image_size[0] // self.patch, self.image_size[1] // self.patch)
        self.image_tokens = self.grid[0] * self.grid[1] // self.merge**2
        self.setup_levels(layers, prompt, prompt_ids, freeze, mean, std)

    def input_ids(self, frames: int) -> list[int]:
        """The fixed token sequence for ``frames`` images (see the module docstring)."""
        qwen = self.model.config
        image = [qwen.vision_start_token_id] + [qwen.image_token_id] * self.image_tokens + [qwen.vision_end_token_id]
        if self.tokenizer is None:
            return image * frames + list(self.prompt_ids)
        prefix = self.tokenizer("<|im_start|>user\n", add_special_tokens=False).input_ids
        suffix = self.tokenizer(f"{self.prompt}<|im_end|>\n<|im_start|>assistant\n", add_special_tokens=False).input_ids
        return prefix + image * frames + suffix

    def pixel_values(self, history: Tensor) -> Tensor:
        """``(B, 3, T, H, W)`` in [-1, 1] -> patch rows ``(B * T * h * w, 3 * t * p * p)``, images in (b, t) order."""
        batch, _, frames, height, width = history.shape
        images = history.permute(0, 2, 1, 3, 4).reshape(batch * frames, 3, height, width)
        images = F.interpolate(images, size=self.image_size, mode="bilinear", antialias=True)
        images = ((images + 1) / 2 - self.pixel_mean) / self.pixel_std
        return patchify(images, self.patch, self.merge, self.temporal)

    def forward(self, history: Tensor, **kwargs: Any) -> list[Tensor]:
        """``history (B, 3, T, H, W)`` in [-1, 1] -> one ``(B, N, D)`` tensor per selected layer."""
        batch, _, frames = history.shape[:3]
        ids = torch.tensor(self.input_ids(frames), device=history.device).expand(batch, -1)  # (B, N)
        grid = torch.tensor([[1, *self.grid]], device=history.device).expand(batch * frames, -1)  # (B*T, 3)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze):
            out = self.model(
                input_ids=ids,
                pixel_values=self.pixel_values(history).to(self.model.dtype),
                image_grid_thw=grid,
                mm_token_type_ids=(ids == self.model.config.image_token_id).int(),
                attention_mask=torch.ones_like(ids),
                output_hidden_states=True,
                use_cache=False,
                return_dict=True,
            )
        return [out.hidden_states[layer] for layer in self.layers]  # L x (B, N, D)
