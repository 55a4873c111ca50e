import os
import sys
from pathlib import Path

# Nothing in the tests may wait for a W&B login or reach a model hub.
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

# Synthetic shards and the `vae: synthetic` VAE are cached across test sessions here (a fresh
# clone trains the VAE once), never in the user's own cache.
os.environ.setdefault("DRIVELAW_CACHE", str(Path(__file__).parents[1] / ".pytest_cache" / "drivelaw"))

sys.path.insert(0, str(Path(__file__).parent))


# Under pytest-xdist (the suite runs on 2 workers, see pyproject.toml) each worker and the processes
# it starts (notebook kernels, `drivelaw` and torchrun subprocesses) get the worker's share of the
# cores: a process with more torch threads than that spins on cores the other worker needs.
_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _workers > 1:
    _share = max(1, len(os.sched_getaffinity(0)) // _workers)
    os.environ["OMP_NUM_THREADS"] = str(_share)
    import torch

    torch.set_num_threads(_share)

LONGEST_FIRST = ("test_tiny_chain_slow.py", "test_resume.py", "test_synth_world.py", "test_distributed.py",
                 "test_notebooks.py", "test_sweeps.py", "test_api.py")
"""Modules in the order workers take them (`--dist loadfile --no-loadscope-reorder`), ahead of the
rest: the README main job's module (9 of the suite's 22 CPU minutes) first. xdist hands a worker
its next module as soon as two or fewer of its tests are pending, so the chain's worker gets the
third module at once and waits minutes to start it: a short one goes there, and the other worker
takes the next long ones."""


def pytest_collection_modifyitems(config, items):
    rank = {name: index for index, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


_figures: list[str] = []


def pytest_runtest_logreport(report):
    """Gathers the figures tests record with `record_property("figure", text)`; xdist hands the
    workers' reports to this process, where a test's own print would be lost."""
    if report.when == "teardown":
        _figures.extend(f"{report.nodeid}: {value}" for name, value in report.user_properties if name == "figure")


def pytest_terminal_summary(terminalreporter):
    if _figures:
        terminalreporter.section("figures")
        for line in _figures:
            terminalreporter.write_line(line)
