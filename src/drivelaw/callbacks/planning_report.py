"""``drivelaw test`` report of a planner: paper-style planning tables, logged and written as JSON.

:class:`PlanningMetricsReport` (stage 3 and the baselines): open-loop L2 and collision rate at
1/2/3 s under the ST-P3 and UniAD protocols (the paper's Table 3 layout) and the "PDMS-style
(local, not NAVSIM)" sub-scores NC DAC TTC C EP and score (Table 2's columns). The official NAVSIM
PDMS goes through ``drivelaw.integrations.navsim``. When the module's test step returns
``variants`` (plans with deranged / zeroed features, zeroed ego status), it also reports feature
reliance: the paired per-sample differences ``variant - plan`` with standard errors
(:mod:`drivelaw.metrics.planning.reliance`). Batches that say which events lie in each example's
future (``events``, synthetic clips) also get L2 per event kind and for the "eyes needed" subset
(examples with any event) against the rest.

Every metric is a torchmetrics ``Metric`` with sum states, so the numbers of a multi-process test
are those of the union of all ranks' samples (padding rows, which even the ranks' step counts, are
left out: :mod:`drivelaw.data.padding`); rank zero prints and writes
``<default_root_dir>/test_metrics.json`` (or ``output``, section ``planning``). Planning metrics
are fractions in the JSON and percent in the printed tables, as in the paper.
"""

from __future__ import annotations

import warnings
from functools import partial
from typing import Any, Literal

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback
from torch import nn
from torchmetrics import SumMetric

from drivelaw.callbacks.report_file import write_report
from drivelaw.data.padding import real_rows, real_values, take_rows
from drivelaw.data.pipeline import gathered
from drivelaw.data.synth.events import EVENT_KINDS
from drivelaw.metrics.planning import CollisionRate, PDMSLocal, PlanningL2
from drivelaw.metrics.planning.geometry import EgoShape
from drivelaw.metrics.planning.map_geometry import MapGeometry
from drivelaw.metrics.planning.protocols import HORIZONS_S, horizon_name
from drivelaw.metrics.planning.reliance import VARIANTS, PairedDifference, per_sample_values

RELIANCE_COLUMNS = (("l2_uniad_1s", "L2 1s"), ("l2_uniad_2s", "L2 2s"), ("l2_uniad_3s", "L2 3s"),
                    ("l2_stp3_3s", "L2 avg3s"), ("collision_any_3s", "Coll 3s"), ("pdms_local", "PDMS"))  # fmt: skip
"""Per-sample quantities of the reliance table: UniAD L2 at 1/2/3 s, ST-P3 L2 at 3 s, collision by 3 s, local PDMS."""
SUBSETS = ("eyes_needed", "no_event", *EVENT_KINDS)
"""Example subsets with their own L2: any event in the future, none, and each event kind."""

PROTOCOL_NAMES = {"stp3": "ST-P3 (mean up to t)", "uniad": "UniAD (value at t)"}
PDMS_COLUMNS = (("nc", "NC"), ("dac", "DAC"), ("ttc", "TTC"), ("comfort", "C"), ("ep", "EP"), ("score", "PDMS"))


def plan_of(outputs: Any, pl_module: L.LightningModule, batch: dict) -> torch.Tensor | None:
    """The step's ``outputs["plan"]`` ``(B, F, 3)``, else the module's ``plan(batch)`` (baselines)."""
    if isinstance(outputs, dict) and outputs.get("plan") is not None:
        return outputs["plan"]
    plan = getattr(pl_module, "plan", None)
    return plan(batch) if callable(plan) else None


def _cell(value: float | None, scale: float = 1.0, width: int = 7) -> str:
    return f"{'-':>{width}}" if value is None else f"{value * scale:>{width}.2f}"


