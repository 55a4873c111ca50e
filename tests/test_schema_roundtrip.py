import json

import numpy as np
import pytest
from webdataset.tariterators import tarfile_samples

from drivelaw.data.clip import parse_clip
from drivelaw.data.schema import (
    DEFAULT_EGO,
    NAVSIM_EGO,
    NUSCENES_EGO,
    SYNTHETIC_EGO,
    EgoShape,
    SchemaError,
    decode_json,
    decode_npy,
    ego_shape_of,
    encode_npy,
    validate_meta,
)
from drivelaw.data.video_codec import VideoDecodeError, decode_mp4, encode_mp4
from drivelaw.data.writer import ShardSink

from helpers import make_clip_sample


def test_clip_round_trips_through_a_shard(tmp_path):
    sample = make_clip_sample("clip-a", num_frames=17, width=64, height=32)
    with ShardSink(tmp_path, "train", "handmade", max_count=10) as sink:
        sink.write(sample)
    assert [p.name for p in sink.written] == ["train-handmade-000000.tar"]
    (read,) = list(tarfile_samples([{"url": str(sink.written[0])}]))
    clip = parse_clip(read)
    assert clip.key == "clip-a"
    assert clip.meta == decode_json(sample["json"])
    np.testing.assert_array_equal(clip.ego, np.load(__import__("io").BytesIO(sample["ego.npy"])))
    assert clip.agents.shape == (17, 2, 8) and clip.agents.dtype == np.float32
    assert clip.map["lane_centerlines"] == [[[0, 0], [50, 0]]]
    frames = clip.frames()
    assert frames.shape == (17, 32, 64, 3) and frames.dtype == np.uint8


def test_mp4_codec_is_lossy_but_close_and_rgb_ordered():
    frames = np.zeros((9, 32, 64, 3), np.uint8)
    frames[..., 0] = 200  # pure red must stay red, not turn blue (BGR mix-up)
    decoded = decode_mp4(encode_mp4(frames, 8.0), expected_frames=9)
    assert np.abs(decoded.astype(int) - frames).mean() < 6
    assert decoded[..., 0].mean() > 150 and decoded[..., 2].mean() < 50


def test_unfinished_shard_is_never_left_under_its_final_name(tmp_path):
    sample = make_clip_sample("clip-a", num_frames=9)
    with pytest.raises(RuntimeError), ShardSink(tmp_path, "train", "handmade") as sink:
        sink.write(sample)
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "change, message",
    [
        ({"schema": "other/2"}, "schema"),
        ({"split": "dev"}, "split"),
        ({"num_frames": 3}, "timestamps_us"),
        ({"fps": "8"}, "fps"),
    ],
)
def test_meta_errors_name_the_field(change, message):
    meta = decode_json(make_clip_sample(num_frames=9)["json"])
    meta.update(change)
    with pytest.raises(SchemaError, match=message):
        validate_meta(meta)


def test_key_with_a_dot_is_refused():
    with pytest.raises(ValueError, match="must not contain"):
        make_clip_sample("clip.a", num_frames=9)


def test_reversed_timestamps_are_refused_with_their_reason():
    meta = decode_json(make_clip_sample(num_frames=9)["json"])
    meta["timestamps_us"] = meta["timestamps_us"][::-1]
    with pytest.raises(SchemaError, match="strictly increasing: entry 1"):
        validate_meta(meta)


def test_non_finite_agents_and_map_coordinates_are_refused():
    sample = make_clip_sample(num_frames=9)
    agents = decode_npy(sample["agents.npy"])
    agents[3, 0, 1] = np.nan
    with pytest.raises(SchemaError, match="agents.npy holds NaN"):
        parse_clip({**sample, "agents.npy": encode_npy(agents)})
    for bad in (float("nan"), float("inf"), "3.0"):
        broken = {"drivable_area": [[[0.0, 0.0], [10.0, bad], [0.0, 5.0]]], "lane_centerlines": []}
        with pytest.raises(SchemaError, match="drivable_area"):
            parse_clip({**sample, "map.json": json.dumps(broken).encode()})
    assert parse_clip(sample).agents is not None  # the untouched sample still parses


def test_a_json_claiming_more_frames_than_the_mp4_holds_is_refused_for_every_window():
    frames = np.zeros((9, 32, 64, 3), np.uint8)
    mp4 = encode_mp4(frames, 8.0)
    for stop_after in (None, 3):  # a short window never reaches the real end, and is refused all the same
        with pytest.raises(VideoDecodeError, match="container says 9 frames, json says num_frames=17"):
            decode_mp4(mp4, expected_frames=17, stop_after=stop_after)
    assert decode_mp4(mp4, expected_frames=9, stop_after=3).shape[0] == 3


