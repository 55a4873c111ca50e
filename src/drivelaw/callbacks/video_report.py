"""``drivelaw test`` report of a video model: FID / FVD tables, logged and written as JSON.

:class:`VideoMetricsReport` (stages 1-2): per-frame FID and FVD of the frames generated after the
conditioning frames against the ground truth (Table 1), with the sample count, the clip sampler
(:mod:`drivelaw.metrics.eval_sampler`) and each detector's preprocessing beside them. Both metrics
are torchmetrics ``Metric`` objects with sum states, so a multi-process test scores the union of
all ranks' clips (each rank generates for its padding rows too, which even the ranks' step counts,
and scores only its real ones: :mod:`drivelaw.data.padding`; the same for the windows after each
scene's first, which the ranks share out and generate at test end); rank zero prints and writes
``<default_root_dir>/test_metrics.json`` (or ``output``, section ``video``).
"""

from __future__ import annotations

from typing import Literal

import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_info
from torch import nn
from torchmetrics import MeanMetric, SumMetric

from drivelaw.callbacks.batches import on_device
from drivelaw.callbacks.report_file import write_report
from drivelaw.data.padding import batch_weight, marked, real_values
from drivelaw.diffusion.keyed_noise import keyed_generators
from drivelaw.distributed import any_rank
from drivelaw.metrics.frechet import NotEnoughSamplesError


def build_frechet_metrics(
    which: list[str],
    i3d_weights: str | None,
    inception_weights: str | None,
    fvd_detector: str,
    torchscript_preprocessing: str,
    fvd_frame_size: int,
    fid_image_size: int,
    fid_image_batch: int,
    allow_random_weights: bool,
    min_samples: int | None,
    **metric_kwargs,
) -> tuple[dict[str, nn.Module], dict[str, str]]:
    """The FVD / FID metrics in ``which`` that have weights (or test-only random ones), and why the others are skipped."""
    from drivelaw.metrics.fid import VideoFID
    from drivelaw.metrics.fvd import FrechetVideoDistance

    unknown = set(which) - {"fid", "fvd"}
    if unknown:
        raise ValueError(f"video metrics must be among 'fid', 'fvd'; got {sorted(unknown)}")
    metrics: dict[str, nn.Module] = {}
    skipped: dict[str, str] = {}
    if "fvd" not in which:
        skipped["fvd"] = "not requested (metrics)"
    elif i3d_weights is not None or allow_random_weights:
        metrics["fvd"] = FrechetVideoDistance(
            fvd_detector, i3d_weights, fvd_frame_size, torchscript_preprocessing, allow_random_weights,
            min_samples=min_samples, verbose=False, **metric_kwargs,
        )
    else:
        skipped["fvd"] = (
            "skipped: no i3d_weights given (a local i3d_pretrained_400.pt, or a TorchScript I3D with "
            "fvd_detector: torchscript; evaluation never downloads weights)"
        )
    if "fid" not in which:
        skipped["fid"] = "not requested (metrics)"
    elif inception_weights is not None or allow_random_weights:
        metrics["fid"] = VideoFID(
            inception_weights, fid_image_size, allow_random_weights, min_samples=min_samples,
            image_batch=fid_image_batch, verbose=False, **metric_kwargs,
        )
    else:
        skipped["fid"] = (
            "skipped: no inception_weights given (a local pt_inception-2015-12-05-6726825d.pth; "
            "evaluation never downloads weights)"
        )
    return metrics, skipped


def needed_samples(metric) -> int:
    """Fewest samples per side a Frechet metric computes from (feature dims + 1 unless ``min_samples``)."""
    return metric.num_features + 1 if metric.min_samples is None else max(2, metric.min_samples)


def frechet_result(metric, samples: int, unit: str, hint: str = "") -> tuple[float | None, str | None]:
    """``(value, None)``, or ``(None, why)`` when ``samples`` are too few for the feature Gaussian (``why`` ends with ``hint``)."""
    needed = needed_samples(metric)
    if samples < needed:
        why = f"n too small for a {metric.num_features}-d Gaussian (need > {needed - 1} {unit}, have {samples})"
        return None, f"{why}; {hint}" if hint else why
    try:
        return float(metric.compute()), None
    except NotEnoughSamplesError as error:
        return None, str(error)


