"""Run by ``torch.distributed.run`` from test_distributed.py: the tiny Video DiT and Action DiT trained
a few steps sharded by :func:`drivelaw.distributed.parallelize` (each rank half of a fixed global batch)
and, on every rank, unsharded on the whole batch; writes ``OUT/<case>-rank<r>.json`` with both loss lists.
Then the sharded build: ranks but 0 build the Video DiT on the meta device and get rank 0's weights
(``OUT/meta-rank<r>.json``). Last, what the timestep embeddings of DiTs sharded with bf16
parameters receive (``OUT/timestep-rank<r>.json``)."""

import copy
import json
import os
import sys
from pathlib import Path

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.distributed.device_mesh import init_device_mesh

from drivelaw.distributed import (
    ParallelConfig,
    load_from_rank0,
    parallelize,
    sharded_build,
    sharded_init_device,
)
from drivelaw.lit.vae import vae_fsdp_units
from drivelaw.models.action_dit import build_action_dit
from drivelaw.models.build import build_dit, build_video_models
from drivelaw.models.presets import video_preset

STEPS, BATCH = 3, 4


def video_case(generator):
    model = build_dit(video_preset("tiny"))
    latents = torch.randn(BATCH, 64, 2, 2, 4, generator=generator)
    sigma = torch.rand(BATCH, 2, 2, 4, generator=generator)
    embeds = torch.randn(BATCH, 6, 32, generator=generator)
    target = torch.randn(BATCH, 64, 2, 2, 4, generator=generator)
    mask = torch.ones(BATCH, 6)

    def loss(m, rows):
        return F.mse_loss(m(latents[rows], sigma[rows], embeds[rows], mask[rows], 8.0), target[rows])

    return model, loss, None


def action_case(generator):
    model = build_action_dit("tiny")
    a_t = torch.randn(BATCH, 8, 3, generator=generator)
    t = torch.rand(BATCH, generator=generator)
    ego = torch.randn(BATCH, 8, generator=generator)
    features = [torch.randn(BATCH, 5, 64, generator=generator) for _ in range(4)]
    target = torch.randn(BATCH, 8, 3, generator=generator)

    def loss(m, rows):
        return F.mse_loss(m(a_t[rows], t[rows], ego[rows], [f[rows] for f in features]), target[rows])

    def plan(m, rows):
        with torch.no_grad():
            projected = m.project_features([f[rows] for f in features])
            return m(a_t[rows], t[rows], ego[rows], projected=projected)

    return model, loss, plan


def train(model, loss, rows, reduce):
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(STEPS):
        value = loss(model, rows)
        value.backward()
        optimizer.step()
        optimizer.zero_grad()
        losses.append(reduce(value.detach()).item())
    return losses


CASES = {"video": (video_case, True), "action": (action_case, False)}
"""Each case: its model and whether it trains with activation checkpointing."""


def run_case(case: str, rank: int, world: int) -> dict:
    torch.manual_seed(0)
    build, checkpointing = CASES[case]
    model, loss, plan = build(torch.Generator().manual_seed(1))
    reference_model = copy.deepcopy(model)
    reference = train(reference_model, loss, slice(None), lambda v: v)

    mesh = init_device_mesh("cpu", (world,))
    parallelize(model, model.blocks, mesh, ParallelConfig(param_dtype="float32", activation_checkpointing=checkpointing))
    share = BATCH // world

    def global_mean(value):
        dist.all_reduce(value)
        return value / world

    rows = slice(rank * share, (rank + 1) * share)
    sharded = train(model, loss, rows, global_mean)
    local = sum(p.to_local().numel() for p in model.parameters())  # this rank's shards
    full = sum(p.numel() for p in model.parameters())
    planned = None
    if plan is not None:  # a plan's path: keys and values projected once (an FSDP forward method), then the blocks
        planned = [plan(m, rows).tolist() for m in (reference_model, model)]
    return {"rank": rank, "reference": reference, "sharded": sharded, "local_params": local, "params": full, "planned": planned}


