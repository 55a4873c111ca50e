"""``VideoPredictionWriter``: ``drivelaw predict`` output for the video model.

For each generated clip it writes ``<key>.mp4`` with ground truth (left) and generation (right)
side by side (the first ``history_frames`` frames are the conditioning past on both sides; a red
bar marks generated frames), ``<key>.png`` with a few frames of both, and one
``predictions.json`` listing what was generated from which prompt.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter

from drivelaw.data.video_codec import encode_mp4


def to_uint8_frames(video: torch.Tensor) -> np.ndarray:
    """``(3, T, H, W)`` in [-1, 1] -> ``uint8 [T, H, W, 3]``."""
    frames = ((video.float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
    return frames.permute(1, 2, 3, 0).cpu().numpy()


def side_by_side(truth: np.ndarray | None, generated: np.ndarray, history_frames: int) -> np.ndarray:
    """``[T, H, 2W + 4, 3]``: truth | generated, generated frames marked with a red top bar."""
    generated = generated.copy()
    bar = max(1, generated.shape[1] // 32)
    generated[history_frames:, :bar] = (255, 0, 0)
    if truth is None:
        return generated
    length = min(len(truth), len(generated))
    gap = np.full((length, generated.shape[1], 4, 3), 255, np.uint8)
    return np.concatenate([truth[:length], gap, generated[:length]], axis=2)


class VideoPredictionWriter(BasePredictionWriter):
    def __init__(self, output_dir: str | None = None, frames_in_png: int = 4) -> None:
        """
        Args:
            output_dir: Folder for the outputs (default ``<trainer.default_root_dir>/predictions``).
            frames_in_png: Frames per row of the PNG preview.
        """
        super().__init__(write_interval="batch")
        self.output_dir = output_dir
        self.frames_in_png = frames_in_png
        self.records: list[dict] = []

    def folder(self, trainer) -> Path:
        folder = Path(self.output_dir or Path(trainer.default_root_dir) / "predictions")
        folder.mkdir(parents=True, exist_ok=True)
        return folder

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx=0):
        if not isinstance(prediction, dict) or "generated" not in prediction:
            return
        folder = self.folder(trainer)
        truths = prediction.get("ground_truth")
        for row, key in enumerate(prediction["key"]):
            generated = to_uint8_frames(prediction["generated"][row])
            truth = to_uint8_frames(truths[row]) if truths is not None else None
            frames = side_by_side(truth, generated, prediction["history_frames"])
            name = key.replace("/", "_")
            (folder / f"{name}.mp4").write_bytes(encode_mp4(frames, prediction["fps"]))
            picks = np.linspace(0, len(frames) - 1, self.frames_in_png).round().astype(int)
            sheet = np.concatenate(list(frames[picks]), axis=0)
            cv2.imwrite(str(folder / f"{name}.png"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
            self.records.append(
                {
                    "key": key,
                    "prompt": prediction["prompt"][row],
                    "mp4": f"{name}.mp4",
                    "png": f"{name}.png",
                    "frames": int(len(generated)),
                    "history_frames": int(prediction["history_frames"]),
                    "fps": prediction["fps"],
                    "layout": "ground truth | generated" if truth is not None else "generated",
                    "dit_calls": int(prediction["dit_calls"]),
                }
            )

    def on_predict_epoch_end(self, trainer, pl_module) -> None:
        if trainer.is_global_zero and self.records:
            path = self.folder(trainer) / "predictions.json"
            path.write_text(json.dumps({"clips": self.records}, indent=1))
            self.records = []
