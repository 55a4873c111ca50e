"""The frozen T5 prompt encoder (transformers ``T5EncoderModel``) with a per-prompt embedding cache.

Each unique prompt runs through T5 once and its padded embedding is kept on the CPU in an LRU
cache, bounded by a count and by bytes: validation and generation repeat their prompts, while
training windows rarely do (the ``[Technical: ...]`` numbers change with the window). At T5-XXL
size one entry is 128 x 4096 float32 = 2 MiB, so the count alone (4096) would let the cache grow
to 8 GiB of host memory on every rank; ``cache_bytes`` (1 GiB: 512 such entries) stops it first.

For the ``tiny`` preset, where no tokenizer can be downloaded, :func:`prompt_tokenizer` builds a
word-level tokenizer from the vocabulary of drivelaw's prompt templates (numbers split into
digits), deterministically and offline.
"""

from __future__ import annotations

import logging
from collections import OrderedDict

import torch
from torch import nn

from drivelaw.prompt_text import MOTIONS, NUMBER_CHARACTERS, SPEED_BINS, TEMPLATE, TEMPLATE_NO_MOTION

SPECIAL_TOKENS = ("<pad>", "</s>", "<unk>")
log = logging.getLogger(__name__)


def prompt_vocabulary() -> list[str]:
    """Every text the prompt builder can emit: templates, bins, descriptors, digits."""
    return [TEMPLATE, TEMPLATE_NO_MOTION, *SPEED_BINS, *MOTIONS, NUMBER_CHARACTERS]


def prompt_tokenizer():
    """A ``PreTrainedTokenizerFast`` over :func:`prompt_vocabulary` (lower-cased words, single digits)."""
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    tokenizer = Tokenizer(models.WordLevel(unk_token="<unk>"))
    tokenizer.normalizer = normalizers.Lowercase()
    tokenizer.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation(), pre_tokenizers.Digits(individual_digits=True)]
    )
    # A bar of its own on a tty would read "Pre-processing sequences ... 0 / 0" in every tiny run's output.
    trainer = trainers.WordLevelTrainer(special_tokens=list(SPECIAL_TOKENS), show_progress=False)
    tokenizer.train_from_iterator(prompt_vocabulary(), trainer)
    eos = tokenizer.token_to_id("</s>")
    tokenizer.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", eos)])
    return PreTrainedTokenizerFast(tokenizer_object=tokenizer, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")


class PromptEncoder(nn.Module):
    """Frozen T5 encoder: prompts -> ``(embeds (B, L, D), mask (B, L))`` padded to ``max_tokens``.

    ``mask_in_encoder``: T5 runs with the padding mask (diffusers' ``LTXConditionPipeline``, which the
    released DriveLaW-Video inference uses) instead of over the padded ids unmasked (``LTXPipeline`` and
    the LTX trainers). Unmasked, the real tokens' states depend on the padding length too.
    """

    def __init__(
        self,
        encoder: nn.Module,
        tokenizer,
        max_tokens: int = 128,
        cache_size: int = 4096,
        cache_bytes: int = 2**30,
        mask_in_encoder: bool = False,
    ) -> None:
        """``cache_size`` prompts at most, and at most ``cache_bytes`` bytes of cached embeddings and masks."""
        super().__init__()
        if max_tokens < 1:
            raise ValueError(f"max_tokens (the prompt length in tokens) must be >= 1, got {max_tokens}")
        self.mask_in_encoder = mask_in_encoder
        self.encoder = encoder
        self.encoder.requires_grad_(False)
        self.encoder.eval()
        self.tokenizer = tokenizer
        self.max_tokens = max_tokens
        self.cache_size = cache_size
        self.cache_bytes = cache_bytes
        self._cache: OrderedDict[str, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()
        self._cached_bytes = 0
        self.encoder_calls = 0

    def train(self, mode: bool = True) -> PromptEncoder:
        return super().train(False)  # frozen

    @property
    def hidden_size(self) -> int:
        return self.encoder.config.d_model

    def warn_if_truncated(self, texts: list[str]) -> None:
        """Say which prompts are longer than ``max_tokens`` (they are cut, as LTX-Video cuts them)."""
        lengths = [len(ids) for ids in self.tokenizer(texts, truncation=False).input_ids]
        for text, length in zip(texts, lengths):
            if length > self.max_tokens:
                log.warning(
                    "prompt of %d tokens cut to the text encoder's %d (max_prompt_tokens); the end is lost: ...%s",
                    length, self.max_tokens, text[-60:],
                )

    @torch.no_grad()
    def encode(self, texts: list[str], max_tokens: int | None = None, mask_in_encoder: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Uncached ``(embeds (B, L, D) float32, mask (B, L))`` of ``texts`` padded to ``max_tokens`` (default
        :attr:`max_tokens`). As diffusers' LTX-Video pipeline, T5 runs over the padded ids without an
        attention mask (its DiT was trained on those states) and the mask goes to the DiT's
        cross-attention; ``mask_in_encoder`` gives T5 the mask too (the official DriveLaW pipeline)."""
        tokens = self.tokenizer(
            texts, padding="max_length", max_length=max_tokens or self.max_tokens, truncation=True, return_tensors="pt"
        )
        device = next(self.encoder.parameters()).device
        ids, mask = tokens.input_ids.to(device), tokens.attention_mask.to(device)
        self.encoder_calls += 1
        attention = {"attention_mask": mask.bool()} if mask_in_encoder else {}
        return self.encoder(input_ids=ids, **attention).last_hidden_state.float(), mask  # float32 whatever T5's dtype

    def _run(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        self.warn_if_truncated(texts)
        return self.encode(texts, mask_in_encoder=self.mask_in_encoder)

    @torch.no_grad()
    def forward(self, prompts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        missing = list(dict.fromkeys(p for p in prompts if p not in self._cache))
        if missing:
            embeds, masks = self._run(missing)
            for text, embed, mask in zip(missing, embeds.cpu(), masks.cpu()):
                embed, mask = embed.clone(), mask.clone()  # rows of their own: a kept row would keep its whole batch
                self._cache[text] = (embed, mask)
                self._cached_bytes += _nbytes(embed) + _nbytes(mask)
        device = next(self.encoder.parameters()).device
        embeds = torch.stack([self._cache[p][0] for p in prompts]).to(device)  # (B, L, D)
        masks = torch.stack([self._cache[p][1] for p in prompts]).to(device)  # (B, L)
        for text in prompts:
            self._cache.move_to_end(text)
        while self._cache and (len(self._cache) > self.cache_size or self._cached_bytes > self.cache_bytes):
            _, (embed, mask) = self._cache.popitem(last=False)
            self._cached_bytes -= _nbytes(embed) + _nbytes(mask)
        return embeds, masks


def _nbytes(tensor: torch.Tensor) -> int:
    return tensor.numel() * tensor.element_size()
