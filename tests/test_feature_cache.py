"""``DenoiseStepLatentCache``, ``drivelaw cache-features`` and ``FeatureDataModule``: cached features
equal the online ones, the planner trains from them without the DiT, and shards of another feature
source are refused naming the field."""

from __future__ import annotations

import contextlib
import io
import itertools
import logging
import re
import shlex
from dataclasses import fields
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from webdataset.tariterators import tarfile_samples

from drivelaw.callbacks import DenoiseStepLatentCache
from drivelaw.commands.cache_features import cache_features_main
from drivelaw.commands.lightning import lightning_main
from drivelaw.data import FeatureDataModule, PlanningDataModule
from drivelaw.data.features import AnchoredPlanningView, decode_features
from drivelaw.data.planning_view import PlanningView
from drivelaw.data.schema import decode_json, decode_npy
from drivelaw.data.shard_index import read_index
from drivelaw.lit.planner import ChainedPlanner
from drivelaw.models.text import PromptEncoder
from drivelaw.models.vae import VideoVAE
from drivelaw.models.video_dit import VideoDiT

from helpers import make_clip_sample, write_clip_shards

CONFIGS = Path(__file__).parents[1] / "configs"
WIDTH, HEIGHT = 64, 32
CLIP_KEYS = [f"clip-{s:02d}-{i:03d}" for s in range(2) for i in range(2)]
ANCHOR = 12  # 1.5 s of history at 8 Hz: the deterministic view's first anchor
# Tiny preset at 64x32: 4 DiT blocks of width 64; (4 history + 8 future) latent frames of 2x4 tokens
# (the tiny VAE compresses 16x in space).
LEVELS, TOKENS, DIM = 4, 96, 64

pytestmark = pytest.mark.filterwarnings("ignore:ChainedPlanner.predict_step")


def tiny_planner(**kwargs) -> ChainedPlanner:
    return ChainedPlanner(preset="tiny", video_mode="frozen", normalizer_batches=1, **kwargs)


def cache(planner: ChainedPlanner, clip_shards: list[str], out: Path, dtype: str, batch_size: int = 3) -> None:
    """What `drivelaw cache-features` does, on a hand-built trainer: predict over the train split."""
    dm = PlanningDataModule(width=WIDTH, height=HEIGHT, train_shards=clip_shards, batch_size=batch_size, num_workers=0, predict_split="train")
    dm.view = AnchoredPlanningView(**{f.name: getattr(dm.view, f.name) for f in fields(dm.view)})
    trainer = L.Trainer(
        accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False,
        callbacks=[DenoiseStepLatentCache(str(out), split="train", dtype=dtype)],
    )  # fmt: skip
    trainer.predict(planner, datamodule=dm, return_predictions=False)


def read_samples(folder: Path) -> dict[str, dict]:
    samples = tarfile_samples([{"url": str(p)} for p in sorted(folder.glob("*.tar"))])
    return {s["__key__"]: s for s in samples}


def cached_features(sample: dict) -> torch.Tensor:
    return decode_features(decode_npy(sample["features.npy"]), decode_json(sample["json"])["features"]["dtype"])


def fit_steps(planner: ChainedPlanner, dm: L.LightningDataModule, steps: int = 2) -> L.Trainer:
    trainer = L.Trainer(
        accelerator="cpu", max_steps=steps, limit_val_batches=1, val_check_interval=steps, logger=False,
        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
    )  # fmt: skip
    trainer.fit(planner, datamodule=dm)
    return trainer


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    root = tmp_path_factory.mktemp("features")
    clip_shards = write_clip_shards(root / "clips", shards=2, per_shard=2, num_frames=49, width=WIDTH, height=HEIGHT)
    planner, stdout = tiny_planner(), io.StringIO()
    with contextlib.redirect_stdout(stdout):
        cache(planner, clip_shards, root / "a32", "float32")  # batches of 3 straddle the shards
        cache(planner, clip_shards, root / "a16", "float16", batch_size=1)
    return {"root": root, "clip_shards": clip_shards, "a32": root / "a32", "a16": root / "a16", "stdout": stdout.getvalue()}


@pytest.fixture(scope="module")
def planner():
    return tiny_planner()


def forbid_video_models(monkeypatch) -> None:
    """From now on, any run of the DiT, the VAE or the text encoder fails the test."""
    for cls, name in ((VideoDiT, "forward"), (VideoVAE, "encode"), (PromptEncoder, "forward")):
        monkeypatch.setattr(cls, name, lambda *a, _n=f"{cls.__name__}.{name}", **k: pytest.fail(f"{_n} ran on cached features"))


