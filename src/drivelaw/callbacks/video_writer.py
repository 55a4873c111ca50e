"""``VideoPredictionWriter``: ``drivelaw predict`` output for the video model.

For each generated clip it writes ``<key>.mp4`` with ground truth (left) and generation (right)
side by side (the first ``history_frames`` frames are the conditioning past on both sides; a red
bar marks generated frames), ``<key>.png`` with a few frames of both, and one
``predictions.json`` listing what was generated from which prompt (every rank's clips, each once).

With ground truth, each clip also gets PSNR figures (dB, on the [-1, 1] frames before mp4
encoding): ``psnr_history_db`` (decoded conditioning frames: what the VAE keeps),
``psnr_generated_db`` (generated frames), and two references for the generated frames,
``psnr_repeat_last_db`` (the last conditioning frame held still) and ``psnr_noise_db`` (uniform
noise); ``predictions.json`` holds their means under ``summary`` and the folder is printed.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter

from drivelaw.data.padding import real_rows
from drivelaw.data.pipeline import gathered
from drivelaw.data.video_codec import encode_mp4


def to_uint8_frames(video: torch.Tensor) -> np.ndarray:
    """``(3, T, H, W)`` in [-1, 1] -> ``uint8 [T, H, W, 3]``."""
    frames = ((video.float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
    return frames.permute(1, 2, 3, 0).cpu().numpy()


def psnr_db(a: torch.Tensor, b: torch.Tensor) -> float:
    """PSNR in dB of two videos in [-1, 1] (peak-to-peak 2)."""
    mse = (a.float().clamp(-1, 1) - b.float().clamp(-1, 1)).pow(2).mean().clamp_min(1e-10)
    return float(10.0 * torch.log10(4.0 / mse))


def clip_psnr(truth: torch.Tensor, generated: torch.Tensor, history_frames: int, generator: torch.Generator) -> dict:
    """PSNR figures of one clip ``(3, T, H, W)`` (see the module docstring)."""
    length = min(truth.shape[1], generated.shape[1])
    truth, generated = truth[:, :length].cpu(), generated[:, :length].cpu()
    out = {}
    if history_frames > 0:
        out["psnr_history_db"] = psnr_db(generated[:, :history_frames], truth[:, :history_frames])
    if history_frames < length:
        future = truth[:, history_frames:]
        out["psnr_generated_db"] = psnr_db(generated[:, history_frames:], future)
        if history_frames > 0:
            out["psnr_repeat_last_db"] = psnr_db(truth[:, history_frames - 1 : history_frames].expand_as(future), future)
        noise = torch.rand(future.shape, generator=generator) * 2 - 1
        out["psnr_noise_db"] = psnr_db(noise, future)
    return out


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
        self.last_output_dir: Path | None = None

    def folder(self, trainer) -> Path:
        folder = Path(self.output_dir or Path(trainer.default_root_dir) / "predictions")
        folder.mkdir(parents=True, exist_ok=True)
        self.last_output_dir = folder
        return folder

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx=0):
        if not isinstance(prediction, dict) or "generated" not in prediction:
            return
        folder = self.folder(trainer)
        truths = prediction.get("ground_truth")
        real = real_rows(batch)  # several ranks: padding rows (drivelaw.data.padding) are not written
        for row, key in enumerate(prediction["key"]):
            if real is not None and not bool(real[row]):
                continue
            generated = to_uint8_frames(prediction["generated"][row])
            truth = to_uint8_frames(truths[row]) if truths is not None else None
            frames = side_by_side(truth, generated, prediction["history_frames"])
            name = key.replace("/", "_")
            (folder / f"{name}.mp4").write_bytes(encode_mp4(frames, prediction["fps"]))
            picks = np.linspace(0, len(frames) - 1, self.frames_in_png).round().astype(int)
            sheet = np.concatenate(list(frames[picks]), axis=0)
            cv2.imwrite(str(folder / f"{name}.png"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
            figures = {}
            if truths is not None:
                generator = torch.Generator().manual_seed(len(self.records))
                figures = clip_psnr(truths[row], prediction["generated"][row], prediction["history_frames"], generator)
            self.records.append(
                {
                    **{k: round(v, 2) for k, v in figures.items()},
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
        records = [record for rank_records in gathered(self.records) for record in rank_records]  # every rank's clips
        self.records = []
        if trainer.is_global_zero and records:
            path = self.folder(trainer) / "predictions.json"
            names = sorted({k for record in records for k in record if k.startswith("psnr_")})
            summary = {k: round(float(np.mean([r[k] for r in records if k in r])), 2) for k in names}
            path.write_text(json.dumps({"summary": summary, "clips": records}, indent=1))
            if summary:
                print("mean PSNR (dB): " + ", ".join(f"{k[5:-3]} {v:.1f}" for k, v in summary.items()), flush=True)
