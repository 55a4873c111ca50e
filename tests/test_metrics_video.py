"""FVD and per-frame FID with random-weight detectors: shapes, ~0 for identical sets, > 0 otherwise,
the printed preprocessing, local-weights errors, and the TorchScript call convention."""

import pytest
import torch
from torch import nn

from drivelaw.metrics import DetectorWeightsError, FrechetInceptionDistance, FrechetVideoDistance, VideoFID
from drivelaw.metrics.fid import InceptionFeatures
from drivelaw.metrics.frechet_metric import FrechetFeatureMetric
from drivelaw.metrics.i3d import InceptionI3d
from drivelaw.metrics.inception_fid import InceptionV3FID

# Small inputs keep the real architectures fast on a CPU; the defaults are 224 (I3D) and 299 (Inception).
I3D_SIZE, FID_SIZE = 32, 75


def videos(seed: int, batch: int = 3, frames: int = 8, size: int = 40, uint8: bool = False) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    clips = torch.rand(batch, 3, frames, size, size + 8, generator=generator) * 2 - 1  # (B, 3, T, H, W) in [-1, 1]
    return ((clips + 1) * 127.5).round().to(torch.uint8) if uint8 else clips


@pytest.fixture(scope="module")
def random_fvd():
    torch.manual_seed(0)
    return FrechetVideoDistance(size=I3D_SIZE, allow_random_weights=True, min_samples=2, verbose=False)


