"""DriveLaW-Act: a flow-matching Diffusion Transformer over the 8 future ego poses.

The planner denoises ``H`` pose tokens (x, y, heading in normalized trajectory space, see
:mod:`drivelaw.models.trajectory_norm`). A conditioning vector ``c = time_emb(t) + ctx_emb(ego)``
drives adaLN-Zero (shift, scale, gate) in every block; every block then runs

    adaLN -> self-attention over the H action tokens
    adaLN -> cross-attention to ONE level of cached scene features (keys/values from C_level)
    adaLN -> MLP

and a final adaLN + linear maps each token back to ``pose_dim`` numbers. The scene features are a
list with one ``(B, N_l, C_l)`` tensor per level: the Video DiT's per-block features (paper), or a
ResNet's stages / a VLM's layers for the representation ablation; which level block ``j`` reads is
``feature_for_block[j]``.

Sign convention (DESIGN.md sec. 5, :mod:`drivelaw.diffusion.flow`): with
``a_t = (1 - t) a0 + t eps`` the model predicts the velocity ``v = eps - a0``, the same sign as the
video model. The paper writes the planner's regression target as ``a0 - eps``, which is ``-v``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

# --------------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ActionDiTConfig:
    """Sizes of the Action DiT. The feature levels it reads are part of the config."""

    width: int = 384
    """Token width of the action stream (the transformer's hidden size)."""
    depth: int = 28
    """Number of blocks."""
    heads: int = 6
    """Attention heads in self- and cross-attention; ``width`` must divide by it."""
    mlp_ratio: float = 4.0
    """Hidden size of each block's MLP as a multiple of ``width``."""
    horizon: int = 8
    """Number of future pose tokens (8 poses at 0.5 s = 4 s in NAVSIM)."""
    pose_dim: int = 3
    """Numbers per pose token: x, y (metres, normalized) and heading (radians, normalized)."""
    context_dim: int = 8
    """Size of the ego-status vector: velocity (2), acceleration (2), driving command one-hot (4)."""
    feature_dims: tuple[int, ...] = (2048,) * 28
    """Channel count C_l of each conditioning level (one per Video DiT block in the paper)."""
    feature_for_block: tuple[int, ...] | None = None
    """Feature level read by each block's cross-attention; ``None`` spreads the blocks evenly over
    the levels: block ``j`` reads level ``floor(j * (L - 1) / (depth - 1) + 0.5)``."""
    dropout: float = 0.0
    """Dropout on attention weights and in the MLP (training only)."""
    time_scale: float = 1000.0
    """Flow time ``t`` in [0, 1] is multiplied by this before the sinusoidal embedding, so the
    frequencies match DiT's integer-timestep embedding."""
    frequency_dim: int = 256
    """Size of the sinusoidal time embedding fed to the time MLP."""

    def __post_init__(self) -> None:
        if self.width % self.heads:
            raise ValueError(f"width={self.width} must be divisible by heads={self.heads}")
        if self.depth < 1:
            raise ValueError(f"depth={self.depth} must be >= 1")
        if len(self.feature_dims) < 1:
            raise ValueError("feature_dims must name at least one feature level")
        object.__setattr__(self, "feature_dims", tuple(int(d) for d in self.feature_dims))
        if self.feature_for_block is not None:
            object.__setattr__(self, "feature_for_block", tuple(int(i) for i in self.feature_for_block))
        self.block_levels()  # validates the mapping now, not at the first forward

    @property
    def levels(self) -> int:
        return len(self.feature_dims)

    def block_levels(self) -> tuple[int, ...]:
        """The feature level each block reads (``feature_for_block`` or the even spread)."""
        levels = self.levels
        if self.feature_for_block is None:
            if self.depth == 1:
                return (levels - 1,)  # one block reads the deepest level
            return tuple(math.floor(j * (levels - 1) / (self.depth - 1) + 0.5) for j in range(self.depth))
        mapping = self.feature_for_block
        if len(mapping) != self.depth:
            raise ValueError(f"feature_for_block has {len(mapping)} entries for depth={self.depth}; give one level per block")
        for block, level in enumerate(mapping):
            if not 0 <= level < levels:
                raise ValueError(
                    f"feature_for_block[{block}] = {level} is not a feature level; "
                    f"there are {levels} levels (feature_dims has {levels} entries), valid indices are 0..{levels - 1}"
                )
        return mapping


# --------------------------------------------------------------------------------------------------
# Helpers and embedders
# --------------------------------------------------------------------------------------------------


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """adaLN: ``x (B, N, D)`` scaled and shifted by per-sample ``(B, D)`` vectors."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


def sinusoidal_embedding(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """DiT's sinusoidal embedding of ``t (B,)`` -> ``(B, dim)`` (cos half, then sin half)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)  # (half,)
    args = t.float()[:, None] * freqs[None]  # (B, half)
    embedding = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)  # (B, 2*half)
    if dim % 2:
        embedding = F.pad(embedding, (0, 1))
    return embedding


