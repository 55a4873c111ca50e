"""The paper-scale models on one GPU: the Video DiT training step, generation speed (the paper's
Table 8 rows) and one plan's latency, in one printed table.

    python benchmarks/gpu.py                      # paper preset on the first CUDA device
    python benchmarks/gpu.py --device cpu --preset tiny --quick   # the same code at toy size

Rows:

- **training step**: the Video DiT (random paper-preset weights, float32 master weights, bf16
  autocast, SDPA attention, AdamW) on stage-2 latents of ``--train-size`` (1280x704x25: 4 latent
  frames of 22x40 tokens), batch ``--train-batch``. Tokens/s counts latent tokens; model FLOPs
  utilization (MFU) is ``6 N T + 12 L d T^2`` FLOPs per step (N transformer parameters, T tokens
  per sample, L blocks of width d; the text cross-attention is left out) against the bf16 matmul
  peak this script measures on the same device (an 8192^3 matmul loop). Peak memory is
  ``torch.cuda.max_memory_allocated``.
- **generation**: seconds per generated frame of a ``--frames`` clip (``--history`` conditioning
  frames) with ``--steps`` (30) Euler steps, VAE decode included, at 768x512, 1024x512 and
  1280x704, without and with noise reinjection (``NoiseReinjection``'s defaults); the VAE tiles
  frames above 512 pixels as ``configs/stage1.yaml`` / ``stage2.yaml`` set it (``vae_tiling``;
  ``--no-vae-tiling``: untiled).
- **plan**: one plan's latency at the stage-3 shapes (4 history frames at ``--plan-size``):
  the Video DiT features at denoise step 1 (one DiT pass) and 5 Action DiT Euler steps.

The frozen VAE and T5 run in bf16 on a GPU. Without a CUDA device (and ``--device cuda``) the script says so
and exits 0. Timings are medians of ``--repeats`` after one warm-up; compare them only with runs
on the same card.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:  # imported where used: without a GPU the script says so in a second, not after importing Lightning
    from drivelaw.lit.video import VideoWorldModel

PROMPT = "A dashboard camera view, moving at moderate speed with steady motion."


def size(text: str) -> tuple[int, ...]:
    """``1280x704`` -> (1280, 704); ``1280x704x25`` -> (1280, 704, 25)."""
    return tuple(int(part) for part in text.lower().split("x"))


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], object], device: torch.device, repeats: int) -> float:
    """Median seconds of ``fn()`` over ``repeats`` calls, after one warm-up call."""
    fn()
    synchronize(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def matmul_peak(device: torch.device, n: int, repeats: int) -> float:
    """Measured bf16 matmul FLOP/s of ``n x n`` by ``n x n``."""
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    a, b = (torch.randn(n, n, device=device, dtype=dtype) for _ in range(2))
    seconds = timed(lambda: [a @ b for _ in range(10)], device, repeats)
    return 10 * 2 * n**3 / seconds


def autocast(device: torch.device):
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda")


def freeze(device: torch.device, *modules: torch.nn.Module) -> None:
    """Frozen parts in bf16 on a GPU (autocast feeds them bf16); float32 on the CPU (no autocast)."""
    for module in modules:
        module.requires_grad_(False)
        if device.type == "cuda":
            module.to(torch.bfloat16)


def reset_memory(device: torch.device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def peak_gib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None


def check_clip_frames(option: str, frames: int, history: int | None = None) -> None:
    """Refuse a clip length the 8x-in-time VAE would cut (1 + 8k frames), or one without frames to generate."""
    if frames < 1 or (frames - 1) % 8:
        raise SystemExit(f"benchmarks/gpu.py: {option} {frames} is not 1 + 8k frames (the VAE is 8x in time and "
                         f"would cut it to {1 + (max(frames, 1) - 1) // 8 * 8}); use e.g. 17, 25 or 121")  # fmt: skip
    if history is not None and history >= frames:
        raise SystemExit(f"benchmarks/gpu.py: --history {history} leaves none of the {frames} frames to generate; lower it")


def video_model(preset: str, device: torch.device, steps: int, history: int, vae_tiling: bool) -> VideoWorldModel:
    from drivelaw.lit.video import VideoWorldModel

    with torch.device(device):  # random weights initialized on the device: seconds, not minutes
        model = VideoWorldModel(preset=preset, history_frames=history, sampling_steps=steps, vae_tiling=vae_tiling)
    freeze(device, model.vae, model.text)
    return model


def training_row(model: VideoWorldModel, args, device: torch.device, peak: float) -> dict:
    width, height, frames = size(args.train_size)
    vae = model.vae
    latent_shape = (args.train_batch, vae.latent_channels, vae.latent_frames(frames),
                    height // vae.spatial_compression, width // vae.spatial_compression)  # fmt: skip
    embeds, mask = model.text([PROMPT] * args.train_batch)
    batch = {"latents": torch.randn(latent_shape, device=device), "prompt_embeds": embeds.float(), "prompt_mask": mask,
             "fps": 8.0, "key": [f"bench-{i}" for i in range(args.train_batch)]}  # fmt: skip
    dit = model.dit
    dit.set_gradient_checkpointing(args.gradient_checkpointing)
    optimizer = torch.optim.AdamW(dit.parameters(), lr=1e-5, fused=device.type == "cuda")
    model.train()

    def step():
        with autocast(device):
            loss = model.flow_loss(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    reset_memory(device)
    seconds = timed(step, device, args.repeats)
    tokens = latent_shape[2] * latent_shape[3] * latent_shape[4]  # per sample
    config = dit.transformer.config
    blocks, width_d = config.num_layers, config.num_attention_heads * config.attention_head_dim
    params = sum(p.numel() for p in dit.parameters())
    flops = args.train_batch * (6 * params * tokens + 12 * blocks * width_d * tokens**2)
    optimizer.zero_grad(set_to_none=True)
    optimizer.state.clear()  # the AdamW moments: 2 x 4 bytes per parameter the generation rows need
    model.eval()
    return {"row": f"training step, {width}x{height}x{frames}, batch {args.train_batch}"
                   + (", checkpointed" if args.gradient_checkpointing else ""),
            "value": f"{args.train_batch * tokens / seconds:,.0f} tokens/s", "seconds": seconds,
            "mfu": flops / seconds / peak, "memory": peak_gib(device)}  # fmt: skip


def generation_rows(model: VideoWorldModel, args, device: torch.device) -> list[dict]:
    from drivelaw.callbacks import NoiseReinjection

    rows = []
    generated = args.frames - args.history
    for resolution in args.sample_sizes:
        width, height = size(resolution)
        batch = {"video": torch.rand(1, 3, args.frames, height, width, device=device) * 2 - 1,
                 "prompt": [PROMPT], "key": ["bench"], "fps": 8.0}  # fmt: skip
        for reinjection in (False, True):
            model.sampling_hooks.clear()
            if reinjection:
                NoiseReinjection().install(model)
            reset_memory(device)

            def generate(batch=batch):
                with autocast(device):
                    model.generate(batch, steps=args.steps, generator=torch.Generator(device).manual_seed(0))

            seconds = timed(generate, device, args.repeats)
            label = f"generation {width}x{height}, {args.steps} steps" + (", reinjection" if reinjection else "")
            rows.append({"row": label + (", tiled VAE" if args.vae_tiling and max(width, height) > 512 else ""),
                         "value": f"{seconds / generated:.3f} s/frame", "seconds": seconds, "mfu": None,
                         "memory": peak_gib(device)})  # fmt: skip
    model.sampling_hooks.clear()
    return rows


def plan_row(args, device: torch.device) -> dict:
    from drivelaw.lit.planner import ChainedPlanner

    width, height = size(args.plan_size)
    with torch.device(device):
        planner = ChainedPlanner(preset=args.preset, video_mode="frozen", denoise_step=1, sampling_steps=args.steps,
                                 action_steps=5, feature_norm=False)  # fmt: skip
    freeze(device, planner.features.vae, planner.features.text)
    planner.eval()
    planner.normalizer.fit(torch.randn(64, planner.action_dit.config.horizon, 3))
    planner.normalizer.to(device)
    ego_dim = planner.action_dit.config.context_dim
    batch = {"history": torch.rand(1, 3, 4, height, width, device=device) * 2 - 1, "prompt": [PROMPT],
             "ego_status": torch.zeros(1, ego_dim, device=device), "key": ["bench"]}  # fmt: skip
    reset_memory(device)

    def plan():
        with torch.no_grad(), autocast(device):
            planner.plan(batch)

    seconds = timed(plan, device, args.repeats)
    memory = peak_gib(device)
    return {"row": f"plan, {width}x{height} x 4 frames: DiT at step 1 + 5 action steps", "value": f"{seconds * 1000:.0f} ms",
            "seconds": seconds, "mfu": None, "memory": memory}  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--preset", default="paper", choices=["paper", "tiny"])
    parser.add_argument("--train-size", default="1280x704x25", help="stage-2 clip WxHxframes")
    parser.add_argument("--train-batch", type=int, default=1)
    parser.add_argument("--gradient-checkpointing", action="store_true")
    parser.add_argument("--sample-sizes", nargs="+", default=["768x512", "1024x512", "1280x704"])
    parser.add_argument("--frames", type=int, default=25, help="generated clip frames (8k+1)")
    parser.add_argument("--history", type=int, default=9, help="conditioning frames of the clip")
    parser.add_argument("--steps", type=int, default=30, help="Euler steps of generation and of the features' schedule")
    parser.add_argument("--plan-size", default="1024x512", help="stage-3 history frame WxH")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-vae-tiling", dest="vae_tiling", action="store_false",
                        help="decode generation rows untiled (the stage configs tile: vae_tiling: true)")  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="toy sizes and 2 steps (a smoke test of the script)")
    args = parser.parse_args()
    if args.quick:
        args.train_size, args.sample_sizes, args.plan_size = "128x64x17", ["128x64"], "128x64"
        args.frames, args.steps, args.repeats = 17, 2, 1
    check_clip_frames("--frames", args.frames, args.history)
    check_clip_frames("--train-size frames", size(args.train_size)[2])

    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("benchmarks/gpu.py: no CUDA device here; skipped (run it on a GPU machine)")
        return 0
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.manual_seed(0)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    peak = matmul_peak(device, 8192 if device.type == "cuda" and not args.quick else 512, args.repeats)

    model = video_model(args.preset, device, args.steps, args.history, args.vae_tiling)
    rows = [training_row(model, args, device, peak)]
    rows += generation_rows(model, args, device)
    del model
    reset_memory(device)
    rows.append(plan_row(args, device))

    print(f"\n{args.preset} preset on {name}; measured matmul peak {peak / 1e12:.1f} TFLOP/s "
          f"({'bf16' if device.type == 'cuda' else 'fp32'}); median of {args.repeats}")
    print(f"| {'measurement':<62} | {'result':>18} | {'s':>8} | {'MFU':>6} | {'peak GiB':>8} |")
    print(f"|{'-' * 64}|{'-' * 19}:|{'-' * 9}:|{'-' * 7}:|{'-' * 9}:|")
    for row in rows:
        mfu = f"{row['mfu']:.1%}" if row["mfu"] is not None else "-"
        memory = f"{row['memory']:.1f}" if row["memory"] is not None else "-"
        print(f"| {row['row']:<62} | {row['value']:>18} | {row['seconds']:8.3f} | {mfu:>6} | {memory:>8} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