def test_fvd_zero_for_identical_sets_positive_otherwise(random_fvd):
    real = videos(0)
    features = random_fvd.extract(real)
    assert features.shape == (3, 400)
    random_fvd.reset()
    random_fvd.update(real, real=True)
    random_fvd.update(real, real=False)
    same = random_fvd.compute()
    scale = float(random_fvd.real_stats.mean_cov(2)[1].trace())
    assert abs(same) < 1e-6 * scale
    random_fvd.reset()
    random_fvd.update(real, real=True)
    random_fvd.update(videos(1, uint8=True).flip(-1) // 2, real=False)
    assert random_fvd.compute() > 1e-3 * scale


def test_fvd_describe_is_printed(capsys):
    torch.manual_seed(0)
    metric = FrechetVideoDistance(allow_random_weights=True)
    printed = capsys.readouterr().out
    assert "InceptionI3d" in printed and "224x224" in printed and "[-1, 1]" in printed and "401 samples" in printed
    assert metric.describe() in printed and "RANDOM WEIGHTS" in printed


def test_fvd_input_checks(random_fvd):
    with pytest.raises(ValueError, match=r"\(B, 3, T, H, W\)"):
        random_fvd.update(torch.zeros(2, 3, 8, 8), real=True)
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        random_fvd.update(videos(0) * 255, real=True)


def test_missing_weights_give_clear_errors(tmp_path):
    with pytest.raises(DetectorWeightsError, match="i3d_pretrained_400.pt"):
        FrechetVideoDistance(weights=None)
    with pytest.raises(DetectorWeightsError, match="does not exist"):
        FrechetVideoDistance(weights=tmp_path / "i3d_pretrained_400.pt")
    with pytest.raises(DetectorWeightsError, match="i3d_torchscript.pt"):
        FrechetVideoDistance(detector="torchscript")
    with pytest.raises(DetectorWeightsError, match="pt_inception-2015-12-05"):
        FrechetInceptionDistance(weights=None)


def test_i3d_checkpoint_loads_strictly(tmp_path):
    torch.manual_seed(1)
    source = InceptionI3d()
    state = {k: v for k, v in source.state_dict().items() if not k.endswith("num_batches_tracked")}  # old-style file
    path = tmp_path / "i3d_pretrained_400.pt"
    torch.save(state, path)
    metric = FrechetVideoDistance(weights=path, size=I3D_SIZE, min_samples=2, verbose=False)
    loaded = metric.feature_extractor.network.state_dict()
    assert torch.equal(loaded["Mixed_5c.b1b.conv3d.weight"], state["Mixed_5c.b1b.conv3d.weight"])
    assert str(path) in metric.describe()

    del state["logits.conv3d.bias"]
    state["logits.weight"] = torch.zeros(1)
    torch.save(state, path)
    with pytest.raises(DetectorWeightsError, match=r"missing: logits.conv3d.bias[\s\S]*unexpected: logits.weight"):
        FrechetVideoDistance(weights=path, verbose=False)


def test_inception_checkpoint_key_check(tmp_path):
    path = tmp_path / "pt_inception-2015-12-05-6726825d.pth"
    torch.save({"Conv2d_1a_3x3.conv.weight": torch.zeros(32, 3, 3, 3), "AuxLogits.fc.weight": torch.zeros(1)}, path)
    with pytest.raises(DetectorWeightsError, match=r"missing: .*\(471 in all\)[\s\S]*unexpected: AuxLogits.fc.weight"):
        FrechetInceptionDistance(weights=path, verbose=False)
    assert len([k for k in InceptionV3FID().state_dict() if not k.endswith("num_batches_tracked")]) == 472


class TinyScriptedI3D(nn.Module):
    """Stands in for i3d_torchscript.pt: reports what it was called with in its first features."""

    def forward(self, x: torch.Tensor, rescale: bool = False, resize: bool = False, return_features: bool = False):
        y = x.float()
        stats = torch.stack([
            y.amin(dim=(1, 2, 3, 4)), y.amax(dim=(1, 2, 3, 4)), y.mean(dim=(1, 2, 3, 4)),
            torch.full_like(y[:, 0, 0, 0, 0], float(x.shape[3])), torch.full_like(y[:, 0, 0, 0, 0], float(x.shape[4])),
            torch.full_like(y[:, 0, 0, 0, 0], float(rescale)), torch.full_like(y[:, 0, 0, 0, 0], float(resize)),
            torch.full_like(y[:, 0, 0, 0, 0], float(return_features)),
            torch.full_like(y[:, 0, 0, 0, 0], float(x.dtype == torch.uint8)),
        ], dim=1)
        return torch.cat([stats, y.flatten(1)[:, : 400 - stats.shape[1]]], dim=1)


def test_torchscript_detector_call_conventions(tmp_path):
    path = tmp_path / "i3d_torchscript.pt"
    torch.jit.script(TinyScriptedI3D()).save(str(path))
    clips = videos(2, batch=2, size=50)
    ours = FrechetVideoDistance(detector="torchscript", weights=path, min_samples=2, verbose=False)
    low, high, _, height, width, rescale, resize, return_features, is_uint8 = ours.extract(clips)[0, :9].tolist()
    assert (height, width, rescale, resize, return_features, is_uint8) == (224, 224, 0, 0, 1, 0)
    assert -1.0 <= low < -0.9 and 0.9 < high <= 1.0
    assert "rescale=False, resize=False" in ours.describe()

    theirs = FrechetVideoDistance(
        detector="torchscript", weights=path, torchscript_preprocessing="detector", min_samples=2, verbose=False
    )
    low, high, _, height, width, rescale, resize, return_features, is_uint8 = theirs.extract(clips)[0, :9].tolist()
    assert (height, width, rescale, resize, return_features, is_uint8) == (50, 58, 1, 1, 1, 1)
    assert high > 250 and "rescale=True, resize=True" in theirs.describe()
    theirs.update(clips, real=True)
    theirs.update(clips, real=False)
    assert theirs.compute() == pytest.approx(0.0, abs=1e-6)


@pytest.fixture(scope="module")
def random_inception():
    torch.manual_seed(0)
    return InceptionFeatures(None, size=FID_SIZE, allow_random_weights=True)


def test_fid_zero_for_identical_images(random_inception):
    metric = FrechetInceptionDistance(size=FID_SIZE, allow_random_weights=True, min_samples=2, verbose=False)
    metric.feature_extractor = random_inception
    images = videos(3, batch=3)[:, :, 0]  # (3, 3, H, W)
    metric.update(images, real=True)
    metric.update(images, real=False)
    assert abs(metric.compute()) < 1e-6 * float(metric.real_stats.mean_cov(2)[1].trace())


def test_video_fid_feeds_every_frame_and_separates_sets(random_inception, capsys):
    metric = VideoFID(size=FID_SIZE, allow_random_weights=True, min_samples=2, image_batch=4)
    assert "every frame" in capsys.readouterr().out and "75x75" in metric.describe()
    metric.feature_extractor = random_inception
    clips = videos(4, batch=2, frames=2, uint8=True)
    assert metric.extract(clips).shape == (4, 2048)
    metric.update(clips, real=True)
    metric.update(clips.flip(-1) // 3, real=False)
    assert metric.real_stats.num_samples == 4 and metric.fake_stats.num_samples == 4
    # (The 2048-d distance itself costs ~10 s of eigendecompositions on a CPU; it is exercised once,
    # in test_fid_zero_for_identical_images, and separation is checked on cheap features below.)
    real_mean, _ = metric.real_stats.mean_cov(2)
    fake_mean, _ = metric.fake_stats.mean_cov(2)
    assert not torch.allclose(real_mean, fake_mean)


class PixelFeatures(nn.Module):
    """A cheap 12-d feature module: per-channel statistics of uint8 images."""

    num_features = 12

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.double() / 255
        return torch.cat([x.mean((2, 3)), x.std((2, 3)), x.amax((2, 3)), x[:, :, :4, :4].mean((2, 3))], dim=1)


def test_torchmetrics_fid_accepts_the_module_without_torch_fidelity(random_inception):
    from torchmetrics.image.fid import FrechetInceptionDistance as TorchmetricsFID

    assert TorchmetricsFID(feature=random_inception).inception is random_inception  # no torch-fidelity needed
    theirs = TorchmetricsFID(feature=PixelFeatures())
    ours = FrechetFeatureMetric(PixelFeatures(), num_features=12, verbose=False)
    real = videos(5, batch=40, frames=1, size=16, uint8=True)[:, :, 0]
    fake = videos(6, batch=30, frames=1, size=16, uint8=True)[:, :, 0] // 2
    for metric in (theirs, ours):
        metric.update(real, real=True)
        metric.update(fake, real=False)
    assert float(theirs.compute()) == pytest.approx(ours.compute(), rel=1e-5)


def test_detector_stays_in_eval_mode(random_fvd):
    random_fvd.train()
    assert not random_fvd.feature_extractor.training