class TimestepEmbedder(nn.Module):
    """Flow time ``t`` in [0, 1] -> ``(B, D)``: sinusoidal features of ``t * time_scale``, then an MLP."""

    def __init__(self, width: int, frequency_dim: int, time_scale: float):
        super().__init__()
        self.frequency_dim = frequency_dim
        self.time_scale = time_scale
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, t: Tensor) -> Tensor:
        frequencies = sinusoidal_embedding(t * self.time_scale, self.frequency_dim)  # (B, F)
        return self.mlp(frequencies.to(self.mlp[0].weight.dtype))  # (B, D)


class ContextEmbedder(nn.Module):
    """Ego status ``[velocity, acceleration, command one-hot]`` ``(B, context_dim)`` -> ``(B, D)``."""

    def __init__(self, context_dim: int, width: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(context_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, ego_status: Tensor) -> Tensor:
        return self.mlp(ego_status)  # (B, D)


class ActionEmbedder(nn.Module):
    """Noised poses ``(B, H, pose_dim)`` -> tokens ``(B, H, D)``: a linear per pose + learned positions."""

    def __init__(self, pose_dim: int, horizon: int, width: int):
        super().__init__()
        self.proj = nn.Linear(pose_dim, width)
        self.position = nn.Parameter(torch.zeros(1, horizon, width))

    def forward(self, actions: Tensor) -> Tensor:
        return self.proj(actions) + self.position  # (B, H, D)


# --------------------------------------------------------------------------------------------------
# Block
# --------------------------------------------------------------------------------------------------


class SelfAttention(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:
        batch, tokens, width = x.shape
        qkv = self.qkv(x).view(batch, tokens, 3, self.heads, width // self.heads)  # (B, H, 3, h, d)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x (B, h, H, d)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)  # (B, h, H, d)
        return self.out(y.transpose(1, 2).reshape(batch, tokens, width))  # (B, H, D)


class CrossAttention(nn.Module):
    """Action tokens attend to one feature level; features are LayerNorm-ed, then projected C -> D."""

    def __init__(self, width: int, feature_dim: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.feature_norm = nn.LayerNorm(feature_dim)
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(feature_dim, 2 * width)
        self.out = nn.Linear(width, width)

    def project(self, features: Tensor) -> Tensor:
        """Keys and values of ``features`` ``(B, N, C)``: ``(2, B, h, N, d)`` (they do not depend on
        the action tokens, so a plan computes them once for all its Euler steps)."""
        batch = features.shape[0]
        kv = self.kv(self.feature_norm(features.to(self.kv.weight.dtype)))  # (B, N, 2D)
        return kv.view(batch, -1, 2, self.heads, kv.shape[-1] // (2 * self.heads)).permute(2, 0, 3, 1, 4)

    def forward(self, x: Tensor, features: Tensor | None, mask: Tensor | None = None, kv: Tensor | None = None) -> Tensor:
        """``x`` ``(B, H, D)`` attends to ``features`` ``(B, N, C)``, or to their projection ``kv``."""
        batch, tokens, width = x.shape
        head_dim = width // self.heads
        q = self.q(x).view(batch, tokens, self.heads, head_dim).transpose(1, 2)  # (B, h, H, d)
        kv = self.project(features) if kv is None else kv  # (2, B, h, N, d)
        attn_mask = None if mask is None else mask.to(torch.bool)[:, None, None, :]  # (B, 1, 1, N)
        y = F.scaled_dot_product_attention(
            q, kv[0], kv[1], attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0
        )  # (B, h, H, d)
        return self.out(y.transpose(1, 2).reshape(batch, tokens, width))  # (B, H, D)


class ActionDiTBlock(nn.Module):
    """adaLN-Zero block: self-attention, cross-attention to one feature level, MLP."""

    def __init__(self, width: int, heads: int, mlp_ratio: float, feature_dim: int, dropout: float):
        super().__init__()
        self.norm_self = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.self_attention = SelfAttention(width, heads, dropout)
        self.norm_cross = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.cross_attention = CrossAttention(width, feature_dim, heads, dropout)
        self.norm_mlp = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Dropout(dropout), nn.Linear(hidden, width)
        )
        # shift, scale, gate for each of the three sub-layers
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 9 * width))

    def project_features(self, features: Tensor) -> Tensor:
        """This block's cross-attention keys and values ``(2, B, h, N, d)`` of ``features`` ``(B, N, C)``."""
        return self.cross_attention.project(features)

    def forward(self, x: Tensor, c: Tensor, features: Tensor | None, mask: Tensor | None = None, kv: Tensor | None = None) -> Tensor:
        (shift_sa, scale_sa, gate_sa, shift_ca, scale_ca, gate_ca, shift_mlp, scale_mlp, gate_mlp) = (
            self.modulation(c).chunk(9, dim=-1)
        )  # 9 x (B, D)
        x = x + gate_sa.unsqueeze(1) * self.self_attention(modulate(self.norm_self(x), shift_sa, scale_sa))  # (B, H, D)
        x = x + gate_ca.unsqueeze(1) * self.cross_attention(modulate(self.norm_cross(x), shift_ca, scale_ca), features, mask, kv)
        x = x + gate_mlp.unsqueeze(1) * self.mlp(modulate(self.norm_mlp(x), shift_mlp, scale_mlp))  # (B, H, D)
        return x


class FinalLayer(nn.Module):
    def __init__(self, width: int, pose_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.proj = nn.Linear(width, pose_dim)

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        shift, scale = self.modulation(c).chunk(2, dim=-1)  # 2 x (B, D)
        return self.proj(modulate(self.norm(x), shift, scale))  # (B, H, pose_dim)


# --------------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------------


class ActionDiT(nn.Module):
    """DriveLaW-Act velocity model: ``v = eps - a0`` for noised normalized trajectories.

    The paper's regression target ``a0 - eps`` is ``-v``; a loss written with the paper's sign must
    negate this model's output.
    """

    casts_own_inputs = True
    """Poses and ego status are cast to the parameters' dtype here and ``t`` is not: FSDP2 leaves this
    root's inputs alone (:func:`drivelaw.distributed.parallelize`), so ``t * time_scale`` is float32."""

    def __init__(self, config: ActionDiTConfig):
        super().__init__()
        self.config = config
        self.block_levels = config.block_levels()
        self.gradient_checkpointing = False
        self.action_embedder = ActionEmbedder(config.pose_dim, config.horizon, config.width)
        self.time_embedder = TimestepEmbedder(config.width, config.frequency_dim, config.time_scale)
        self.context_embedder = ContextEmbedder(config.context_dim, config.width)
        self.blocks = nn.ModuleList(
            ActionDiTBlock(config.width, config.heads, config.mlp_ratio, config.feature_dims[level], config.dropout)
            for level in self.block_levels
        )
        self.final_layer = FinalLayer(config.width, config.pose_dim)
        self.initialize_weights()

    @property
    def feature_dims(self) -> tuple[int, ...]:
        return self.config.feature_dims

    def initialize_weights(self) -> None:
        """DiT's init: Xavier linears, N(0, 0.02) positions and time MLP, adaLN-Zero (every
        modulation and the final projection start at 0, so every block starts as the identity
        and the initial output is exactly 0)."""

        def xavier(module: nn.Module) -> None:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm) and module.elementwise_affine:
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

        self.apply(xavier)
        nn.init.normal_(self.action_embedder.position, std=0.02)
        for layer in (self.time_embedder.mlp[0], self.time_embedder.mlp[2]):
            nn.init.normal_(layer.weight, std=0.02)
        for block in self.blocks:
            nn.init.zeros_(block.modulation[-1].weight)
            nn.init.zeros_(block.modulation[-1].bias)
        nn.init.zeros_(self.final_layer.modulation[-1].weight)
        nn.init.zeros_(self.final_layer.modulation[-1].bias)
        nn.init.zeros_(self.final_layer.proj.weight)
        nn.init.zeros_(self.final_layer.proj.bias)

    def set_gradient_checkpointing(self, enabled: bool) -> None:
        """Recompute each block in the backward pass (``torch.utils.checkpoint``) to save memory."""
        self.gradient_checkpointing = enabled

    def check_features(self, features: Sequence[Tensor], feature_masks: Sequence[Tensor | None] | None) -> None:
        if len(features) != self.config.levels:
            raise ValueError(f"got {len(features)} feature levels, the Action DiT was built for {self.config.levels}")
        for level, (tensor, dim) in enumerate(zip(features, self.config.feature_dims)):
            if tensor.ndim != 3 or tensor.shape[-1] != dim:
                raise ValueError(f"features[{level}] has shape {tuple(tensor.shape)}, expected (B, N, {dim})")
        if feature_masks is not None and len(feature_masks) != len(features):
            raise ValueError(f"got {len(feature_masks)} feature masks for {len(features)} feature levels")

    def project_features(self, features: Sequence[Tensor]) -> list[Tensor]:
        """Every block's cross-attention keys and values ``(2, B, h, N_l, d)`` of ``features``.

        A plan runs several Euler steps on the same features: project them once with this and pass
        the result as ``forward(..., projected=...)`` instead of ``features``.
        """
        self.check_features(features, None)
        return [block.project_features(features[level]) for block, level in zip(self.blocks, self.block_levels)]

    def forward(
        self,
        a_t: Tensor,
        t: Tensor,
        ego_status: Tensor,
        features: Sequence[Tensor] | None = None,
        feature_masks: Sequence[Tensor | None] | None = None,
        projected: Sequence[Tensor] | None = None,
    ) -> Tensor:
        """Predict the velocity.

        Args:
            a_t: noised normalized trajectory ``(B, H, pose_dim)``, ``a_t = (1 - t) a0 + t eps``.
            t: flow time ``(B,)`` in [0, 1] (0 clean, 1 pure noise).
            ego_status: ``(B, context_dim)`` velocity (m/s), acceleration (m/s^2), command one-hot.
            features: one ``(B, N_l, C_l)`` tensor per level, ``C_l == feature_dims[l]``.
            feature_masks: optional, one ``(B, N_l)`` bool (True = attend) or ``None`` per level.
            projected: instead of ``features``, their :meth:`project_features` (one per block).

        Returns:
            velocity ``v = eps - a0`` ``(B, H, pose_dim)`` in normalized trajectory space.
        """
        if projected is None:
            if features is None:
                raise ValueError("ActionDiT needs features or their projection (projected=...)")
            self.check_features(features, feature_masks)
        elif len(projected) != len(self.blocks):
            raise ValueError(f"got {len(projected)} projected feature sets for {len(self.blocks)} blocks")
        x = self.action_embedder(a_t.to(self.action_embedder.proj.weight.dtype))  # (B, H, D)
        c = self.time_embedder(t) + self.context_embedder(ego_status.to(x.dtype))  # (B, D)
        for index, (block, level) in enumerate(zip(self.blocks, self.block_levels)):
            mask = None if feature_masks is None else feature_masks[level]
            level_features = None if projected is not None else features[level]
            kv = None if projected is None else projected[index]
            if self.gradient_checkpointing and torch.is_grad_enabled():
                x = checkpoint(block, x, c, level_features, mask, kv, use_reentrant=False)  # (B, H, D)
            else:
                x = block(x, c, level_features, mask, kv)  # (B, H, D)
        return self.final_layer(x, c)  # (B, H, pose_dim)


# --------------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------------


ACTION_PRESETS: dict[str, ActionDiTConfig] = {
    # CPU-sized; reads the tiny Video DiT's 4 blocks of width 64.
    "tiny": ActionDiTConfig(width=64, depth=4, heads=4, mlp_ratio=4.0, feature_dims=(64,) * 4, frequency_dim=64),
    # One block per Video DiT block (28 x 2048-d features). The paper gives only the total, 133M;
    # width 384 with a 3.25x MLP (1248 hidden) lands at 133.9M (a 4x MLP would be 140.1M).
    "paper": ActionDiTConfig(width=384, depth=28, heads=6, mlp_ratio=3.25, feature_dims=(2048,) * 28),
}


def build_action_dit(preset: str = "tiny", feature_dims: Sequence[int] | None = None, **overrides) -> ActionDiT:
    """An :class:`ActionDiT` from ``ACTION_PRESETS[preset]``.

    ``feature_dims`` replaces the preset's levels so the same planner reads video, image or VLM
    features; a preset ``feature_for_block`` that no longer fits must then be overridden too.
    ``overrides`` replace any other :class:`ActionDiTConfig` field.
    """
    if preset not in ACTION_PRESETS:
        raise ValueError(f"unknown action preset {preset!r}; choose one of {sorted(ACTION_PRESETS)}")
    if feature_dims is not None:
        overrides["feature_dims"] = tuple(feature_dims)
    return ActionDiT(replace(ACTION_PRESETS[preset], **overrides))
