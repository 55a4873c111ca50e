"""Metric states reduce across processes: two gloo ranks on 127.0.0.1, each updating half the data,
give the same synced result as one process seeing all of it."""

import socket

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from drivelaw.metrics.frechet_metric import FrechetFeatureMetric
from drivelaw.metrics.planning import CollisionRate, PDMSLocal, PlanningL2

SCENES, STEPS, FEATURES = 7, 8, 5  # odd counts: ranks hold 4 and 3 scenes (21 and 20 real rows), so a mean of per-rank means would differ
ROAD = {"drivable_area": [np.array([[-10, -6], [80, -6], [80, 6], [-10, 6]], np.float32)], "lane_centerlines": []}


def make_data() -> dict:
    generator = torch.Generator().manual_seed(0)
    times = torch.arange(1, STEPS + 1, dtype=torch.float64) * 0.5
    target = torch.stack([10 * times, torch.zeros_like(times), torch.zeros_like(times)], -1).repeat(SCENES, 1, 1)
    trajectory = target + 0.8 * torch.randn(SCENES, STEPS, 3, generator=generator, dtype=torch.float64)
    trajectory[..., 2] *= 0.1
    agents = torch.zeros(SCENES, STEPS + 1, 2, 8, dtype=torch.float64)
    agents[..., 0] = 1.0
    agents[..., 1] = 5 + 40 * torch.rand(SCENES, 1, 2, generator=generator, dtype=torch.float64)
    agents[..., 2] = 3 * torch.randn(SCENES, 1, 2, generator=generator, dtype=torch.float64)
    agents[..., 4], agents[..., 5] = 4.0, 2.0
    return {
        "trajectory": trajectory,
        "target": target,
        "agents": agents,
        "maps": [ROAD] * SCENES,
        "velocity": torch.tensor([[10.0, 0.0]]).repeat(SCENES, 1),
        "real": torch.randn(41, FEATURES, generator=generator, dtype=torch.float64),
        "fake": torch.randn(30, FEATURES, generator=generator, dtype=torch.float64) * 1.5 + 0.5,
    }


def evaluate(data: dict, rank: int, world: int) -> dict:
    """Each rank takes every ``world``-th item from ``rank``; returns the (synced) results."""
    take = slice(rank, None, world)
    l2, collision, pdms = PlanningL2(), CollisionRate(), PDMSLocal()
    frechet = FrechetFeatureMetric(nn.Identity(), FEATURES, verbose=False)
    l2.update(data["trajectory"][take], data["target"][take])
    collision.update(data["trajectory"][take], data["agents"][take], target=data["target"][take])
    pdms.update(data["trajectory"][take], data["target"][take], data["agents"][take], data["maps"][take], data["velocity"][take])
    frechet.update(data["real"][take], real=True)
    frechet.update(data["fake"][take], real=False)
    out = {f"l2/{k}": float(v) for k, v in l2.compute().items()}
    out |= {f"collision/{k}": float(v) for k, v in collision.compute().items()}
    out |= {k: float(v) for k, v in pdms.compute().items()}
    out["frechet"] = frechet.compute()
    out["local_real_samples"] = frechet.real_stats.num_samples  # compute() restores the local states
    return out


def worker(rank: int, world: int, port: int, results: dict) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        results[rank] = evaluate(make_data(), rank, world)
    finally:
        dist.destroy_process_group()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_two_processes_match_one():
    single = evaluate(make_data(), rank=0, world=1)
    assert single.pop("local_real_samples") == 41 and 0 < single["pdms_local/score"] < 1
    with mp.Manager() as manager:
        results = manager.dict()
        mp.spawn(worker, args=(2, free_port(), results), nprocs=2, join=True)
        synced = dict(results)
    for rank, local in ((0, 21), (1, 20)):
        assert synced[rank].pop("local_real_samples") == local
        assert synced[rank] == pytest.approx(single, rel=1e-9, abs=1e-12)