# ---------------------------------------------------------------------------------------------
# The ego box (json["ego_shape"])
# ---------------------------------------------------------------------------------------------


def with_ego_shape(sample: dict, ego_shape) -> dict:
    meta = decode_json(sample["json"])
    meta["ego_shape"] = ego_shape
    return {**sample, "json": json.dumps(meta).encode()}


def test_ego_shape_round_trips_through_a_shard(tmp_path):
    sample = with_ego_shape(make_clip_sample("clip-a", num_frames=9), NAVSIM_EGO.to_json())
    with ShardSink(tmp_path, "train", "handmade", max_count=10) as sink:
        sink.write(sample)
    (read,) = list(tarfile_samples([{"url": str(sink.written[0])}]))
    clip = parse_clip(read)
    assert clip.meta["ego_shape"] == {"length": 5.176, "width": 2.297, "pose_to_center": 1.461}
    assert clip.ego_shape == NAVSIM_EGO
    np.testing.assert_array_equal(clip.ego_shape.as_array(), np.float32([5.176, 2.297, 1.461]))


def test_a_clip_without_ego_shape_reads_its_sources_box_or_the_centred_default():
    meta = decode_json(make_clip_sample(num_frames=9)["json"])
    assert "ego_shape" not in meta
    validate_meta(meta)  # older shards stay valid
    assert ego_shape_of(meta) == DEFAULT_EGO == EgoShape(4.084, 1.85, 0.0)  # source "handmade"
    assert ego_shape_of({**meta, "source": "nuscenes"}) == NUSCENES_EGO == EgoShape(4.084, 1.85, 0.96 + 0.5)
    assert ego_shape_of({**meta, "source": "navsim"}) == ego_shape_of({**meta, "source": "nuplan"}) == NAVSIM_EGO
    assert ego_shape_of({**meta, "source": "synthetic"}) == SYNTHETIC_EGO
    assert ego_shape_of({}) == DEFAULT_EGO  # a derived sample's json without clip meta


@pytest.mark.parametrize(
    "ego_shape, message",
    [
        ({"length": 5.0, "width": 2.0}, r"ego_shape is \['length', 'width'\], expected an object with"),
        ([5.0, 2.0, 1.0], "ego_shape is list"),
        ({"length": 0.0, "width": 2.0, "pose_to_center": 0.0}, "ego_shape.length is 0.0 m; the ego box needs a positive length"),
        ({"length": 5.0, "width": -2.0, "pose_to_center": 0.0}, "ego_shape.width is -2.0"),
        ({"length": 5.0, "width": 2.0, "pose_to_center": float("nan")}, "ego_shape.pose_to_center is nan, expected a finite"),
        ({"length": "5", "width": 2.0, "pose_to_center": 0.0}, "ego_shape.length is '5'"),
        ({"length": True, "width": 2.0, "pose_to_center": 0.0}, "ego_shape.length is True"),
    ],
)
def test_bad_ego_shapes_are_refused_naming_the_field(ego_shape, message):
    meta = decode_json(make_clip_sample(num_frames=9)["json"])
    meta["ego_shape"] = ego_shape
    with pytest.raises(SchemaError, match=message):
        validate_meta(meta)


def test_a_video_only_clip_with_an_ego_shape_is_refused():
    meta = {**decode_json(make_clip_sample(num_frames=9)["json"]), "has_ego": False, "ego_shape": NUSCENES_EGO.to_json()}
    with pytest.raises(SchemaError, match='has an ego_shape but says "has_ego": false'):
        validate_meta(meta)


@pytest.mark.parametrize("array", [np.arange(24, dtype=np.float32).reshape(2, 3, 4), np.asfortranarray(np.arange(6.0).reshape(2, 3)),
                                   np.zeros((0, 5), np.float16), np.array([True, False]), np.array(["ab", "c"])])  # fmt: skip
def test_decode_npy_reads_what_np_load_reads_writable(array):
    for _ in range(2):  # the second read takes the parsed header from the cache
        decoded = decode_npy(encode_npy(array))
        assert decoded.dtype == array.dtype and decoded.shape == array.shape and np.array_equal(decoded, array)
        assert decoded.flags.writeable


def test_decode_npy_fails_on_bad_bytes_as_np_load_does():
    with pytest.raises(ValueError, match="expected 40 bytes got 36"):
        decode_npy(encode_npy(np.zeros(10, np.float32))[:-4])
    with pytest.raises(ValueError, match="pickled"):
        decode_npy(b"garbage")
    with pytest.raises(EOFError):
        decode_npy(b"")