class VideoMetricsReport(Callback):
    def __init__(
        self,
        i3d_weights: str | None = None,
        inception_weights: str | None = None,
        fvd_detector: Literal["inception_i3d", "torchscript"] = "inception_i3d",
        torchscript_preprocessing: Literal["drivelaw", "detector"] = "drivelaw",
        metrics: list[Literal["fid", "fvd"]] | None = None,
        sampler: Literal["epona", "spread", "vista"] = "spread",
        per_scene: int | None = 3,
        fvd_frame_size: int = 224,
        fvd_frames: int | None = None,
        fid_image_size: int = 299,
        fid_image_batch: int = 64,
        min_samples: int | None = None,
        allow_random_weights: bool = False,
        seed: int = 60_000,
        output: str | None = None,
    ) -> None:
        """
        Args:
            i3d_weights: Local FVD detector weights: ``i3d_pretrained_400.pt`` or a TorchScript I3D file.
            inception_weights: Local FID weights ``pt_inception-2015-12-05-6726825d.pth``.
            fvd_detector: ``inception_i3d`` (in-project I3D, state dict) or ``torchscript``.
            torchscript_preprocessing: ``drivelaw`` (resize and scale here) or ``detector`` (StyleGAN-V's call).
            metrics: Which of ``fid``, ``fvd`` to compute (null: both).
            sampler: Evaluation windows: ``spread`` (``per_scene`` windows per val scene,
                non-overlapping where they fit, else spread evenly over the scene), ``vista`` (one
                per val scene, from its start: the val view's windows) or ``epona``
                (non-overlapping windows from each start). Windows after a scene's first are read
                from the test shards. The default, spread with 3 per scene, gives 450 clips on
                nuScenes val's 150 scenes in stages 1 and 2 (FVD needs 401; vista gives 150). See
                ``drivelaw.metrics.eval_sampler``.
            per_scene: Windows per scene: ``spread``: how many; ``epona``: the most (null: all that fit).
            fvd_frame_size: Frame size fed to I3D (224 is the FVD convention).
            fvd_frames: Frames per FVD clip: the first ``fvd_frames`` predicted frames (16: the
                FVD-16 of StyleGAN-V / TATS / VideoGPT); null: every predicted frame (stage 2's 25 - 9
                conditioning = 16; stage 1's 121 - 9 = 112, an FVD-112 not comparable with FVD-16).
                FID always takes every predicted frame.
            fid_image_size: Image size fed to InceptionV3 (299 is the FID convention).
            fid_image_batch: Frames per InceptionV3 call.
            min_samples: Fewest samples per side for a distance (null: feature dims + 1; lower only for smoke tests).
            allow_random_weights: Tests only: detectors without weights keep random weights.
            seed: Seed of the generation noise: each clip draws from its own generator, seeded by
                ``seed`` and its key (``drivelaw.diffusion.keyed_noise.keyed_generators``).
            output: JSON report path (default ``<trainer.default_root_dir>/test_metrics.json``).
        """
        super().__init__()
        if sampler not in ("epona", "spread", "vista"):
            raise ValueError(f"sampler must be 'epona', 'spread' or 'vista', got {sampler!r}")
        if sampler == "spread" and per_scene is None:
            raise ValueError("sampler spread needs per_scene (windows per val scene, e.g. 3)")
        if fvd_frames is not None and fvd_frames < 1:
            raise ValueError(f"fvd_frames={fvd_frames} must be >= 1 (16 for FVD-16) or null (every predicted frame)")
        self.sampler, self.per_scene, self.seed, self.output = sampler, per_scene, seed, output
        self.fvd_frames = fvd_frames
        self.frechet, self.skipped = build_frechet_metrics(
            ["fid", "fvd"] if metrics is None else list(metrics), i3d_weights, inception_weights, fvd_detector,
            torchscript_preprocessing, fvd_frame_size, fid_image_size, fid_image_batch, allow_random_weights, min_samples,
        )
        self.metrics = nn.ModuleDict(
            {**self.frechet, "clips": SumMetric(), "frames": SumMetric(), "loss": MeanMetric()}
        )
        self.extra_windows: list[tuple[str, int]] = []
        self.template_windows: list[tuple[str, int]] = []
        self.shard_of: dict[str, str] = {}
        self.sampler_text = ""
        self.planned_windows: int | None = None
        self.reported_no_pixels = False

    # -- set-up: the sampler's windows ----------------------------------------------------------

    def on_test_start(self, trainer, pl_module) -> None:
        from drivelaw.metrics import eval_sampler

        self.metrics.to(pl_module.device)
        for metric in self.metrics.values():
            metric.reset()
        if not self.frechet and trainer.is_global_zero:
            reasons = "; ".join(f"{name.upper()} {why}" for name, why in sorted(self.skipped.items()))
            print(f"VideoMetricsReport: {reasons}. Reporting the test loss only.", flush=True)
        view, stream = self._view_and_stream(trainer)
        self.extra_windows, self.template_windows, self.shard_of, self.planned_windows = [], [], {}, None
        if view is None:
            self.sampler_text = "sampler: the test dataloader's batches as they come (no video view to describe)"
            return
        clip_index, self.shard_of = eval_sampler.read_clip_index(stream.urls)
        windows = self.windows(clip_index, view.num_frames, view.fps)
        self.planned_windows = len(windows)
        self.sampler_text = eval_sampler.describe(
            self.sampler, windows, view.num_frames, view.fps, self.per_scene, clip_index=clip_index
        )
        # Window 0 of each scene is the val view's window (the test batches); this rank builds its share of the rest.
        later = [window for window in windows if window[1] > 0]
        self.extra_windows = later[trainer.global_rank :: trainer.world_size]
        self.template_windows = later[:1]  # what a rank whose windows ran out generates from, unscored
        if trainer.is_global_zero:
            self.warn_if_too_few(len(windows), len(windows) * (view.num_frames - int(pl_module.hparams.history_frames)))

    def windows(self, clip_index, num_frames: int, fps: float) -> list[tuple[str, int]]:
        """This callback's evaluation windows ``[(key, start frame)]`` of ``(key, frames, fps)`` val scenes."""
        from drivelaw.metrics.eval_sampler import evaluation_windows

        return evaluation_windows(clip_index, self.sampler, num_frames, fps, None if self.sampler == "vista" else self.per_scene)

    def more_windows_hint(self) -> str:
        """Which setting gives more clips, for the n/a notes."""
        if self.sampler == "spread":
            change = f"raise VideoMetricsReport per_scene (now {self.per_scene})"
        elif self.sampler == "epona" and self.per_scene is not None:
            change = f"raise VideoMetricsReport per_scene (now {self.per_scene}) or set sampler: spread"
        else:
            change = "set VideoMetricsReport sampler: spread with per_scene: 3 (or more)"
        return f"for more clips {change}; see drivelaw.metrics.eval_sampler"

    def warn_if_too_few(self, clips: int, frames: int) -> None:
        """Say at the start, before any generation, which distance the sampler's windows are too few for."""
        for name, unit, samples in (("fid", "frames", frames), ("fvd", "clips", clips)):
            if name in self.frechet and samples < needed_samples(self.frechet[name]):
                print(
                    f"VideoMetricsReport: sampler {self.sampler} gives {samples} {unit}, {name.upper()} needs "
                    f"{needed_samples(self.frechet[name])}: it will be n/a ({self.more_windows_hint()})",
                    flush=True,
                )

    @staticmethod
    def _view_and_stream(trainer):
        from drivelaw.data.video_view import VideoView

        datamodule = getattr(trainer, "datamodule", None)
        stream = getattr(datamodule, "datasets", {}).get("test") if datamodule is not None else None
        view = getattr(stream, "transform", None)
        return (view, stream) if isinstance(view, VideoView) else (None, None)

    # -- accumulation ---------------------------------------------------------------------------

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        loss = outputs.get("loss") if isinstance(outputs, dict) else outputs
        if isinstance(loss, torch.Tensor) and batch_weight(batch):  # a batch of padding rows counts for nothing
            self.metrics["loss"].update(loss.detach().float(), weight=batch_weight(batch))
        self.score(trainer, pl_module, batch)

    def score(self, trainer, pl_module, batch: dict) -> None:
        """Generate from ``batch``'s conditioning frames and add the predicted frames of its real rows
        to FVD / FID (every row generates: under FSDP2 every rank must run the same forwards)."""
        history = int(pl_module.hparams.history_frames)
        if "video" not in batch:
            if not self.reported_no_pixels:
                rank_zero_info("VideoMetricsReport: batches hold no pixel video (latent shards?): FVD / FID need the clip shards")
                self.reported_no_pixels = True
            return
        (truth,) = real_values(batch, batch["video"])  # (R, 3, T, H, W): the real rows (drivelaw.data.padding)
        self.metrics["clips"].update(float(truth.shape[0]))
        self.metrics["frames"].update(float(truth.shape[0] * (truth.shape[2] - history)))
        if not self.frechet:
            return
        generator = keyed_generators(batch["key"], f"video-report-{self.seed}")  # per clip: the same at any batch size or rank count
        with trainer.precision_plugin.forward_context():
            generated = pl_module.generate(batch, generator=generator)["video"]
        (generated,) = real_values(batch, generated)
        if not len(truth):
            return
        length = min(generated.shape[2], truth.shape[2])
        real = truth[:, :, history:length].float()  # (B, 3, T - history, H, W)
        fake = generated[:, :, history:length].float().clamp(-1, 1)
        for name, metric in self.frechet.items():
            clip = slice(None)
            if name == "fvd" and self.fvd_frames is not None:
                if real.shape[2] < self.fvd_frames:
                    raise ValueError(
                        f"VideoMetricsReport fvd_frames={self.fvd_frames} but the model predicts {real.shape[2]} frames after "
                        f"its {history} conditioning frames; lower fvd_frames or set it to null"
                    )
                clip = slice(0, self.fvd_frames)
            metric.update(real[:, :, clip], real=True)
            metric.update(fake[:, :, clip], real=False)

    def _score_extra_windows(self, trainer, pl_module) -> None:
        from drivelaw.data.collate import collate_clips
        from drivelaw.metrics.eval_sampler import batched, window_examples

        if not self.template_windows:  # no window after a scene's first, on any rank
            return
        view, _ = self._view_and_stream(trainer)
        batch_size = getattr(trainer.datamodule, "batch_size", 1)
        batches = batched(window_examples(view, self.extra_windows, self.shard_of), batch_size)
        last = None
        while True:
            items = next(batches, None)
            more = items is not None
            if not (any_rank(trainer.strategy, more) if trainer.world_size > 1 else more):
                return
            padding = items is None  # another rank still generates: so does this one (FSDP2), unscored
            if padding:
                items = last or list(window_examples(view, self.template_windows, self.shard_of))
            batch = marked(collate_clips(items), padding) if trainer.world_size > 1 else collate_clips(items)
            self.score(trainer, pl_module, on_device(trainer, batch, pl_module.device))
            last = items

    # -- report ---------------------------------------------------------------------------------

    def on_test_epoch_end(self, trainer, pl_module) -> None:
        self._score_extra_windows(trainer, pl_module)
        clips, frames = int(self.metrics["clips"].compute()), int(self.metrics["frames"].compute())
        loss = float(self.metrics["loss"].compute()) if self.metrics["loss"].update_called else None
        results, notes, detectors = {}, dict(self.skipped), {}
        for name, unit, samples in (("fid", "frames", frames), ("fvd", "clips", clips)):
            results[name], detectors[name] = None, None
            if name in self.frechet:
                results[name], notes[name] = frechet_result(self.frechet[name], samples, unit, self.more_windows_hint())
                detectors[name] = self.frechet[name].describe()
        logged = {f"test/{k}": v for k, v in results.items() if v is not None}
        pl_module.log_dict({**logged, "test/video_clips": float(clips)}, sync_dist=False)
        if trainer.is_global_zero:
            payload = {
                "fid": results["fid"],
                "fvd": results["fvd"],
                "n_clips": clips,
                "n_frames": frames,
                "history_frames": int(pl_module.hparams.history_frames),
                "fid_note": notes["fid"],
                "fvd_note": notes["fvd"],
                "fid_detector": detectors["fid"],
                "fvd_detector": detectors["fvd"],
                "sampler": self.sampler_text if self.planned_windows is not None else f"{self.sampler_text}; n = {clips} clips",
                "sampler_mode": self.sampler if self.planned_windows is not None else "dataloader",
                "per_scene": None if self.sampler == "vista" else self.per_scene,
                "n_windows": self.planned_windows,
                "fvd_min_clips": needed_samples(self.frechet["fvd"]) if "fvd" in self.frechet else None,
                "fvd_frames": self.fvd_frames,  # frames per FVD clip; null: every predicted frame
                "fid_min_frames": needed_samples(self.frechet["fid"]) if "fid" in self.frechet else None,
                "test_loss": loss,
            }
            print(self.table(payload), flush=True)
            path = write_report(trainer, self.output, "video", payload)
            print(f"video metrics written to {path}", flush=True)

    @staticmethod
    def table(payload: dict) -> str:
        def cell(value):
            return f"{'n/a':>9}" if value is None else f"{value:>9.2f}"

        n = (
            f"{payload['n_clips']} clips, sampler {payload.get('sampler_mode', '?')} "
            f"({payload['n_frames']} frames after the {payload['history_frames']} conditioning frames)"
        )
        lines = [
            f"Video: {'FID':>9}{'FVD':>9}   n",
            f"       {cell(payload['fid'])}{cell(payload['fvd'])}   {n}",
            *(
                f"  {name.upper()}: " + "; ".join(text for text in (payload[f"{name}_note"], payload[f"{name}_detector"]) if text)
                for name in ("fid", "fvd")
            ),
            f"  {payload['sampler']}",
        ]
        loss = payload["test_loss"]
        lines.append(f"  test/loss: {'n/a' if loss is None else f'{loss:.4f}'} (flow loss of the test batches)")
        return "\n".join(lines)
