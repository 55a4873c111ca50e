"""The released DriveLaW-Act: the "action expert" of the official code, with its state-dict names.

The official release (xiaomi-research/drivelaw) does not ship a separate planner network: the
action expert lives inside its customized LTX transformer, and the released
``transformer/diffusion_pytorch_model.safetensors`` holds the stock LTX keys plus the expert's
``action_*`` keys (no prefix). :class:`OfficialActionExpert` is that expert built from diffusers and
torch blocks (diffusers' ``Attention``, ``RMSNorm``, ``AdaLayerNormSingle``), its attributes named as the official ones, so that the ``action_*`` entries of the
released file load into it with ``strict=True`` (the stock keys go to the Video DiT).

Structure (read from the official code; it differs from :class:`~drivelaw.models.action_dit.ActionDiT`
everywhere, see README "Official weights"):

- ``action_proj_in``: pose ``(B, T, 3)`` -> width ``D = heads x head_dim`` (512 = 16 x 32);
- ``action_time_embed``: diffusers' ``AdaLayerNormSingle`` on integer timesteps ``(B, T)``: a
  6 x D modulation and the embedded timestep;
- ego status ``[vx, vy, ax, ay, command one-hot]`` through an MLP (``fc1`` -> GELU -> LayerNorm ->
  ``fc2``, timm's ``Mlp`` layout) and a FiLM MLP to 6 x D, added to the time modulation;
- a 1-D RoPE over the T pose tokens (positions ``i / 8`` mapped to [-1, 1], LTX's frequency ladder);
- per block ``j`` (one per Video DiT block): RMSNorm without affine, modulated by
  ``scale_shift_table + modulation`` (shift, scale, gate), self-attention with q/k RMSNorm and the
  RoPE; then cross-attention of the raw tokens (no norm, no gate) to video block ``j``'s output
  ``(B, N, 2048)``; then RMSNorm, modulated, SwiGLU feed-forward, gated;
- a final LayerNorm modulated by ``action_scale_shift_table + embedded timestep`` (time only) and
  ``action_proj_out`` back to 3 numbers per pose.

Like the Video DiT, the output is the flow's ``noise_pred``: the official sampler steps
``x <- x + (sigma_next - sigma) * noise_pred`` (:func:`official_plan`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers.models.attention_processor import Attention
from diffusers.models.normalization import AdaLayerNormSingle, RMSNorm
from diffusers.models.transformers import transformer_ltx
from torch import Tensor, nn

from drivelaw.diffusion.schedules import linear_quadratic_sigmas


def ltx_attention(width: int, heads: int, head_dim: int, cross_attention_dim: int | None) -> Attention:
    """diffusers' ``Attention`` with q/k RMSNorm across heads and its LTX processor (RoPE on q and k),
    as the official expert builds it. The processor is ``LTXVideoAttnProcessor`` (diffusers >= 0.35) or
    its older name ``LTXVideoAttentionProcessor2_0`` (0.32, NAVSIM's environment)."""
    processor = getattr(transformer_ltx, "LTXVideoAttnProcessor", None) or transformer_ltx.LTXVideoAttentionProcessor2_0
    return Attention(
        query_dim=width, heads=heads, kv_heads=heads, dim_head=head_dim, bias=True, cross_attention_dim=cross_attention_dim,
        out_bias=True, qk_norm="rms_norm_across_heads", processor=processor(),
    )


@dataclass(frozen=True)
class OfficialActionConfig:
    """Sizes of the official action expert (defaults: the released DriveLaW-Act, about 131M parameters)."""

    depth: int = 28
    """Blocks: one per Video DiT block, block ``j`` reading video block ``j``'s output."""
    heads: int = 16
    head_dim: int = 32
    video_width: int = 2048
    """Width of the Video DiT tokens the cross-attention reads (LTX-Video: 32 heads x 64)."""
    pose_dim: int = 3
    """x, y, heading, each min-max normalized to [-1, 1] (:data:`OFFICIAL_TRAJECTORY_RANGE`)."""
    ego_dim: int = 8
    """vx, vy (m/s), ax, ay (m/s^2), driving command one-hot (4)."""
    rope_base_length: int = 8
    """The RoPE's position scale: token ``i`` sits at ``i / rope_base_length`` (the official fixed 8)."""
    rope_theta: float = 10000.0
    norm_eps: float = 1e-6
    horizon: int = 8
    """Pose tokens planned (NAVSIM: 8 at 0.5 s); the expert itself takes any count."""

    @property
    def width(self) -> int:
        return self.heads * self.head_dim


OFFICIAL_TRAJECTORY_RANGE = ((-1.57, 66.74), (-19.68, 42.0), (-1.67, 3.53))
"""``(minimum, span)`` of x (m), y (m), heading (rad) that the official code maps to [-1, 1]:
``value = (normalized + 1) / 2 * span + minimum`` (its ``denorm_odo``)."""


OFFICIAL_ACTION_PRESETS: dict[str, OfficialActionConfig] = {
    "tiny": OfficialActionConfig(heads=4, head_dim=16),  # CPU-sized; depth and video width follow the Video DiT
    "paper": OfficialActionConfig(),  # the released expert: 16 x 32 = 512 wide, 28 blocks
}
"""Head sizes per preset; ``depth`` and ``video_width`` are set from the Video DiT the expert reads."""


class OfficialTrajectoryNormalizer(nn.Module):
    """The official fixed min-max normalization of poses to [-1, 1] (:data:`OFFICIAL_TRAJECTORY_RANGE`).

    The interface of :class:`~drivelaw.models.trajectory_norm.TrajectoryNormalizer` with nothing to fit
    and nothing in the state dict."""

    fitted = True

    def normalize(self, trajectory: Tensor) -> Tensor:
        """x, y (m), heading (rad) ``(..., 3)`` -> [-1, 1] (beyond it outside the official range)."""
        minimum, span = _official_range(trajectory)
        return (trajectory - minimum) / span * 2 - 1

    def denormalize(self, normalized: Tensor) -> Tensor:
        return official_denormalize(normalized)


def official_denormalize(normalized: Tensor) -> Tensor:
    """Official normalized poses ``(..., 3)`` in [-1, 1] -> x, y (m), heading (rad)."""
    minimum, span = _official_range(normalized)
    return (normalized + 1) / 2 * span + minimum


def _official_range(like: Tensor) -> tuple[Tensor, Tensor]:
    """:data:`OFFICIAL_TRAJECTORY_RANGE` as ``(minimum (3,), span (3,))`` tensors on ``like``'s device and dtype."""
    return like.new_tensor([low for low, _ in OFFICIAL_TRAJECTORY_RANGE]), like.new_tensor([span for _, span in OFFICIAL_TRAJECTORY_RANGE])


class ActionRope(nn.Module):
    """The official 1-D rotary embedding of ``T`` pose tokens: ``(cos, sin)``, each ``(1, T, dim)``."""

    def __init__(self, dim: int, base_length: int, theta: float) -> None:
        super().__init__()
        self.dim, self.base_length, self.theta = dim, base_length, theta

    def forward(self, tokens: int, device: torch.device) -> tuple[Tensor, Tensor]:
        grid = (torch.arange(tokens, dtype=torch.float32, device=device) / self.base_length)[None, :, None]  # (1, T, 1)
        exponents = torch.linspace(0.0, 1.0, self.dim // 2, device=device, dtype=torch.float32)  # log_theta of 1 .. theta
        freqs = self.theta**exponents * math.pi / 2.0 * (grid * 2 - 1)  # (1, T, dim / 2)
        cos, sin = freqs.cos().repeat_interleave(2, dim=-1), freqs.sin().repeat_interleave(2, dim=-1)
        if self.dim % 2:
            cos = torch.cat([torch.ones_like(cos[..., :1]), cos], dim=-1)
            sin = torch.cat([torch.zeros_like(sin[..., :1]), sin], dim=-1)
        return cos, sin


class SwiGLU(nn.Module):
    """``w3(silu(a) * b)`` with ``a, b = w12(x).chunk(2)``: the official feed-forward (hidden = width)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.w12 = nn.Linear(width, 2 * width)
        self.w3 = nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:
        gate, value = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(gate) * value)


class EgoStatusEncoder(nn.Module):
    """Ego status ``(B, 8)`` -> ``(B, D)``: ``fc1`` (to 2D) -> GELU -> LayerNorm -> ``fc2`` (timm's ``Mlp`` names)."""

    def __init__(self, ego_dim: int, width: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(ego_dim, 2 * width)
        self.act = nn.GELU()
        self.norm = nn.LayerNorm(2 * width)
        self.fc2 = nn.Linear(2 * width, width)

    def forward(self, ego_status: Tensor) -> Tensor:
        return self.fc2(self.norm(self.act(self.fc1(ego_status))))


class OfficialActionBlock(nn.Module):
    """One action block: modulated self-attention with RoPE, plain cross-attention to one video block, SwiGLU."""

    def __init__(self, config: OfficialActionConfig) -> None:
        super().__init__()
        width = config.width
        self.norm1 = RMSNorm(width, eps=config.norm_eps, elementwise_affine=False)
        self.attn1 = ltx_attention(width, config.heads, config.head_dim, cross_attention_dim=None)
        self.norm2 = RMSNorm(width, eps=config.norm_eps, elementwise_affine=False)
        self.attn2 = ltx_attention(width, config.heads, config.head_dim, cross_attention_dim=config.video_width)
        self.ff = SwiGLU(width)
        self.scale_shift_table = nn.Parameter(torch.randn(6, width) / width**0.5)

    def forward(self, x: Tensor, video: Tensor, modulation: Tensor, rope: tuple[Tensor, Tensor]) -> Tensor:
        """``x`` ``(B, T, D)`` pose tokens, ``video`` ``(B, N, video_width)`` one video block's output,
        ``modulation`` ``(B, T, 6 D)``."""
        batch, tokens, width = x.shape
        values = self.scale_shift_table[None, None] + modulation.view(batch, tokens, 6, width)  # (B, T, 6, D)
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = values.unbind(dim=2)
        x = x + self.attn1(self.norm1(x) * (1 + scale_msa) + shift_msa, image_rotary_emb=rope) * gate_msa
        x = x + self.attn2(x, encoder_hidden_states=video)
        return x + self.ff(self.norm2(x) * (1 + scale_mlp) + shift_mlp) * gate_mlp


class OfficialActionExpert(nn.Module):
    """The released DriveLaW-Act expert: ``noise_pred`` ``(B, T, 3)`` for noised normalized poses.

    Its ``state_dict()`` keys are the official ``action_*`` names (``action_blocks.0.attn1.to_q.weight``, ...).
    """

    def __init__(self, config: OfficialActionConfig = OfficialActionConfig()) -> None:
        super().__init__()
        self.config = config
        width = config.width
        self.action_proj_in = nn.Linear(config.pose_dim, width)
        self.action_scale_shift_table = nn.Parameter(torch.randn(2, width) / width**0.5)
        self.action_time_embed = AdaLayerNormSingle(width, use_additional_conditions=False)
        self.action_ego_status_encoder = EgoStatusEncoder(config.ego_dim, width)
        self.action_state_film = nn.Sequential(nn.Linear(width, 2 * width), nn.SiLU(), nn.Linear(2 * width, 6 * width))
        self.action_rope = ActionRope(width, config.rope_base_length, config.rope_theta)
        self.action_blocks = nn.ModuleList(OfficialActionBlock(config) for _ in range(config.depth))
        self.action_norm_out = nn.LayerNorm(width, eps=1e-6, elementwise_affine=False)
        self.action_proj_out = nn.Linear(width, config.pose_dim)

    @property
    def blocks(self) -> nn.ModuleList:
        """The per-block units (what FSDP2 shards one by one)."""
        return self.action_blocks

    def forward(self, actions: Tensor, timesteps: Tensor, ego_status: Tensor, video_blocks: Sequence[Tensor]) -> Tensor:
        """Predict ``noise_pred``.

        Args:
            actions: noised normalized poses ``(B, T, 3)``.
            timesteps: ``(B, T)`` integer timesteps in [0, 1000] (``round(sigma x 1000)``).
            ego_status: ``(B, 8)`` vx, vy, ax, ay, command one-hot.
            video_blocks: the Video DiT's block outputs, one ``(B, N, video_width)`` per block.
        """
        if len(video_blocks) != len(self.action_blocks):
            raise ValueError(f"got {len(video_blocks)} video block outputs for {len(self.action_blocks)} action blocks")
        batch, tokens, _ = actions.shape
        width = self.config.width
        rope = self.action_rope(tokens, actions.device)
        x = self.action_proj_in(actions)  # (B, T, D)
        modulation, embedded = self.action_time_embed(timesteps.flatten(), batch_size=batch, hidden_dtype=x.dtype)
        modulation = modulation.view(batch, tokens, 6, width)  # (B, T, 6, D)
        embedded = embedded.view(batch, tokens, width)  # (B, T, D)
        ego = self.action_ego_status_encoder(ego_status.to(x.dtype))[:, None].expand(batch, tokens, width)  # (B, T, D)
        modulation = (self.action_state_film(ego).view(batch, tokens, 6, width) + modulation).reshape(batch, tokens, 6 * width)
        for block, video in zip(self.action_blocks, video_blocks):
            x = block(x, video, modulation, rope)
        shift, scale = (self.action_scale_shift_table[None, None] + embedded[:, :, None]).unbind(dim=2)  # 2 x (B, T, D)
        return self.action_proj_out(self.action_norm_out(x) * (1 + scale) + shift)  # (B, T, 3)


@torch.no_grad()
def official_sample(
    expert: OfficialActionExpert,
    ego_status: Tensor,
    video_blocks: Sequence[Tensor],
    noise: Tensor,
    steps: int = 10,
    clip: float | None = 1.0,
) -> Tensor:
    """The official planner's sampling in normalized space: ``(B, T, 3)`` in [-clip, clip].

    From ``noise`` ``(B, T, 3)``, ``steps`` Euler steps ``x <- x + (sigma_next - sigma) noise_pred`` on
    :func:`linear_quadratic_sigmas` (then 0), the expert fed the integer timesteps ``round(1000 sigma)``
    (as the official pipeline hands them to diffusers' ``FlowMatchEulerDiscreteScheduler``), in
    float32 between steps; then clamped to ``[-clip, clip]``.
    """
    sigmas = torch.cat([linear_quadratic_sigmas(steps), torch.zeros(1)]).to(noise.device)  # (steps + 1,)
    dtype = next(expert.parameters()).dtype
    actions = noise.float()
    batch, tokens, _ = actions.shape
    for index in range(steps):
        timestep = (sigmas[index] * 1000).round().long().expand(batch, tokens)
        noise_pred = expert(actions.to(dtype), timestep, ego_status, video_blocks).float()
        actions = actions + (sigmas[index + 1] - sigmas[index]) * noise_pred
    return actions if clip is None else actions.clamp(-clip, clip)


def official_plan(
    expert: OfficialActionExpert,
    ego_status: Tensor,
    video_blocks: Sequence[Tensor],
    noise: Tensor,
    steps: int = 10,
    clip: float | None = 1.0,
) -> Tensor:
    """The official plan: :func:`official_sample`, mapped back by :func:`official_denormalize` to
    poses ``(B, T, 3)`` (x, y in m, heading in rad)."""
    return official_denormalize(official_sample(expert, ego_status, video_blocks, noise, steps, clip))
