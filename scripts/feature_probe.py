"""Do cached planner features say anything about the future that ego status does not?

A linear probe, before any planner is trained: ridge regressions of the 8 future (x, y) poses on

- ego status alone (velocity, acceleration, command, speed and their command interactions), and
- the same plus the features, mean-pooled over the tokens of each level (L x D numbers),

fitted on the train shards and scored on the test shards (another seed / split), L2 at 3 s in m,
overall and on the examples with / without an event in their future (synthetic clips). Features
that carry the scene lower the second row below the first; features that do not leave it equal
or worse. Both kinds of shards come from ``drivelaw cache-features`` (``--anchors all`` for train).

    python scripts/feature_probe.py --train 'features/train-features-*.tar' \\
        --test 'features/test-features-*.tar' [--alphas 1 10 100]
"""

from __future__ import annotations

import argparse
import glob

import torch

from drivelaw.data.features import FeatureDataModule


def ego_basis(ego_status: torch.Tensor) -> torch.Tensor:
    """``(N, 8)`` ego status -> ``(N, 30)``: itself, speed, speed^2 and command x (v, a, speed)."""
    velocity, acceleration, command = ego_status[:, :2], ego_status[:, 2:4], ego_status[:, 4:]
    speed = velocity.norm(dim=1, keepdim=True)
    motion = torch.cat([velocity, acceleration, speed], 1)  # (N, 5)
    return torch.cat([ego_status, speed, speed**2, (command[:, :, None] * motion[:, None]).flatten(1)], 1)


def read_split(patterns: list[str], batch_size: int) -> dict:
    """Every sample of the shards: ``ego`` (N, 8), ``trajectory`` (N, H, 3), ``pooled`` (N, L*D), ``events``."""
    urls = sorted(url for pattern in patterns for url in glob.glob(pattern))
    if not urls:
        raise SystemExit(f"feature_probe: no shard matches {patterns}")
    data = FeatureDataModule(train_shards=urls, batch_size=batch_size, num_workers=0, predict_split="train")
    data.setup("predict")
    rows: dict[str, list] = {"ego": [], "trajectory": [], "pooled": [], "events": []}
    for batch in data.predict_dataloader():
        rows["ego"].append(batch["ego_status"].float())
        rows["trajectory"].append(batch["trajectory"].float())
        rows["pooled"].append(torch.cat([level.float().mean(1) for level in batch["features"]], 1))
        rows["events"] += list(batch.get("events", [""] * len(batch["key"])))
    return {name: value if name == "events" else torch.cat(value) for name, value in rows.items()}


def ridge_l2_3s(train_x: torch.Tensor, train_y: torch.Tensor, test_x: torch.Tensor, test_y: torch.Tensor, alpha: float) -> torch.Tensor:
    """Per-example L2 (m) at 3 s (pose 6 of 8) of a ridge fit on standardized inputs (bias unpenalized)."""
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    design = torch.cat([(train_x - mean) / std, torch.ones(len(train_x), 1)], 1).double()
    test_design = torch.cat([(test_x - mean) / std, torch.ones(len(test_x), 1)], 1).double()
    penalty = alpha * torch.eye(design.shape[1], dtype=torch.float64)
    penalty[-1, -1] = 0
    weights = torch.linalg.solve(design.T @ design + penalty, design.T @ train_y.flatten(1).double())
    prediction = (test_design @ weights).float().view_as(test_y)
    return (prediction[:, 5] - test_y[:, 5]).norm(dim=-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", nargs="+", required=True, help="train feature shard patterns")
    parser.add_argument("--test", nargs="+", required=True, help="test feature shard patterns (another seed or split)")
    parser.add_argument("--alphas", nargs="+", type=float, default=[1.0, 10.0, 100.0])
    parser.add_argument("--batch-size", type=int, default=64)
    args = parser.parse_args()
    train, test = read_split(args.train, args.batch_size), read_split(args.test, args.batch_size)
    eyes = torch.tensor([bool(e) for e in test["events"]])
    print(f"train {len(train['ego'])} examples, test {len(test['ego'])} ({int(eyes.sum())} with an event in their future)")
    print(f"{'ridge inputs':<28} {'alpha':>7} {'L2@3s':>7} {'eyes':>7} {'rest':>7}")
    train_y, test_y = train["trajectory"][..., :2], test["trajectory"][..., :2]
    for name, extra in (("ego status", False), ("ego status + features", True)):
        train_x, test_x = ego_basis(train["ego"]), ego_basis(test["ego"])
        if extra:
            train_x, test_x = torch.cat([train_x, train["pooled"]], 1), torch.cat([test_x, test["pooled"]], 1)
        for alpha in args.alphas:
            error = ridge_l2_3s(train_x, train_y, test_x, test_y, alpha)
            subsets = [error[eyes].mean().item() if eyes.any() else float("nan"), error[~eyes].mean().item() if (~eyes).any() else float("nan")]
            print(f"{name:<28} {alpha:7g} {error.mean().item():7.2f} {subsets[0]:7.2f} {subsets[1]:7.2f}")


if __name__ == "__main__":
    main()
