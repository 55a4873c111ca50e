"""``drivelaw preprocess`` and ``LatentDataModule``: cached latents equal online encoding, training
reads them without the VAE or T5, and latents of another model are refused."""

from __future__ import annotations

import contextlib
import io
import logging
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from webdataset.tariterators import tarfile_samples

from drivelaw.commands.preprocess import preprocess_main, window_starts
from drivelaw.data import LatentDataModule
from drivelaw.data.schema import decode_json, decode_npy
from drivelaw.data.video_view import VideoView
from drivelaw.lit.video import VideoWorldModel
from drivelaw.models.fingerprint import model_fingerprint
from drivelaw.models.vae import VideoVAE

from helpers import make_clip_sample, write_clip_shards, write_shard

CONFIGS = Path(__file__).parents[1] / "configs"
NUM_FRAMES, WIDTH, HEIGHT = 17, 128, 64


def preprocess_args(out: Path, train_shards: list[str], *extra: str) -> list[str]:
    """stage2 + tiny, shrunk: our clip shards, 17 frames, decoding in this process."""
    return [
        "--config", str(CONFIGS / "stage2.yaml"),
        "--config", str(CONFIGS / "tiny.yaml"),
        "--model.init_args.vae=null",
        "--out", str(out),
        "--data.init_args.source=shards",
        f"--data.init_args.train_shards=[{','.join(train_shards)}]",
        f"--data.init_args.num_frames={NUM_FRAMES}",
        "--data.init_args.max_skip_fraction=0.5",
        "--num-workers", "0",
        *extra,
    ]  # fmt: skip


def run_preprocess(argv: list[str]) -> tuple[int, str]:
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = preprocess_main(argv)
    return code, stdout.getvalue()


def read_samples(folder: Path) -> list[dict]:
    urls = [{"url": str(p)} for p in sorted(folder.glob("*.tar"))]
    return list(tarfile_samples(urls))


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    root = tmp_path_factory.mktemp("preprocess")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("DRIVELAW_CACHE", str(root / "cache"))
        clip_shards = write_clip_shards(root / "clips", shards=2, per_shard=2, num_frames=49, width=WIDTH, height=HEIGHT)
        bad = make_clip_sample("clip-bad", num_frames=49, width=WIDTH, height=HEIGHT)
        bad["mp4"] = bad["mp4"][:200]  # undecodable: skipped and counted
        clip_shards.append(str(write_shard(root / "clips" / "train-handmade-000002.tar", [bad])))
        # Two windows per clip, in VAE batches of 3 that straddle clips, 5 samples per shard.
        code, stdout = run_preprocess(
            preprocess_args(root / "a", clip_shards, "--windows-per-clip", "2", "--batch-size", "3", "--samples-per-shard", "5")
        )
        yield {"root": root, "clip_shards": clip_shards, "out": root / "a", "code": code, "stdout": stdout}


@pytest.fixture(scope="module")
def model():
    """The model that stage2 + tiny builds (tiny preset, seed 0)."""
    return VideoWorldModel(preset="tiny", pretrained=None, seed=0)


def test_window_starts_are_evenly_spaced_valid_starts():
    times = np.arange(49) * 125_000  # 49 frames at 8 Hz; a 17-frame window can start at 0..32
    assert window_starts(times, 17, 8.0, 1).tolist() == [0]
    assert window_starts(times, 17, 8.0, 2).tolist() == [0, 32]
    assert window_starts(times, 17, 8.0, 3).tolist() == [0, 16, 32]
    assert len(window_starts(times, 17, 8.0, 100)) == 33
    assert len(window_starts(times[:10], 17, 8.0, 1)) == 0


