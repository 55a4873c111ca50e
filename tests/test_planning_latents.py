"""``drivelaw preprocess`` with a stage-3 config and ``PlanningLatentDataModule``: the stored
history/future latents and prompt embeddings equal online encoding, stage 3 with a training
Video DiT runs from them without the VAE or T5, and shards of another model are refused."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from webdataset.tariterators import tarfile_samples

from drivelaw.commands.preprocess import preprocess_main
from drivelaw.data import PlanningLatentDataModule
from drivelaw.data.planning_view import PlanningView
from drivelaw.data.schema import decode_json, decode_npy
from drivelaw.lit.planner import ChainedPlanner
from drivelaw.models.text import PromptEncoder
from drivelaw.models.vae import VideoVAE

from helpers import write_clip_shards

CONFIGS = Path(__file__).parents[1] / "configs"
WIDTH, HEIGHT = 64, 32


def run_preprocess(out: Path, shards: list[str], *extra: str) -> tuple[int, str]:
    argv = [
        "--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "tiny.yaml"), "--model.init_args.vae=null",
        "--out", str(out), "--num-workers", "0",
        "--data.init_args.source=shards", f"--data.init_args.train_shards=[{','.join(shards)}]",
        f"--data.init_args.width={WIDTH}", f"--data.init_args.height={HEIGHT}",
        *extra,
    ]  # fmt: skip
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = preprocess_main(argv)
    return code, stdout.getvalue()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    root = tmp_path_factory.mktemp("planlatents")
    shards = write_clip_shards(root / "clips", shards=2, per_shard=2, num_frames=57, width=WIDTH, height=HEIGHT)
    code, stdout = run_preprocess(root / "out", shards, "--windows-per-clip", "2", "--batch-size", "3")
    samples = list(tarfile_samples([{"url": str(p)} for p in sorted((root / "out").glob("*.tar"))]))
    return {"root": root, "shards": shards, "code": code, "stdout": stdout, "samples": samples}


def test_preprocess_writes_two_anchors_per_clip_with_future_latents(workdir):
    assert workdir["code"] == 0, workdir["stdout"]
    samples = workdir["samples"]
    assert len(samples) == 8
    keys = [s["__key__"] for s in samples]
    # 57 frames at 8 Hz: anchors 12 (1.5 s of history) .. 24 (4 s of future left).
    assert keys[:2] == ["clip-00-000-a12", "clip-00-000-a24"]
    sample = samples[0]
    history = decode_npy(sample["history_latent.npy"])
    future = decode_npy(sample["future_latent.npy"])
    assert history.dtype == np.float16 and history.shape[1] == 4
    assert future.shape[1] == 8 and future.shape[0] == history.shape[0]
    meta = decode_json(sample["json"])
    assert meta["planning_latents"]["future_frames"] is True and meta["anchor_index"] == 12


def test_stored_latents_equal_online_encoding(workdir):
    planner = ChainedPlanner(preset="tiny", seed=0)
    sample = next(s for s in workdir["samples"] if s["__key__"] == "clip-00-000-a24")
    raw = next(s for s in tarfile_samples([{"url": workdir["shards"][0]}]) if s["__key__"] == "clip-00-000")
    view = PlanningView(width=WIDTH, height=HEIGHT, with_future_frames=True, train=False)
    example = view.example(view.parse(raw), 24)
    with torch.no_grad():
        history = planner.features.encode_history(example["history"][None])[0]
        future = planner.features.encode_history(example["future"][None])[0]
        embeds, mask = planner.features.text([example["prompt"]])
    np.testing.assert_allclose(decode_npy(sample["history_latent.npy"]).astype(np.float32), history.numpy(), atol=2e-3, rtol=2e-3)
    np.testing.assert_allclose(decode_npy(sample["future_latent.npy"]).astype(np.float32), future.numpy(), atol=2e-3, rtol=2e-3)
    np.testing.assert_allclose(decode_npy(sample["prompt.npy"]).astype(np.float32), embeds[0].numpy(), atol=2e-3, rtol=2e-3)
    np.testing.assert_array_equal(decode_npy(sample["prompt_mask.npy"]), mask[0].numpy())
    np.testing.assert_allclose(decode_npy(sample["trajectory.npy"]), example["trajectory"].numpy(), atol=1e-6)
    np.testing.assert_array_equal(decode_npy(sample["ego_shape.npy"]), example["ego_shape"].numpy())  # the clip's box


def _datamodule(workdir) -> PlanningLatentDataModule:
    pattern = str(workdir["root"] / "out" / "train-planlatents-*.tar")
    return PlanningLatentDataModule(train_shards=[pattern], val_shards=[pattern], batch_size=4, num_workers=0)


def test_isolated_stage3_trains_from_latents_without_vae_or_t5(workdir, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the VAE / T5 ran on a training input")

    monkeypatch.setattr(VideoVAE, "encode", refuse)
    monkeypatch.setattr(PromptEncoder, "forward", refuse)
    planner = ChainedPlanner(preset="tiny", video_mode="isolated", normalizer_batches=1, seed=0)
    before = [p.detach().clone() for p in planner.features.dit.parameters()]
    trainer = L.Trainer(
        accelerator="cpu", max_steps=2, limit_val_batches=1, logger=False, enable_progress_bar=False,
        enable_model_summary=False, enable_checkpointing=False, num_sanity_val_steps=0,
    )  # fmt: skip
    trainer.fit(planner, datamodule=_datamodule(workdir))
    assert trainer.global_step == 2
    assert "train/video_loss" in trainer.callback_metrics
    # The DiT trained on its own video loss (the paper's gradient isolation keeps it learning).
    assert any(not torch.equal(a, b) for a, b in zip(before, planner.features.dit.parameters()))


def test_features_from_latents_match_features_from_frames(workdir):
    planner = ChainedPlanner(preset="tiny", video_mode="frozen", seed=0).eval()
    dm = _datamodule(workdir)
    dm.setup("fit")
    # What a planner trained on these shards records in its checkpoint for the NAVSIM agent.
    assert dm.planning_view == {"width": WIDTH, "height": HEIGHT, "history_frames": 4, "history_rate_hz": 2.0,
                                "future_poses": 8, "future_rate_hz": 2.0}  # fmt: skip
    batch = next(iter(dm.val_dataloader()))
    assert batch["ego_shape"].shape == (len(batch["key"]), 3)  # the box reaches the planning batch
    from_latents = planner.compute_features(batch, torch.Generator().manual_seed(0))
    raw = {s["__key__"]: s for shard in workdir["shards"] for s in tarfile_samples([{"url": shard}])}
    view = PlanningView(width=WIDTH, height=HEIGHT, train=False)
    examples = [view.example(view.parse(raw[k.rsplit("-a", 1)[0]]), int(k.rsplit("-a", 1)[1])) for k in batch["key"]]
    online = {"history": torch.stack([e["history"] for e in examples]), "prompt": [e["prompt"] for e in examples]}
    from_frames = planner.compute_features(online, torch.Generator().manual_seed(0))
    for a, b in zip(from_latents, from_frames):
        torch.testing.assert_close(a, b, atol=5e-3, rtol=5e-3)


def test_latents_of_another_model_are_refused(workdir):
    planner = ChainedPlanner(preset="tiny", video_mode="frozen", seed=1)  # other random VAE / T5 weights
    trainer = L.Trainer(accelerator="cpu", max_steps=1, logger=False, enable_progress_bar=False, enable_model_summary=False)
    with pytest.raises(ValueError, match="made by another model: vae differs"):
        trainer.fit(planner, datamodule=_datamodule(workdir))


def test_isolated_mode_needs_future_latents(workdir):
    code, stdout = run_preprocess(workdir["root"] / "nofuture", workdir["shards"][:1], "--data.init_args.with_future_frames=false")
    assert code == 0, stdout
    pattern = str(workdir["root"] / "nofuture" / "train-planlatents-*.tar")
    dm = PlanningLatentDataModule(train_shards=[pattern], batch_size=2, num_workers=0)
    planner = ChainedPlanner(preset="tiny", video_mode="isolated", seed=0)
    trainer = L.Trainer(accelerator="cpu", max_steps=1, logger=False, enable_progress_bar=False, enable_model_summary=False)
    with pytest.raises(ValueError, match="with_future_frames=true"):
        trainer.fit(planner, datamodule=dm)


def test_rerun_into_the_same_folder_is_refused(workdir):
    code, _ = run_preprocess(workdir["root"] / "out", workdir["shards"])
    assert code == 2
