"""OpenDV-YouTube converter on a tiny dataset in the real layout (videos/<youtuber>/<videoid>.<ext> +
meta json), and the video view reading its video-only clips."""

from __future__ import annotations

import importlib.util
import json
import pickle

import cv2
import numpy as np
import pytest

from drivelaw.data import VideoClipDataModule
from drivelaw.data.clip import parse_clip
from drivelaw.data.convert.common import DatasetError, EncodeOptions, run_conversion
from drivelaw.data.convert.opendv import OpenDVConverter, VideoFrames
from drivelaw.data.inspect_shards import inspect_shards
from drivelaw.data.pipeline import read_shard
from drivelaw.data.prompts import TEMPLATE_NO_MOTION, motion_prompt
from drivelaw.data.schema import COMMAND_UNKNOWN
from drivelaw.data.video_codec import encode_mp4
from drivelaw.data.video_view import VideoView

FPS = 10.0
WIDTH, HEIGHT = 64, 32
CLIP_S = 2.0

# videoid -> (youtuber, split, seconds of video or None if not downloaded, start / end discard, file extension)
VIDEOS = {
    "J-8DkPzR0kQ": ("Driving Channel", "Train", 7.0, 1.0, 1.0, "mp4"),  # 5 s usable: 2 clips, 1 s tail dropped
    "aB3_xyz1234": ("Driving Channel", "Train", 4.5, 0.5, 0.0, "mkv"),  # 4 s usable: 2 clips
    "valVideo001": ("Night Rider", "Val", 5.0, 0.0, 0.5, "mp4"),  # 4.5 s usable: 2 clips
    "missingVid1": ("Night Rider", "Train", None, 0.0, 0.0, "mp4"),  # listed, never downloaded
    "brokenVid01": ("Night Rider", "Train", 3.0, 0.0, 0.0, "webm"),  # not a video at all
}
CLIPS = {"J-8DkPzR0kQ": [1.0, 3.0], "aB3_xyz1234": [0.5, 2.5], "valVideo001": [0.0, 2.0]}
"""Start (s) of each expected clip."""