class PlanningMetricsReport(Callback):
    def __init__(
        self,
        output: str | None = None,
        step_s: float = 0.5,
        ego_length: float = 4.084,
        ego_width: float = 1.85,
        ego_pose_to_center: float = 0.0,
        pdms_local: bool = True,
        collision_ego_heading: Literal["anchor", "plan"] = "anchor",
        exclude_gt_collisions: bool = True,
    ) -> None:
        """
        Args:
            output: JSON report path (default ``<trainer.default_root_dir>/test_metrics.json``).
            step_s: Time between planned poses (s); the horizons 1/2/3 s must be pose times.
            ego_length: Ego box length (m) for collisions and the PDMS-style score of batches
                without a per-sample ``ego_shape`` (planning-view batches carry each clip's own:
                NAVSIM's Pacifica for NAVSIM / nuPlan, the nuScenes box for nuScenes).
            ego_width: Ego box width (m), for batches without ``ego_shape``.
            ego_pose_to_center: Pose to box centre along the heading (m; 0: centred pose), for
                batches without ``ego_shape``.
            pdms_local: Also score the PDMS-style (local, not NAVSIM) sub-scores (needs map and agents).
            collision_ego_heading: Open-loop collision: ``anchor`` keeps the ego footprint at the
                anchor's heading and only moves it to each planned (x, y), as the ST-P3 / UniAD /
                VAD code does; ``plan`` turns it with the planned heading (not comparable with
                published tables). The PDMS-style NC always turns it.
            exclude_gt_collisions: Open-loop collision: steps at which the ground-truth ego box
                already overlaps an agent do not count (ST-P3 / UniAD / VAD).
        """
        super().__init__()
        self.output, self.pdms_local = output, pdms_local
        ego = {"ego_length": ego_length, "ego_width": ego_width, "ego_pose_to_center": ego_pose_to_center}
        collision = CollisionRate(
            step_s=step_s, ego_heading=collision_ego_heading, exclude_gt_collisions=exclude_gt_collisions, **ego
        )
        metrics = {"l2": PlanningL2(step_s=step_s), "collision": collision}
        if pdms_local:
            metrics["pdms"] = PDMSLocal(step_s=step_s, **ego)
        self.metrics = nn.ModuleDict({**metrics, "scenes": SumMetric()})
        self.step_s, self.ego = step_s, EgoShape(ego_length, ego_width, ego_pose_to_center)
        names = [name for name, _ in RELIANCE_COLUMNS]
        self.reliance = nn.ModuleDict({variant: PairedDifference(names) for variant in VARIANTS})
        self.subsets = nn.ModuleDict({name: PlanningL2(step_s=step_s) for name in SUBSETS})
        self.subset_samples = nn.ModuleDict({name: SumMetric() for name in SUBSETS})
        self.updated: set[str] = set()
        self.reliance_updated: set[str] = set()
        self.subsets_seen = False

    def on_test_start(self, trainer, pl_module) -> None:
        view = getattr(getattr(trainer, "datamodule", None), "planning_view", None)
        if isinstance(view, dict) and view.get("future_rate_hz") and abs(1.0 / view["future_rate_hz"] - self.step_s) > 1e-6:
            # Horizons are pose indices round(t / step_s) - 1: a wrong step_s labels 0.5 s errors "1 s".
            raise ValueError(
                f"PlanningMetricsReport step_s={self.step_s} s but the data's poses come every "
                f"{1.0 / view['future_rate_hz']:g} s (future_rate_hz {view['future_rate_hz']:g}); set step_s to match"
            )
        self.metrics.to(pl_module.device)
        self.reliance.to(pl_module.device)
        self.subsets.to(pl_module.device)
        self.subset_samples.to(pl_module.device)
        for metric in [*self.metrics.values(), *self.reliance.values(), *self.subsets.values(), *self.subset_samples.values()]:
            metric.reset()
        self.updated, self.reliance_updated, self.subsets_seen = set(), set(), False

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        if "trajectory" not in batch:
            return
        plan = plan_of(outputs, pl_module, batch)  # of the whole batch: a module's plan runs on every rank alike
        if plan is None:
            return
        variants = outputs.get("variants") if isinstance(outputs, dict) else None
        rows = real_rows(batch)
        if rows is not None:  # several ranks: score the real rows only (drivelaw.data.padding)
            if not bool(rows.any()):
                return
            variants = variants or {}
            plan, *variant_plans = real_values(batch, plan, *variants.values())
            variants, batch = dict(zip(variants, variant_plans)), take_rows(batch, rows)
        plan, target = plan.detach().float(), batch["trajectory"].float()
        self.metrics["l2"].update(plan, target)
        self.metrics["scenes"].update(float(plan.shape[0]))
        self.updated.add("l2")
        ego_shape = batch.get("ego_shape")  # (B, 3) per-sample boxes; None: the configured box
        if "agents" in batch:
            self.metrics["collision"].update(plan, batch["agents"], ego_shape, target)
            self.updated.add("collision")
        if self.pdms_local and all(name in batch for name in ("agents", "map", "velocity")):
            # Built once for the plan and every reliance variant: the union is most of a map's scoring.
            batch = {**batch, "map": [MapGeometry.of(map_data) for map_data in batch["map"]]}
            self.metrics["pdms"].update(plan, target, batch["agents"], batch["map"], batch["velocity"], ego_shape)
            self.updated.add("pdms")
        if variants:
            self.update_reliance(plan, variants, batch)
        if "events" in batch:
            self.update_subsets(plan, target, batch["events"])

    def update_subsets(self, plan: torch.Tensor, target: torch.Tensor, events: list[str]) -> None:
        """L2 per event kind, for the eyes-needed examples (any event in the future) and the rest."""
        kinds = [set(filter(None, str(value).split(","))) for value in events]
        masks = {"eyes_needed": [bool(k) for k in kinds], "no_event": [not k for k in kinds]}
        masks.update({kind: [kind in k for k in kinds] for kind in EVENT_KINDS})
        for name, mask in masks.items():
            rows = torch.tensor(mask, device=plan.device)
            self.subset_samples[name].update(rows.sum().float())
            if rows.any():
                self.subsets[name].update(plan[rows], target[rows])
        self.subsets_seen = True

    def update_reliance(self, plan: torch.Tensor, variants: dict[str, torch.Tensor], batch: dict) -> None:
        pdms = self.metrics["pdms"] if self.pdms_local else None
        collision = self.metrics["collision"]  # the reliance columns count collisions as the main table does
        score = partial(per_sample_values, batch=batch, step_s=self.step_s, ego=self.ego, pdms=pdms,
                        ego_heading=collision.ego_heading, exclude_gt_collisions=collision.exclude_gt_collisions)  # fmt: skip
        base = score(plan)
        for variant, variant_plan in variants.items():
            if variant not in self.reliance:
                continue
            values = score(variant_plan.detach().float())
            self.reliance[variant].update({name: values[name] - base[name] for name in base})
            self.reliance_updated.add(variant)

    def compute(self) -> dict[str, float]:
        """Flat ``{name: value}`` of every metric that saw data (fractions and metres)."""
        values: dict[str, float] = {}
        for name in sorted(self.updated):
            for key, value in self.metrics[name].compute().items():
                values[key] = float(value)
        values["scenes"] = float(self.metrics["scenes"].compute())
        return values

    def compute_subsets(self) -> dict[str, dict[str, float]]:
        """``{subset: {"l2_uniad_3s": .., ..., "samples": n}}`` for the event subsets with samples
        (every subset is computed on every rank, so the reduction across ranks never waits)."""
        if not self.subsets_seen:
            return {}
        out = {}
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*compute.*before.*update.*")
            for name in SUBSETS:
                samples = int(self.subset_samples[name].compute())
                values = {key: float(value) for key, value in self.subsets[name].compute().items()}
                if samples:
                    out[name] = {**values, "samples": samples}
        return out

    def compute_reliance(self) -> dict[str, dict[str, dict[str, float]]]:
        """``{variant: {quantity: {"mean", "se", "n"}}}`` of the paired differences ``variant - plan``."""
        return {v: self.reliance[v].compute() for v in VARIANTS if v in self.reliance_updated}

    def on_test_epoch_end(self, trainer, pl_module) -> None:
        if not self.updated:
            if trainer.is_global_zero:
                print("PlanningMetricsReport: no test batch had a trajectory and a plan; nothing to report", flush=True)
            return
        # Every rank computes (a collective) the metrics any rank updated: a rank whose batches had
        # no agents, or only one-row batches (no reliance variants), must not leave the others waiting.
        self.updated = set().union(*gathered(self.updated))
        self.reliance_updated = set().union(*gathered(self.reliance_updated))
        values = self.compute()
        reliance = self.compute_reliance()
        for variant, quantities in reliance.items():
            for name, stats in quantities.items():
                values[f"reliance/{variant}/{name}"] = stats["mean"]
                values[f"reliance/{variant}/{name}_se"] = stats["se"]
        pl_module.log_dict({f"test/{k}": v for k, v in values.items()}, sync_dist=False)
        subsets = self.compute_subsets()
        for name, subset in subsets.items():
            values[f"events/{name}/l2_uniad_3s"] = subset.get("l2_uniad_3s", float("nan"))
        if trainer.is_global_zero:
            payload = self.payload(values, reliance, subsets)
            noise_scale = getattr(getattr(pl_module, "hparams", None), "action_noise_scale", None)
            if noise_scale is not None:
                payload["plans"] = {"action_noise_scale": float(noise_scale),
                                    "kind": "sampled" if noise_scale == 1 else "deterministic" if noise_scale == 0 else "tempered"}
                print(f"plans: {payload['plans']['kind']} (action_noise_scale {noise_scale:g})", flush=True)
            sigma = pl_module.feature_sigma() if callable(getattr(pl_module, "feature_sigma", None)) else None
            if sigma is not None:  # the denoise step's noise level: what tells the denoise-step rows apart
                denoise_step = int(pl_module.features.denoise_step)
                payload["feature_source"] = {"denoise_step": denoise_step, "sampling_steps": int(pl_module.features.sampling_steps),
                                             "feature_sigma": float(sigma)}
                print(f"feature source: Video DiT features at denoise step {denoise_step}/{pl_module.features.sampling_steps}, "
                      f"sigma {sigma:.4g}", flush=True)
            if getattr(pl_module, "random_feature_weights", False):
                payload["feature_source"] = {**payload.get("feature_source", {}), "representation": pl_module.hparams.representation,
                                             "random_weights": True}
                print(f"feature source: {pl_module.hparams.representation} features from RANDOM weights (no pretrained "
                      "folder): this row measures a random projection of the frames", flush=True)  # fmt: skip
            print(self.tables(payload), flush=True)
            path = write_report(trainer, self.output, "planning", payload)
            print(f"planning metrics written to {path}", flush=True)

    # -- report ---------------------------------------------------------------------------------

    @staticmethod
    def payload(values: dict[str, float], reliance: dict | None = None, subsets: dict | None = None) -> dict:
        horizons = [horizon_name(h) for h in HORIZONS_S] + ["avg"]
        open_loop = {"scenes": int(values.get("scenes", 0)), "units": "L2 in metres, collision as a fraction of scenes"}
        for protocol in ("stp3", "uniad", "any"):
            entry = {"name": PROTOCOL_NAMES.get(protocol, "any collision up to t")}
            if protocol != "any":
                entry["l2_m"] = {h: values.get(f"l2_{protocol}_{h}") for h in horizons}
            entry["collision"] = {h: values.get(f"collision_{protocol}_{h}") for h in horizons}
            open_loop[protocol] = entry
        payload = {"open_loop": open_loop, "metrics": values}
        if "pdms_local/score" in values:
            payload["pdms_local"] = {
                "name": "PDMS-style (local, not NAVSIM): NC * DAC * (5 TTC + 5 EP + 2 C) / 12",
                **{column: values[f"pdms_local/{name}"] for name, column in PDMS_COLUMNS},
                "scenes": int(values["pdms_local/scenes"]),
                "skipped_scenes": int(values["pdms_local/skipped_scenes"]),
            }
        if subsets:
            payload["events"] = {
                "name": "L2 (m) on the examples with that event in their future (eyes_needed: any event; no_event: the rest)",
                **subsets,
            }
        if reliance:
            payload["feature_reliance"] = {
                "name": "paired per-sample differences (variant - plan), mean and standard error",
                "units": "L2 in metres, collision as a fraction of scenes, PDMS-style as a fraction",
                **{variant: {"changes": VARIANTS[variant], **quantities} for variant, quantities in reliance.items()},
            }
        return payload

    @staticmethod
    def tables(payload: dict) -> str:
        open_loop = payload["open_loop"]
        horizons = [horizon_name(h) for h in HORIZONS_S] + ["avg"]
        header = "".join(f"{h.replace('avg', 'Avg'):>7}" for h in horizons)
        lines = [
            f"Planning (open loop): {open_loop['scenes']} scenes",
            f"{'protocol':<22}{'L2 (m)':>28} |{'Collision (%)':>28}",
            f"{'':<22}{header} |{header}",
        ]
        for protocol in ("stp3", "uniad"):
            entry = open_loop[protocol]
            l2 = "".join(_cell(entry["l2_m"][h]) for h in horizons)
            collision = "".join(_cell(entry["collision"][h], 100.0) for h in horizons)
            lines.append(f"{entry['name']:<22}{l2} |{collision}")
        pdms = payload.get("pdms_local")
        if pdms is not None:
            lines += [
                "",
                f"PDMS-style (local, not NAVSIM): {pdms['scenes']} scenes scored, "
                f"{pdms['skipped_scenes']} skipped (no drivable area); NC * DAC * (5 TTC + 5 EP + 2 C) / 12, in %",
                "".join(f"{column:>7}" for _, column in PDMS_COLUMNS),
                "".join(_cell(pdms[column], 100.0) for _, column in PDMS_COLUMNS),
            ]
        subsets = payload.get("events")
        if subsets is not None:
            lines += ["", "L2 (m, UniAD at t) by event in the future (synthetic clips)",
                      f"{'subset':<22}{'samples':>9}" + "".join(f"{h:>7}" for h in ("1s", "2s", "3s"))]  # fmt: skip
            for name in SUBSETS:
                if name in subsets:
                    row = subsets[name]
                    lines.append(f"{name:<22}{row['samples']:>9}" + "".join(_cell(row.get(f"l2_uniad_{h}")) for h in ("1s", "2s", "3s")))
        reliance = payload.get("feature_reliance")
        if reliance is not None:
            lines += ["", "Feature reliance: variant - plan per sample, mean +- standard error (L2 in m, Coll and PDMS in %)",
                      f"{'variant':<42}" + "".join(f"{column:>16}" for _, column in RELIANCE_COLUMNS)]  # fmt: skip
            for variant, description in VARIANTS.items():
                if variant not in reliance:
                    continue
                cells = []
                for name, _ in RELIANCE_COLUMNS:
                    stats = reliance[variant].get(name)
                    scale = 1.0 if name.startswith("l2") else 100.0
                    cells.append(f"{'-':>16}" if stats is None else f"{stats['mean'] * scale:>+9.2f} +-{stats['se'] * scale:<5.2f}")
                lines.append(f"{description:<42}" + "".join(cells))
        return "\n".join(lines)
