"""``PlanningPredictionWriter``: ``drivelaw predict`` output for the planner.

Writes ``trajectories.json`` (every rank's samples, each once; per key: predicted and ground-truth poses, x/y in metres and heading
in radians in the anchor's ego frame) and one BEV plot ``<key>.png`` per sample: drivable area
(grey), lane centerlines (white), agent boxes at the anchor (blue), history (black dots), ground
truth (green) and prediction (red). x (forward) points up, y (left) points left.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from lightning.pytorch.callbacks import BasePredictionWriter

from drivelaw.data.padding import real_rows
from drivelaw.data.pipeline import gathered
from drivelaw.data.schema import AGENT, DEFAULT_EGO


class BEVCanvas:
    """Maps ego-frame metres to pixels: ``forward_m`` ahead, ``behind_m`` behind, ``half_width_m`` each side."""

    def __init__(self, pixels_per_m: float = 6.0, forward_m: float = 60.0, behind_m: float = 20.0, half_width_m: float = 30.0):
        self.scale = pixels_per_m
        self.forward_m, self.half_width_m = forward_m, half_width_m
        self.height = int((forward_m + behind_m) * pixels_per_m)
        self.width = int(2 * half_width_m * pixels_per_m)
        self.image = np.full((self.height, self.width, 3), 40, np.uint8)

    def pixels(self, points: np.ndarray) -> np.ndarray:
        """Ego-frame ``[N, 2]`` (x forward, y left) -> pixel ``[N, 2]`` int32 (column, row)."""
        points = np.asarray(points, np.float64).reshape(-1, 2)
        column = (self.half_width_m - points[:, 1]) * self.scale
        row = (self.forward_m - points[:, 0]) * self.scale
        return np.stack([column, row], axis=1).round().astype(np.int32)

    def polygon(self, points, color, filled=True) -> None:
        if len(points) >= 3:
            pts = self.pixels(points)
            if filled:
                cv2.fillPoly(self.image, [pts], color, cv2.LINE_AA)
            else:
                cv2.polylines(self.image, [pts], True, color, 1, cv2.LINE_AA)

    def line(self, points, color, thickness=1) -> None:
        if len(points) >= 2:
            cv2.polylines(self.image, [self.pixels(points)], False, color, thickness, cv2.LINE_AA)

    def dots(self, points, color, radius=3) -> None:
        for column, row in self.pixels(points):
            cv2.circle(self.image, (int(column), int(row)), radius, color, -1, cv2.LINE_AA)


def box_corners(x: float, y: float, yaw: float, length: float, width: float) -> np.ndarray:
    """Corners ``[4, 2]`` of an oriented box centred at (x, y)."""
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    return half @ rotation.T + [x, y]


def draw_bev(plan: np.ndarray | None, truth: np.ndarray | None, history: np.ndarray | None, agents: np.ndarray | None,
             map_data: dict | None, ego_shape: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """RGB BEV plot ``uint8 (H, W, 3)`` of one planning sample, arrays in the anchor ego frame: map
    (drivable area grey, centerlines light), agents at the anchor (blue), ego (white; ``ego_shape``
    ``(3,)`` length, width, pose to centre in m, default the ST-P3 size, centred), history poses (black
    dots), ground truth (green) and plan (red); ``None`` leaves a part out."""
    canvas = BEVCanvas()
    for polygon in (map_data or {}).get("drivable_area", []):
        canvas.polygon(polygon, (90, 90, 90))
    for centerline in (map_data or {}).get("lane_centerlines", []):
        canvas.line(centerline, (200, 200, 200))
    if agents is not None:
        for agent in agents:
            if agent[AGENT["valid"]] > 0:
                corners = box_corners(*agent[[AGENT["x"], AGENT["y"], AGENT["yaw"], AGENT["length"], AGENT["width"]]])
                canvas.polygon(corners, (60, 120, 255))
    length, width, pose_to_center = DEFAULT_EGO.as_array() if ego_shape is None else np.asarray(ego_shape, np.float64)
    canvas.polygon(box_corners(float(pose_to_center), 0.0, 0.0, float(length), float(width)), (255, 255, 255))
    if history is not None:
        canvas.dots(history[:, :2], (0, 0, 0), radius=2)
    if truth is not None:
        canvas.line(np.vstack([[0, 0], truth[:, :2]]), (0, 200, 0), 2)
        canvas.dots(truth[:, :2], (0, 200, 0))
    if plan is not None:
        canvas.line(np.vstack([[0, 0], plan[:, :2]]), (230, 30, 30), 2)
        canvas.dots(plan[:, :2], (230, 30, 30))
    return canvas.image


def draw_batch_bev(batch: dict, row: int, plan: np.ndarray | None = None) -> np.ndarray:
    """:func:`draw_bev` of sample ``row`` of a planning batch: its ground truth, history poses,
    agents at the anchor and map, with ``plan`` ``(H, 3)`` if given."""

    def array(name: str):
        value = batch.get(name)
        return None if value is None else value[row].float().cpu().numpy()

    agents = batch["agents"][row, 0].cpu().numpy() if "agents" in batch else None
    map_data = batch["map"][row] if "map" in batch else None
    return draw_bev(plan, array("trajectory"), array("history_poses"), agents, map_data, array("ego_shape"))


class PlanningPredictionWriter(BasePredictionWriter):
    def __init__(self, output_dir: str | None = None, plots: bool = True) -> None:
        """
        Args:
            output_dir: Folder for the outputs (default ``<trainer.default_root_dir>/predictions``).
            plots: Also draw one BEV PNG per sample.
        """
        super().__init__(write_interval="batch")
        self.output_dir, self.plots = output_dir, plots
        self.last_output_dir: Path | None = None
        self.records: dict[str, dict] = {}

    def folder(self, trainer) -> Path:
        folder = Path(self.output_dir or Path(trainer.default_root_dir) / "predictions")
        self.last_output_dir = folder
        folder.mkdir(parents=True, exist_ok=True)
        return folder

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx=0):
        if not isinstance(prediction, dict) or "plan" not in prediction:
            return
        folder = self.folder(trainer)
        plans = prediction["plan"].float().cpu().numpy()
        truths = batch.get("trajectory")
        real = real_rows(batch)  # several ranks: padding rows (drivelaw.data.padding) are not written
        for row, key in enumerate(prediction["key"]):
            if real is not None and not bool(real[row]):
                continue
            truth = truths[row].float().cpu().numpy() if truths is not None else None
            self.records[key] = {"plan": plans[row].round(4).tolist(), "ground_truth": None if truth is None else truth.round(4).tolist()}
            if self.plots:
                image = draw_batch_bev(batch, row, plans[row])
                cv2.imwrite(str(folder / f"{key.replace('/', '_')}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))

    def on_predict_epoch_end(self, trainer, pl_module) -> None:
        records = {key: record for rank_records in gathered(self.records) for key, record in rank_records.items()}  # all ranks'
        self.records = {}
        if trainer.is_global_zero and records:
            payload = {"frame": "anchor ego frame (x forward, y left; m, rad)", "dt_s": 0.5, "trajectories": records}
            (self.folder(trainer) / "trajectories.json").write_text(json.dumps(payload))