@pytest.fixture
def no_video_models(monkeypatch):
    forbid_video_models(monkeypatch)


def online_example(key: str) -> dict:
    s, i = int(key[5:7]), int(key[8:11])
    clip = make_clip_sample(key, num_frames=49, width=WIDTH, height=HEIGHT, seed=s * 100 + i)
    return PlanningView(width=WIDTH, height=HEIGHT, train=False)(clip)


def test_cached_features_equal_online_features(workdir, planner):
    samples, halves = read_samples(workdir["a32"]), read_samples(workdir["a16"])
    assert sorted(samples) == sorted(halves) == [f"{k}-a{ANCHOR}" for k in CLIP_KEYS]
    for key in CLIP_KEYS:
        example, cached = online_example(key), samples[f"{key}-a{ANCHOR}"]
        # Online: this example alone, its future noise seeded from its sample key.
        with torch.no_grad():
            online = planner.features(history=example["history"][None], prompts=[example["prompt"]],
                                      noise_keys=[f"{key}-a{ANCHOR}"])  # fmt: skip
        online = torch.cat(online)  # (L, N, D)
        stored = cached_features(cached)
        assert stored.shape == (LEVELS, TOKENS, DIM) and decode_npy(cached["features.npy"]).dtype == np.float32
        # float32: the same numbers up to the rounding of batched matmuls, whatever the batch it was cached in
        torch.testing.assert_close(stored, online, atol=1e-5, rtol=1e-5, msg=key)
        half = cached_features(halves[f"{key}-a{ANCHOR}"])
        assert decode_npy(halves[f"{key}-a{ANCHOR}"]["features.npy"]).dtype == np.float16
        torch.testing.assert_close(half, online, atol=2e-3, rtol=1e-3)

        for name in ("trajectory", "ego_status", "velocity", "acceleration", "command", "history_poses", "agents", "ego_shape"):
            np.testing.assert_array_equal(decode_npy(cached[f"{name}.npy"]), example[name].numpy(), err_msg=name)
        meta = decode_json(cached["json"])
        assert meta["key"] == f"{key}-a{ANCHOR}" and meta["prompt"] == example["prompt"]
        assert meta["source_key"] == key and meta["anchor_index"] == ANCHOR and meta["anchor_timestamp_us"] == 1_500_000
        assert meta["source"] == "handmade" and meta["scene"] == key and meta["source_schema"] == "drivelaw.clip/1"
        record = meta["features"]
        assert record["schema"] == "drivelaw.features/1" and record["dtype"] == "float32"
        assert (record["blocks"], record["pool"], record["denoise_step"], record["sampling_steps"]) == ([0, 1, 2, 3], 1, 1, 30)
        assert record["feature_sigma"] == 1.0  # the first level of any schedule
        assert (record["levels"], record["tokens"], record["dim"], record["future_latent_frames"]) == (LEVELS, TOKENS, DIM, 8)
        lanes = decode_json(cached["map.json"])["lane_centerlines"]
        np.testing.assert_array_equal(np.asarray(lanes[0], np.float32), example["map"]["lane_centerlines"][0])


def test_feature_batches_train_the_planner_without_the_dit(workdir, no_video_models, tmp_path):
    folder = [str(workdir["a32"])]
    dm = FeatureDataModule(train_shards=folder, val_shards=folder, batch_size=2, num_workers=0)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert "history" not in batch and len(batch["key"]) == 2 and len(batch["prompt"]) == 2
    assert "map" not in batch and len(next(iter(dm.val_dataloader()))["map"]) == 2  # evaluation only: decoding it was 75 %
    assert isinstance(batch["features"], list) and len(batch["features"]) == LEVELS
    assert all(f.shape == (2, TOKENS, DIM) and f.dtype == torch.float32 for f in batch["features"])
    names = ("trajectory", "ego_status", "velocity", "acceleration", "command", "history_poses", "agents", "ego_shape")
    shapes = {name: tuple(batch[name].shape) for name in names}
    assert shapes == {"trajectory": (2, 8, 3), "ego_status": (2, 8), "velocity": (2, 2), "acceleration": (2, 2),
                      "command": (2, 4), "history_poses": (2, 4, 3), "agents": (2, 9, 2, 8), "ego_shape": (2, 3)}  # fmt: skip

    trainer = fit_steps(tiny_planner(), FeatureDataModule(train_shards=folder, val_shards=folder, batch_size=2, num_workers=0))
    assert trainer.global_step == 2 and torch.isfinite(trainer.callback_metrics["train/action_loss"])
    assert "val/l2_avg" in trainer.callback_metrics

    # The checkpoint records the planning view the features came from (the data module's hyperparameters
    # hold none of it), and the NAVSIM agent reads its frame size and rates there.
    from drivelaw.integrations.navsim import planning_view

    trainer.save_checkpoint(tmp_path / "planner.ckpt")
    assert "width" not in torch.load(tmp_path / "planner.ckpt", weights_only=True)["datamodule_hyper_parameters"]
    assert planning_view(str(tmp_path / "planner.ckpt")) == {"width": WIDTH, "height": HEIGHT, "history_frames": 4, "history_rate_hz": 2.0,
                                                            "future_poses": 8, "future_rate_hz": 2.0}  # fmt: skip


