"""Object labels of the synthetic renderer and the VAE's reconstruction PSNR on them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drivelaw.data import SyntheticData
from drivelaw.data.synth import make_scene
from drivelaw.data.synth.events import EVENT_SCENARIOS, EventMix
from drivelaw.data.synth.render import OBJECT_CLASSES
from drivelaw.lit.vae_objects import object_reconstruction, reconstruct, region_psnr

DAY = {"variant": "day", "weather": "clear"}


def event_scene(kind: str, seed: int, **kwargs):
    mix = EventMix(**{name: float(name == kind) for name in EVENT_SCENARIOS})
    return make_scene(seed, 12, 2.0, 128, 64, events=mix, scenario=DAY, **kwargs)


def share(labels: np.ndarray, name: str) -> float:
    return float((labels == OBJECT_CLASSES.index(name) + 1).mean())


def test_labels_mark_the_objects_and_do_not_change_the_frames():
    red = event_scene("red_light_stop", 1000, object_labels=True)
    assert red.object_labels.shape == red.frames.shape[:3] and red.object_labels.dtype == np.uint8
    assert set(np.unique(red.object_labels)) <= set(range(len(OBJECT_CLASSES) + 1))
    anchor = red.object_labels[3]
    assert share(anchor, "signal") > 0 and share(anchor, "stop_line") > 0  # the light ahead and its line
    lead = event_scene("lead_brake", 1001, object_labels=True)
    assert share(lead.object_labels[3], "vehicle") > 0.005 and share(lead.object_labels[3], "signal") == 0
    plain = event_scene("red_light_stop", 1000)
    assert plain.object_labels is None
    np.testing.assert_array_equal(plain.frames, red.frames)  # labels are drawn beside the frame, not into it
    # Objects are a small part of the picture; most pixels are road, ground and sky.
    assert 0 < (red.object_labels > 0).mean() < 0.1


def test_region_psnr_scores_each_class_on_its_own_pixels():
    generator = torch.Generator().manual_seed(0)
    target = torch.rand(2, 3, 2, 8, 8, generator=generator) * 2 - 1
    labels = torch.zeros(2, 2, 8, 8, dtype=torch.uint8)
    labels[0, 0, :2, :2] = OBJECT_CLASSES.index("vehicle") + 1
    assert all(v == math.inf for k, v in region_psnr(target, target, labels).items() if k in ("frame", "objects", "vehicle"))
    off = target.clone()
    off[0, :, 0, :2, :2] += 0.5  # only the vehicle's pixels are wrong, by 0.5
    psnr = region_psnr(off, target, labels)
    assert psnr["vehicle"] == pytest.approx(10 * math.log10(4 / 0.25)) == psnr["objects"]
    assert psnr["frame"] > psnr["vehicle"] + 10  # the whole frame hides it
    assert psnr["signal"] is None and psnr["stop_line"] is None  # no such pixels


def test_object_reconstruction_scores_a_vae_on_held_out_clips():
    from drivelaw.models.build import build_vae
    from drivelaw.models.presets import video_preset

    torch.manual_seed(0)
    vae = build_vae(video_preset("tiny"))
    data = SyntheticData(train_scenes=1, val_scenes=2, frames=9, width=128, height=64, seed=7)
    report = object_reconstruction(vae, data)
    assert set(report) == {"vae", "codec"} and set(report["vae"]) == {"frame", "objects", *OBJECT_CLASSES}
    assert report["codec"]["frame"] > 30 and report["codec"]["objects"] < report["codec"]["frame"]
    assert report["vae"]["frame"] < 20  # an untrained VAE
    video = torch.rand(1, 3, 9, 64, 128) * 2 - 1
    assert reconstruct(vae, video, single_frames=True).shape == reconstruct(vae, video).shape == video.shape


def test_latent_probe_measures_what_the_features_know_beyond_the_position():
    """scripts/latent_probe.py: cell shares of a label mask, and a probe's R^2 that is near 1 on
    features that hold the target, near or below 0 on noise."""
    import importlib.util
    from pathlib import Path

    script = Path(__file__).parents[1] / "scripts" / "latent_probe.py"
    spec = importlib.util.spec_from_file_location("latent_probe", script)
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)

    mask = torch.zeros(1, 32, 64, dtype=torch.bool)
    mask[0, :16, :8] = True  # half of the first 16 x 16 cell
    assert torch.equal(probe.cell_share(mask, 16), torch.tensor([[0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]))

    generator = torch.Generator().manual_seed(0)
    target = torch.rand(200, 8, generator=generator)
    train = torch.arange(200) < 160
    informative = torch.stack([target, torch.randn(200, 8, generator=generator)], -1)  # (F, cells, 2)
    noise = torch.randn(200, 8, 2, generator=generator)
    assert probe.probe_r2(informative, target, train, steps=300) > 0.9
    assert probe.probe_r2(noise, target, train, steps=300) < 0.1