def meta_case(rank: int, world: int) -> dict:
    """Rank 0's Video DiT (seed 0) against what every rank holds after the sharded build."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    reference = build_video_models("tiny", seed=0).dit.state_dict()
    with sharded_build():
        device = sharded_init_device()
        models = build_video_models("tiny", seed=3, dit_device=device)  # another seed: only rank 0's weights may count
    built_on_meta = all(p.is_meta for p in models.dit.parameters())
    if rank == 0:  # rank 0 stands for a rank-0 build of seed 0
        models.dit.load_state_dict(reference)
    full_state = models.dit.state_dict() if rank == 0 else {}
    parallelize(models.dit, models.dit.blocks, init_device_mesh("cpu", (world,)), ParallelConfig(param_dtype="float32"))
    load_from_rank0(models.dit, full_state, torch.device("cpu"))
    loaded = get_model_state_dict(models.dit, options=StateDictOptions(full_state_dict=True))
    equal = sorted(loaded) == sorted(reference) and all(torch.equal(loaded[k], reference[k]) for k in reference)
    return {"rank": rank, "device": str(device), "built_on_meta": built_on_meta, "equal_to_rank0": equal}


def timestep_case(world: int) -> dict:
    """What the tiny Video DiT's and Action DiT's timestep embeddings receive when sharded with bf16
    parameters: noise levels that bf16 would round (0.9983 -> 1.0), one forward and backward each."""
    torch.manual_seed(0)
    mesh = init_device_mesh("cpu", (world,))
    seen = {}
    sigma = torch.tensor([1.0, 0.9983, 0.9967, 0.995])  # one per latent frame
    video = build_dit(video_preset("tiny"))
    video.transformer.time_embed.emb.time_proj.register_forward_pre_hook(lambda m, args: seen.update(video=args[0]))
    parallelize(video, video.blocks, mesh, ParallelConfig(param_dtype="bfloat16"))
    out = video(torch.randn(1, 64, 4, 1, 2), sigma[None, :, None, None].expand(1, 4, 1, 2), torch.randn(1, 6, 32), torch.ones(1, 6), 8.0)
    out.float().square().mean().backward()
    action = build_action_dit("tiny")
    action.time_embedder.register_forward_pre_hook(lambda m, args: seen.update(action=args[0]))
    parallelize(action, action.blocks, mesh, ParallelConfig(param_dtype="bfloat16"))
    planned = action(torch.randn(4, 8, 3), sigma, torch.randn(4, 8), [torch.randn(4, 5, 64) for _ in range(4)])
    planned.float().square().mean().backward()
    return {"sigma": sigma.tolist(), "output_dtypes": [str(out.dtype), str(planned.dtype)],
            **{name: {"dtype": str(t.dtype), "values": t.detach().flatten().tolist()} for name, t in seen.items()}}  # fmt: skip


def vae_timestep_case(world: int) -> dict:
    """The tiny VAE sharded with bf16 parameters and activation checkpointing as stage 0 shards it
    (``vae_fsdp_units``): what each decoder timestep embedding receives for decode timesteps that bf16
    would round (0.1987 -> 198 after the x1000), one decode and backward."""
    from diffusers import AutoencoderKLLTXVideo

    torch.manual_seed(0)
    mesh = init_device_mesh("cpu", (world,))
    vae = AutoencoderKLLTXVideo(**video_preset("tiny").vae)
    vae.enable_gradient_checkpointing()
    seen = {}
    for name, module in vae.decoder.named_modules():
        if name.endswith("time_proj"):  # the sinusoidal projection of (temb x 1000), in the root and in every up block
            module.register_forward_pre_hook(lambda m, args, name=name: seen.update({name: args[0]}))
    for module, blocks in vae_fsdp_units(vae):
        parallelize(module, blocks, mesh, ParallelConfig(param_dtype="bfloat16", activation_checkpointing=True))
    temb = torch.tensor([0.0123, 0.1987])
    out = vae.decode(torch.randn(2, 64, 1, 1, 2), temb=temb).sample
    out.float().square().mean().backward()
    return {"temb": temb.tolist(), "output_dtype": str(out.dtype),
            "seen": {name: {"dtype": str(t.dtype), "values": t.tolist()} for name, t in seen.items()}}  # fmt: skip


def main() -> None:
    out = Path(sys.argv[1])
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    for case in CASES:
        (out / f"{case}-rank{rank}.json").write_text(json.dumps(run_case(case, rank, world)))
    (out / f"meta-rank{rank}.json").write_text(json.dumps(meta_case(rank, world)))
    (out / f"timestep-rank{rank}.json").write_text(json.dumps(timestep_case(world)))
    (out / f"vae-timestep-rank{rank}.json").write_text(json.dumps(vae_timestep_case(world)))
    # Both ranks done before either tears gloo down: a rank that exits while its peer still has work
    # in flight aborted once ("terminate called without an active exception", exit -6) under load.
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