def test_an_ego_prior_fits_its_moments_from_the_feature_batches(workdir, no_video_models):
    folder = [str(workdir["a32"])]
    dm = FeatureDataModule(train_shards=folder, val_shards=folder, batch_size=2, num_workers=0)
    planner = tiny_planner(ego_prior=True)  # fitted on the first training batch
    fit_steps(planner, dm)
    dm.setup("fit")
    ego = torch.cat([batch["ego_status"] for batch in itertools.islice(dm.train_dataloader(), 1)])
    torch.testing.assert_close(planner.ego_prior.ego_mean, ego[:, :4].mean(0))
    assert bool(planner.normalizer.fitted) and torch.isfinite(planner.ego_prior.ego_std).all()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"denoise_step": 2}, r"denoise_step differs \(shards: 1, this planner: 2\).*--model\.init_args\.denoise_step=1"),
        ({"feature_blocks": [0, 2]}, r"blocks differs \(shards: \[0, 1, 2, 3\], this planner: \[0, 2\]\).*feature_blocks=\[0,1,2,3\]"),
        ({"seed": 1}, r"dit differs \(shards: \w{16}, this planner: \w{16}\).*rerun `drivelaw cache-features`"),
        ({"video_mode": "isolated"}, r"video_mode='isolated' trains the Video DiT.*video_mode_frozen\.yaml"),
    ],
)
def test_shards_of_another_feature_source_are_refused_at_setup(workdir, kwargs, message, no_video_models):
    planner = ChainedPlanner(**{"preset": "tiny", "video_mode": "frozen", "normalizer_batches": 1, **kwargs})
    with pytest.raises(ValueError, match=message):
        fit_steps(planner, FeatureDataModule(train_shards=[str(workdir["a32"])], batch_size=2, num_workers=0), steps=1)


def test_samples_of_another_provenance_are_skipped_and_counted(workdir, caplog):
    other = workdir["root"] / "b32"  # sorts after a32: the first shard's provenance is a32's
    with contextlib.redirect_stdout(io.StringIO()):
        cache(tiny_planner(denoise_step=2), workdir["clip_shards"][:1], other, "float32")
    dm = FeatureDataModule(train_shards=[str(workdir["a32"]), str(other)], batch_size=4, num_workers=0, max_skip_fraction=0.5)
    dm.setup("fit")
    with caplog.at_level(logging.WARNING, logger="drivelaw.data"):
        keys = [key for batch in dm.train_dataloader() for key in batch["key"]]
    assert sorted(keys) == [f"{k}-a{ANCHOR}" for k in CLIP_KEYS]
    skips = dm.datasets["train"].skips
    assert skips.skipped == 2 and list(skips.per_shard) == [str(other / "train-features-r0-000000.tar")]
    assert "denoise_step=2 (first shard: 1)" in caplog.text


def size_report(stdout: str) -> tuple[int, int, int]:
    """(bytes per sample, their features part, samples in the projection) from the cache's report."""
    per_sample = re.search(r"feature cache: ([\d,]+) bytes per sample = features (\d+) x (\d+) x (\d+) x (\d+) B \(\w+\) = ([\d,]+) B", stdout)
    projected = re.search(r"projected size of the train split: (\d+) sample\(s\) x ([\d,]+) B = ", stdout)
    assert per_sample and projected, stdout
    total, levels, tokens, dim, itemsize, features = (int(g.replace(",", "")) for g in per_sample.groups())
    assert features == levels * tokens * dim * itemsize and (levels, tokens, dim) == (LEVELS, TOKENS, DIM)
    assert int(projected.group(2).replace(",", "")) == total
    return total, features, int(projected.group(1))