def test_preprocess_writes_latents_equal_to_online_encoding(workdir, model):
    assert workdir["code"] == 0
    stdout = workdir["stdout"]
    assert "clips: 4 written, 1 skipped" in stdout and "bytes per sample" in stdout
    assert stdout.strip().endswith(str(workdir["out"]))
    assert sorted(p.name for p in workdir["out"].glob("*.tar")) == ["train-latents-000000.tar", "train-latents-000001.tar"]

    samples = {s["__key__"]: s for s in read_samples(workdir["out"])}
    clip_keys = [f"clip-{s:02d}-{i:03d}" for s in range(2) for i in range(2)]
    assert sorted(samples) == sorted(f"{k}-w{start}" for k in clip_keys for start in (0, 32))

    vae_fp, text_fp = model_fingerprint(model.vae), model_fingerprint(model.text)
    channels = model.vae.latent_channels
    compression = model.vae.spatial_compression
    latent_shape = (channels, 1 + (NUM_FRAMES - 1) // 8, HEIGHT // compression, WIDTH // compression)
    for key, sample in samples.items():
        latent, prompt = decode_npy(sample["latent.npy"]), decode_npy(sample["prompt.npy"])
        mask, ego = decode_npy(sample["prompt_mask.npy"]), decode_npy(sample["ego.npy"])
        meta = decode_json(sample["json"])
        assert latent.dtype == np.float16 and latent.shape == latent_shape
        assert prompt.dtype == np.float16 and prompt.shape == (model.text.max_tokens, model.text.hidden_size)
        assert mask.dtype == np.uint8 and mask.shape == (model.text.max_tokens,)
        assert ego.dtype == np.float32 and ego.shape == (NUM_FRAMES, 8)
        assert meta["window_start"] == int(key.rsplit("-w", 1)[1]) and meta["scene"] == meta["latents"]["source_key"]
        assert meta["latents"] == {
            "schema": "drivelaw.latents/1", "vae": vae_fp, "text_encoder": text_fp, "num_frames": NUM_FRAMES,
            "width": WIDTH, "height": HEIGHT, "fps": 8.0, "source_key": key.rsplit("-w", 1)[0],
        }  # fmt: skip

    # Online: the deterministic video view of the same clips, through the same models.
    view = VideoView(NUM_FRAMES, WIDTH, HEIGHT, 8.0, history_frames=9, train=False)
    clips = [make_clip_sample(k, num_frames=49, width=WIDTH, height=HEIGHT, seed=s * 100 + i)
             for k, (s, i) in zip(clip_keys[:2], [(0, 0), (0, 1)])]  # fmt: skip
    examples = [view(clip) for clip in clips]
    online = model.vae.encode(torch.stack([e["video"] for e in examples]))
    embeds, masks = model.text([e["prompt"] for e in examples])
    for row, (clip, example) in enumerate(zip(clips, examples)):
        cached = samples[f"{clip['__key__']}-w0"]
        assert decode_json(cached["json"])["prompt"] == example["prompt"]
        torch.testing.assert_close(torch.from_numpy(decode_npy(cached["latent.npy"])).float(), online[row], atol=5e-3, rtol=2e-3)
        torch.testing.assert_close(torch.from_numpy(decode_npy(cached["prompt.npy"])).float(), embeds[row], atol=5e-3, rtol=2e-3)
        assert (decode_npy(cached["prompt_mask.npy"]) == masks[row].numpy()).all()
        np.testing.assert_array_equal(decode_npy(cached["ego.npy"]), decode_npy(clip["ego.npy"])[:NUM_FRAMES])
        late = samples[f"{clip['__key__']}-w32"]
        np.testing.assert_array_equal(decode_npy(late["ego.npy"]), decode_npy(clip["ego.npy"])[32:])
        assert not np.array_equal(decode_npy(late["latent.npy"]), decode_npy(cached["latent.npy"]))


def test_latent_batches_train_without_vae_or_text_encoder(workdir, model, monkeypatch):
    dm = LatentDataModule(train_shards=[str(workdir["out"])], val_shards=[str(workdir["out"])], batch_size=3, num_workers=0)
    dm.setup("fit")
    assert dm.provenance["vae"] == model_fingerprint(model.vae) and "source_key" not in dm.provenance
    batch = next(iter(dm.train_dataloader()))
    assert batch["latents"].shape == (3, 64, 3, 4, 8) and batch["latents"].dtype == torch.float32
    assert batch["prompt_embeds"].shape == (3, 128, 32) and batch["prompt_embeds"].dtype == torch.float32
    assert batch["prompt_mask"].shape == (3, 128) and batch["prompt_mask"].dtype == torch.long
    assert batch["ego"].shape == (3, NUM_FRAMES, 8)
    assert len(batch["prompt"]) == 3 and "Technical" in batch["prompt"][0] and len(batch["key"]) == 3
    assert float(batch["fps"][0]) == 8.0

    def no_vae(*args, **kwargs):
        raise AssertionError("the VAE ran on cached latents")

    calls = model.text.encoder_calls
    monkeypatch.setattr(model.vae, "encode", no_vae)
    loss = model.flow_loss(batch, generator=torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss) and model.text.encoder_calls == calls


def fit_one_step(model: VideoWorldModel, dm: LatentDataModule) -> None:
    trainer = L.Trainer(
        accelerator="cpu", max_steps=1, limit_val_batches=0, logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False,
    )  # fmt: skip
    trainer.fit(model, datamodule=dm)


def test_setup_refuses_latents_of_another_model(workdir, model, monkeypatch):
    folder = [str(workdir["out"])]
    monkeypatch.setattr(VideoVAE, "encode", lambda *a, **k: pytest.fail("the VAE ran on cached latents"))
    fit_one_step(model, LatentDataModule(train_shards=folder, batch_size=2, num_workers=0))  # same models: trains

    other = VideoWorldModel(preset="tiny", pretrained=None, seed=1)
    shards_fp, other_fp = model_fingerprint(model.vae), model_fingerprint(other.vae)
    with pytest.raises(ValueError, match=rf"vae differs \(shards: {shards_fp}, this model: {other_fp}\).*Rerun `drivelaw preprocess`"):
        fit_one_step(other, LatentDataModule(train_shards=folder, batch_size=2, num_workers=0))


def test_shards_of_another_provenance_are_skipped_and_counted(workdir, caplog):
    out_b = workdir["root"] / "b"  # sorts after "a": the first shard's provenance is a's
    code, stdout = run_preprocess(preprocess_args(out_b, workdir["clip_shards"][:1], "--model.init_args.seed=1"))
    assert code == 0 and "clips: 2 written, 0 skipped" in stdout
    fp_a = decode_json(read_samples(workdir["out"])[0]["json"])["latents"]["vae"]
    fp_b = decode_json(read_samples(out_b)[0]["json"])["latents"]["vae"]
    assert fp_a != fp_b

    dm = LatentDataModule(
        train_shards=[str(workdir["out"]), str(out_b)], batch_size=4, num_workers=0, max_skip_fraction=0.5
    )
    dm.setup("fit")
    with caplog.at_level(logging.WARNING, logger="drivelaw.data"):
        keys = [key for batch in dm.train_dataloader() for key in batch["key"]]
    assert len(keys) == 8 and all(key.startswith("clip-") for key in keys)
    skips = dm.datasets["train"].skips
    assert skips.skipped == 2 and list(skips.per_shard) == [str(out_b / "train-latents-000000.tar")]
    assert f"vae {fp_b} (first shard: {fp_a})" in caplog.text


def test_interrupted_preprocess_leaves_nothing_that_looks_complete(workdir, tmp_path, monkeypatch):
    out = tmp_path / "latents"
    original, calls = VideoVAE.encode, []

    def encode_then_interrupt(self, video):
        calls.append(len(video))
        if len(calls) > 1:
            raise KeyboardInterrupt
        return original(self, video)

    monkeypatch.setattr(VideoVAE, "encode", encode_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        run_preprocess(preprocess_args(out, workdir["clip_shards"][:1], "--batch-size", "1", "--samples-per-shard", "5"))
    assert calls == [1, 1] and list(out.iterdir()) == []  # the unfinished shard was dropped

    # A killed run leaves its .tar.tmp: readers do not see it, and a rerun must say --overwrite.
    (out / "train-latents-000000.tar.tmp").write_bytes(b"partial")
    with pytest.raises(FileNotFoundError, match="matches no file"):
        LatentDataModule(train_shards=[str(out)], num_workers=0).setup("fit")
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        assert preprocess_main(preprocess_args(out, workdir["clip_shards"][:1])) == 2
    assert "--overwrite" in stderr.getvalue()