def numbered_frame(number: int, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """RGB frame whose 8 vertical bars spell ``number`` in binary (survives lossy coding)."""
    bits = (number >> np.arange(8)) & 1
    return np.repeat(np.repeat(bits * 255, width // 8)[None, :, None], height, 0).repeat(3, 2).astype(np.uint8)


def frame_number(frame: np.ndarray) -> int:
    height, width = frame.shape[:2]
    bars = frame.reshape(height, 8, width // 8, 3).mean(axis=(0, 2, 3)) > 127
    return int(np.sum(bars << np.arange(8)))


def write_video(path, seconds: float) -> None:
    frames = np.stack([numbered_frame(n) for n in range(round(seconds * FPS))])
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".mp4":
        path.write_bytes(encode_mp4(frames, FPS))
    else:  # mkv: same MPEG-4 codec, other container
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (WIDTH, HEIGHT))
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()


def make_dataset(root) -> None:
    meta = []
    for videoid, (youtuber, split, seconds, start, end, ext) in VIDEOS.items():
        path = root / "videos" / youtuber.replace(" ", "_") / f"{videoid}.{ext}"
        if videoid.startswith("broken"):
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(b"\x1aE\xdf\xa3 not really a webm" * 10)
        elif seconds is not None:
            write_video(path, seconds)
        meta.append({
            "id": len(meta) + 1, "youtuber": youtuber, "videoid": videoid, "link": f"https://www.youtube.com/watch?v={videoid}",
            "duration": "0:07", "split": split, "start_discard": start, "end_discard": end, "length": 7,
        })
    write_video(root / "videos" / "Driving_Channel" / "notInTheMeta.mp4", 3.0)  # ignored
    (root / "OpenDV-YouTube.json").write_text(json.dumps(meta, indent=4))


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = tmp_path_factory.mktemp("OpenDV-YouTube")
    make_dataset(root)
    out = root.parent / f"{root.name}-shards"
    converter = OpenDVConverter(root, clip_seconds=CLIP_S)
    report = run_conversion(converter, out, options=EncodeOptions("opendv", 8.0), progress=False)
    return root, out, report


def samples(out, split):
    return [sample for sample, failure in read_shard(str(out / f"{split}-opendv-000000.tar")) if failure is None]


def test_videos_become_clips_after_the_discards(converted):
    root, out, report = converted
    assert sorted(p.name for p in report.written) == ["train-opendv-000000.tar", "val-opendv-000000.tar"]
    assert report.clips == {"train": 4, "val": 2}
    reasons = dict(report.skipped)
    assert set(reasons) == {"opendv-missingVid1", "opendv-brokenVid01"}
    assert reasons["opendv-missingVid1"].startswith("not downloaded: no videos/Night_Rider/missingVid1.{mp4")
    assert "unreadable video" in reasons["opendv-brokenVid01"]
    assert inspect_shards([str(out)], progress=False).ok

    seen = {}
    for split in ("train", "val"):
        for sample in samples(out, split):
            clip = parse_clip(sample)
            meta = clip.meta
            assert "ego.npy" not in sample and clip.ego is None and meta["has_ego"] is False
            assert "ego_shape" not in meta  # video only: no ego, no box
            assert meta["split"] == split and meta["source"] == "opendv" and meta["scene"] == meta["videoid"]
            assert meta["command"] == [COMMAND_UNKNOWN] * meta["num_frames"]
            # [start, start + 2 s) at 10 Hz spans 1.9 s: 16 frames at 8 Hz, timestamps from the video start
            start_us = round(meta["start_s"] * 1e6)
            assert meta["timestamps_us"] == [start_us + 125_000 * k for k in range(16)]
            frames = clip.frames()
            assert frames.shape == (16, HEIGHT, WIDTH, 3)
            # each stored frame is the source frame nearest its timestamp (frame n is at n / 10 s)
            times = np.array([frame_number(f) for f in frames]) / FPS
            np.testing.assert_allclose(times, np.array(meta["timestamps_us"]) / 1e6, atol=0.05 + 1e-9)
            seen.setdefault(meta["videoid"], []).append((clip.key, meta["start_s"], meta["youtuber"]))
    for videoid, starts in CLIPS.items():
        youtuber = VIDEOS[videoid][0]
        assert seen[videoid] == [(f"opendv-{videoid}-{i:04d}", s, youtuber) for i, s in enumerate(starts)]
        assert (VIDEOS[videoid][1] == "Val") == (seen[videoid][0][0] in {s["__key__"] for s in samples(out, "val")})


def test_video_only_clips_read_through_the_video_view_without_motion_terms(converted):
    _, out, _ = converted
    dm = VideoClipDataModule(
        num_frames=9, width=64, height=32, fps=8.0, history_frames=5, val_shards=[str(out / "val-opendv-000000.tar")],
        batch_size=2, num_workers=0,
    )
    dm.setup("validate")
    batch = next(iter(dm.val_dataloader()))
    assert batch["video"].shape == (2, 3, 9, 32, 64) and batch["has_ego"] == [False, False]
    assert batch["key"] == ["opendv-valVideo001-0000", "opendv-valVideo001-0001"]
    assert not batch["ego"].any() and (batch["command"] == COMMAND_UNKNOWN).all()
    expected = motion_prompt(None, 8.0, 5, num_frames=9)
    assert expected.startswith(TEMPLATE_NO_MOTION.split("{")[0])
    for prompt in batch["prompt"]:
        assert prompt == expected
        for motion_term in ("moving at", "Technical", "speed", "turning", "accelerating", "steady", "stopped"):
            assert motion_term not in prompt

    view = VideoView(num_frames=9, width=64, height=32, fps=8.0, history_frames=5, train=True)
    example = view(samples(out, "train")[0])
    assert example["has_ego"] is False and example["prompt"] == expected


def test_frames_are_read_by_seeking_and_grabbing(tmp_path):
    path = tmp_path / "v.mp4"
    write_video(path, 12.0)
    reader = VideoFrames(path)
    try:
        assert reader.ok and reader.fps == FPS and reader.count == 120
        for first, indices in ((90, [0, 3, 7]), (100, [0, 1, 2]), (5, [0, 10]), (119, [0])):  # jump, grab, back, end
            frames = reader.read_from(first, np.array(indices))
            assert [frame_number(f) for f in frames] == [first + i for i in indices]
        with pytest.raises(OSError, match="cannot decode frame 120"):
            list(reader.read_from(120, np.array([0])))
    finally:
        reader.close()


def test_split_filter_and_converter_pickles(converted):
    root, _, _ = converted
    converter = OpenDVConverter(root, clip_seconds=CLIP_S)
    assert [u.name for u in converter.units("val")] == ["valVideo001"]
    assert len(converter.units(None)) == len(VIDEOS)
    assert pickle.loads(pickle.dumps(converter)).units("val") == converter.units("val")


def test_meta_can_live_elsewhere(converted, tmp_path):
    root, _, _ = converted
    meta = tmp_path / "meta" / "OpenDV-YouTube.json"
    meta.parent.mkdir()
    meta.write_text((root / "OpenDV-YouTube.json").read_text())
    assert len(OpenDVConverter(root, meta=str(meta)).units("train")) == 4
    with pytest.raises(DatasetError, match="nope.json .--meta. does not exist"):
        OpenDVConverter(root, meta=str(tmp_path / "nope.json")).units(None)


def _dataset(tmp_path, meta=None, videos=True):
    root = tmp_path / "OpenDV-YouTube"
    (root / "videos").mkdir(parents=True) if videos else root.mkdir()
    if meta is not None:
        (root / "OpenDV-YouTube.json").write_text(json.dumps(meta))
    return root


ENTRY = {"videoid": "valVideo001", "youtuber": "Night Rider", "split": "Val", "start_discard": 0, "end_discard": 0}


@pytest.mark.parametrize(
    "meta, videos, message",
    [
        ([ENTRY], False, "no videos/ folder under .*OpenDV-YouTube.*<videoid>.mp4"),
        (None, True, "no OpenDV-YouTube meta file: looked for .*OpenDV-YouTube.json.*meta_preprocess.py.*--meta"),
        ({"videoid": "x"}, True, "must be a JSON list"),
        ([{"videoid": "x", "split": "Train"}], True, "entry 0 has no youtuber"),
        ([{**ENTRY, "split": "Test"}], True, "split 'Test', expected 'Train' or 'Val'"),
        ([{**ENTRY, "videoid": "../etc"}], True, "YouTube ids are letters"),
        ([ENTRY], True, r"none of the 1 train/val videos .* expected e.g. .*videos/Night_Rider/valVideo001\.\{mp4,webm,mkv\}"),
    ],
)
def test_bad_layouts_are_named(tmp_path, meta, videos, message):
    with pytest.raises(DatasetError, match=message):
        OpenDVConverter(_dataset(tmp_path, meta, videos)).units(None)


def test_missing_root_and_bad_clip_length(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        OpenDVConverter(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="--clip-seconds must be positive"):
        OpenDVConverter(tmp_path, clip_seconds=0)


def test_partial_download_and_too_short_video_are_skipped(tmp_path):
    meta = [ENTRY, {**ENTRY, "videoid": "shortVideo1", "start_discard": 2.0, "end_discard": 2.0}]
    root = _dataset(tmp_path, meta)
    folder = root / "videos" / "Night_Rider"
    folder.mkdir()
    (folder / "valVideo001.f137.mp4.part").write_bytes(b"\0" * 10)
    write_video(folder / "shortVideo1.mp4", 5.0)
    converter = OpenDVConverter(root, clip_seconds=CLIP_S)
    reasons = {}
    for unit in converter.units(None):
        reasons.update({skip.key: skip.reason for skip in converter.clips(unit)})
    assert reasons["opendv-valVideo001"].endswith("(only valVideo001.f137.mp4.part)")
    assert reasons["opendv-shortVideo1"] == "5.0 s long, 2 + 2 s discarded: no full 2 s clip"


def test_a_decode_error_skips_that_clip_and_the_rest_of_the_video(tmp_path, monkeypatch):
    root = _dataset(tmp_path, [ENTRY])
    write_video(root / "videos" / "Night_Rider" / "valVideo001.mp4", 5.0)
    real_read = VideoFrames._read

    def truncated(self, number):  # as if the download stopped after frame 24
        if number >= 25:
            raise OSError(f"cannot decode frame {number}")
        return real_read(self, number)

    monkeypatch.setattr(VideoFrames, "_read", truncated)
    report = run_conversion(OpenDVConverter(root, clip_seconds=1.0), tmp_path / "out", progress=False)
    assert report.clips == {"val": 2}
    assert report.skipped == [
        ("opendv-valVideo001-0002", "OSError: cannot decode frame 25"),
        ("opendv-valVideo001-0003..", "2 clip(s) left after: cannot decode frame 25"),
    ]


CONVERTER_MODULES = ("nuscenes", "nuplan", "navsim", "opendv")


@pytest.mark.skipif(
    not all(importlib.util.find_spec(f"drivelaw.data.convert.{m}") for m in CONVERTER_MODULES),
    reason="the CLI imports all four converter modules",
)
def test_cli_converts_resized_and_inspects(tmp_path, capsys):
    from drivelaw.commands.main import main

    root = _dataset(tmp_path, [ENTRY])
    write_video(root / "videos" / "Night_Rider" / "valVideo001.mp4", 4.0)
    out = tmp_path / "out"
    argv = ["data", "convert", "opendv", "--root", str(root), "--out", str(out), "--clip-seconds", "3", "--width", "32",
            "--height", "16"]
    assert main(argv) == 0
    meta = parse_clip(samples(out, "val")[0]).meta
    assert (meta["width"], meta["height"], meta["num_frames"]) == (32, 16, 24)
    assert "1 clip(s)" in capsys.readouterr().out
    assert main(["data", "convert", "opendv", "--root", str(tmp_path / "nope"), "--out", str(out)]) == 2


def test_a_rerun_with_another_clip_length_is_refused_not_resumed(tmp_path):
    # It printed "written 0 resumed 2" and kept the 2 s clips: the options were never recorded.
    root = tmp_path / "OpenDV-YouTube"
    make_dataset(root)
    out = tmp_path / "out"
    options = EncodeOptions("opendv", 8.0)
    run_conversion(OpenDVConverter(root, clip_seconds=CLIP_S), out, split="val", options=options, progress=False)
    manifest = json.loads((out / "convert-opendv.manifest.json").read_text())
    assert manifest["parameters"]["options"] == {"meta": None, "clip_seconds": CLIP_S}
    with pytest.raises(DatasetError, match=r"options.clip_seconds 2.0 -> 1.0.*--overwrite"):
        run_conversion(OpenDVConverter(root, clip_seconds=1.0), out, split="val", options=options, progress=False)
    again = run_conversion(OpenDVConverter(root, clip_seconds=1.0), out, split="val", options=options, progress=False, overwrite=True)
    assert again.resumed == [] and again.clips == {"val": 4}


def test_a_bad_discard_skips_its_video_and_missing_ones_default_as_driveagi(tmp_path):
    # meta_preprocess.py leaves an empty sheet cell as NaN (json NaN) or "N/A".
    meta = [ENTRY, {**ENTRY, "videoid": "nanDiscard1", "end_discard": float("nan")},
            {**ENTRY, "videoid": "naDiscard01", "start_discard": "N/A"},
            {"videoid": "noDiscards1", "youtuber": "Night Rider", "split": "Train"}]  # fmt: skip
    root = _dataset(tmp_path, meta)
    for videoid in ("valVideo001", "noDiscards1"):
        write_video(root / "videos" / "Night_Rider" / f"{videoid}.mp4", 1.0)
    converter = OpenDVConverter(root, clip_seconds=CLIP_S)
    units = {unit.name: unit for unit in converter.units(None)}
    assert sorted(units) == ["noDiscards1", "valVideo001"]
    assert [key for key, _ in converter.listing_skips] == ["opendv-nanDiscard1", "opendv-naDiscard01"]
    assert "end_discard=nan, expected seconds >= 0" in converter.listing_skips[0][1]
    # DriveAGI's utils/frame_extraction.py: video_info.get("start_discard", 90), .get("end_discard", 60)
    assert (units["noDiscards1"].ref.start_discard, units["noDiscards1"].ref.end_discard) == (90.0, 60.0)