def test_size_per_sample_and_projection_are_printed(workdir, planner, tmp_path, capsys):
    cache(planner, workdir["clip_shards"][:1], tmp_path / "f16", "float16")
    stdout = capsys.readouterr().out
    assert "feature cache: train split, 2 clip(s) in 1 shard(s)" in stdout
    assert f"features 4 x 96 x 64 x 2 B (float16) = {LEVELS * TOKENS * DIM * 2:,} B" in stdout
    assert "feature cache: 2 sample(s) in 1 shard(s)" in stdout
    half, half_features, samples = size_report(stdout)
    assert half_features == LEVELS * TOKENS * DIM * 2 and samples == 2
    full, full_features, samples = size_report(workdir["stdout"])  # the float32 cache of the fixture
    assert full_features == LEVELS * TOKENS * DIM * 4 and samples == 4
    assert abs((full - half) - LEVELS * TOKENS * DIM * 2) <= 512  # up to the features member's tar padding
    # The number is what a sample takes in its shard (the tar adds end blocks and record padding).
    for folder, total, count in ((tmp_path / "f16", half, 2), (workdir["a32"], full, 4)):
        size = sum(p.stat().st_size for p in folder.glob("*.tar"))
        assert 0 <= size - count * total < 10240 + 1024


def test_cli_caches_and_its_printed_fit_command_trains(workdir, tmp_path, monkeypatch):
    monkeypatch.setenv("DRIVELAW_CACHE", str(tmp_path / "cache"))
    out, clips = tmp_path / "features", workdir["clip_shards"]
    base = ["--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "ablations" / "video_mode_frozen.yaml"),
            "--config", str(CONFIGS / "tiny.yaml"), "--model.init_args.vae=null", "--out", str(out), "--blocks", "0,2", "--pool", "2", "--dtype", "bfloat16",
            "--data.init_args.source=shards", f"--data.init_args.train_shards=[{','.join(clips)}]",
            f"--data.init_args.val_shards=[{clips[0]}]", f"--data.init_args.width={WIDTH}",
            f"--data.init_args.height={HEIGHT}", "--data.init_args.num_workers=0", f"--trainer.default_root_dir={tmp_path}"]  # fmt: skip
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert cache_features_main([*base, "--split", "train"]) == 0
        assert cache_features_main([*base, "--split", "val"]) == 0
    text = stdout.getvalue()
    assert sorted(p.name for p in out.glob("*.tar")) == ["train-features-r0-000000.tar", "val-features-r0-000000.tar"]
    assert all(read_index(shard)["samples"] > 0 for shard in out.glob("*.tar"))  # indexed as written
    assert "features 2 x 24 x 64 x 2 B (bfloat16)" in text and f"feature shards: {out}" in text

    # bfloat16, blocks 0 and 2, pooled by 2 (2x4 -> 1x2 tokens per frame), tiny's 10-step schedule.
    sample = read_samples(out)[f"clip-00-000-a{ANCHOR}"]
    assert decode_npy(sample["features.npy"]).dtype == np.uint16
    reference = ChainedPlanner(preset="tiny", video_mode="frozen", sampling_steps=10, feature_blocks=[0, 2], feature_pool=2)
    example = online_example("clip-00-000")
    with torch.no_grad():
        online = torch.cat(reference.features(history=example["history"][None], prompts=[example["prompt"]],
                                              noise_keys=[f"clip-00-000-a{ANCHOR}"]))  # fmt: skip
    torch.testing.assert_close(cached_features(sample), online, atol=2e-2, rtol=1e-2)

    # The training command it printed, as a user would paste it (2 steps here), with no video model run.
    forbid_video_models(monkeypatch)
    command = text[text.rindex("train from them"):].split("\n", 1)[1].replace("\\\n", " ")
    args = shlex.split(command)
    assert args[:2] == ["drivelaw", "fit"] and "drivelaw.data.FeatureDataModule" in args
    assert "--model.init_args.feature_blocks=[0,2]" in args and "--model.init_args.feature_pool=2" in args
    extra = ["--trainer.max_steps=2", "--trainer.logger=lightning.pytorch.loggers.CSVLogger",
             f"--trainer.logger.init_args.save_dir={tmp_path}", f"--trainer.default_root_dir={tmp_path}",
             "--data.num_workers=0", "--trainer.val_check_interval=2"]  # fmt: skip
    with contextlib.redirect_stdout(io.StringIO()):
        assert lightning_main([*args[1:], *extra]) == 0

    # A second run into the same folder must say --overwrite.
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        assert cache_features_main([*base, "--split", "train"]) == 2
    assert "--overwrite" in stderr.getvalue()


@pytest.mark.parametrize("workers, batch", [(0, 8), (1, 2)])  # 1: uint8 frames through the workers' shared batch slots
def test_cli_caches_every_anchor_with_anchors_all(workdir, tmp_path, monkeypatch, workers, batch):
    monkeypatch.setenv("DRIVELAW_CACHE", str(tmp_path / "cache"))
    out, clips = tmp_path / "all", workdir["clip_shards"][:1]
    base = ["--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "ablations" / "video_mode_frozen.yaml"),
            "--config", str(CONFIGS / "tiny.yaml"), "--model.init_args.vae=null", "--out", str(out), "--blocks", "0",
            "--data.init_args.source=shards", f"--data.init_args.train_shards=[{','.join(clips)}]",
            f"--data.init_args.width={WIDTH}", f"--data.init_args.height={HEIGHT}", f"--data.init_args.num_workers={workers}",
            f"--data.init_args.batch_size={batch}", f"--trainer.default_root_dir={tmp_path}", "--anchors", "all"]  # fmt: skip
    with contextlib.redirect_stdout(io.StringIO()):
        assert cache_features_main(base) == 0
    keys = sorted(read_samples(out))
    # 49 frames at 8 Hz (0..6 s): 1.5 s of history and 4 s of future leave anchors 12..16 (5 per clip).
    clip_keys = [k for k in CLIP_KEYS if k.startswith("clip-00")]
    assert keys == sorted(f"{k}-a{anchor}" for k in clip_keys for anchor in range(12, 17))


def test_caching_one_synthetic_split_renders_that_split_only(tmp_path, monkeypatch):
    """The tiny chain's recipe (tiny_planner.yaml) at 2 clips: `--split test` on another world seed
    renders the test split and nothing else (it used to render train and val too)."""
    monkeypatch.setenv("DRIVELAW_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "features"
    args = ["--config", str(CONFIGS / "stage3.yaml"), "--config", str(CONFIGS / "tiny.yaml"),
            "--config", str(CONFIGS / "tiny_planner.yaml"), "--model.init_args.vae=null", "--model.init_args.video_checkpoint=none",
            "--data.init_args.synthetic.test_scenes=2", "--data.init_args.synthetic.seed=202", "--data.init_args.synthetic.workers=1",
            "--data.init_args.num_workers=0", f"--trainer.default_root_dir={tmp_path}", "--out", str(out), "--split", "test"]  # fmt: skip
    with contextlib.redirect_stdout(io.StringIO()):
        assert cache_features_main(args) == 0
    assert [p.name.split("-")[0] for p in (tmp_path / "cache" / "synthetic").iterdir() if p.is_dir()] == ["test"]
    samples = read_samples(out)
    assert sorted(samples) == ["test-s202-000000-a3", "test-s202-000001-a3"]  # 1.5 s of history at 2 Hz
    # feature_tokens: history: the 4 history latent frames of the 4x8 grid (128x64 at 16x), 4 blocks
    assert cached_features(samples["test-s202-000000-a3"]).shape == (4, 4 * 4 * 8, 64)


def test_feature_shards_of_another_schedule_are_refused():
    from drivelaw.lit.shard_provenance import check_feature_provenance, feature_source_provenance

    made = ChainedPlanner(preset="tiny", video_mode="frozen", sampling_steps=10)
    provenance = {"schema": "drivelaw.features/1", **feature_source_provenance(made)}
    assert provenance["schedule"]["shift_terminal"] == 0.1 and provenance["sampling_shift"] is None
    check_feature_provenance(provenance, made)
    shifted = ChainedPlanner(preset="tiny", video_mode="frozen", sampling_steps=10, sampling_shift=3.0)
    from drivelaw.errors import ConfigError

    with pytest.raises(ConfigError, match="sampling_shift differs.*--model.init_args.sampling_shift=null"):  # one CLI line
        check_feature_provenance(provenance, shifted)


def test_feature_probe_reads_the_cache_and_fits_a_linear_future(workdir):
    import importlib.util

    script = Path(__file__).parents[1] / "scripts" / "feature_probe.py"
    spec = importlib.util.spec_from_file_location("feature_probe", script)
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    split = probe.read_split([str(workdir["a32"] / "*.tar")], batch_size=2)
    assert len(split["ego"]) == len(CLIP_KEYS) and split["pooled"].shape == (len(CLIP_KEYS), LEVELS * DIM)
    assert probe.ego_basis(split["ego"]).shape == (len(CLIP_KEYS), 30)
    # A future that is a linear function of the inputs is recovered exactly on unseen examples.
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(64, 5, generator=generator)
    y = (x @ torch.randn(5, 16, generator=generator)).view(64, 8, 2)
    error = probe.ridge_l2_3s(x[:48], y[:48], x[48:], y[48:], alpha=1e-6)
    assert error.shape == (16,) and error.max() < 1e-3
