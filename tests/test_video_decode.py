import numpy as np
import pytest
import torch

from drivelaw.data.video_codec import VideoDecodeError, decode_mp4, encode_mp4
from drivelaw.data.video_view import resize_cover, to_channels_first, uint8_to_model


@pytest.fixture(scope="module")
def mp4():
    rng = np.random.default_rng(0)
    frames = np.repeat(rng.integers(0, 255, (17, 1, 1, 3), dtype=np.uint8), 32, axis=1).repeat(64, axis=2)
    frames[:, :, :8] = np.arange(17, dtype=np.uint8)[:, None, None, None] * 12  # every frame distinct
    return encode_mp4(frames, 8.0)


def test_picked_frames_equal_the_same_frames_of_a_full_decode(mp4):
    full = decode_mp4(mp4, expected_frames=17)
    assert full.shape == (17, 32, 64, 3) and full.flags.c_contiguous
    np.testing.assert_array_equal(decode_mp4(mp4, expected_frames=17, stop_after=5), full[:5])
    for indices in ([3, 4, 5, 6], [10, 2, 2, 7], [16]):
        np.testing.assert_array_equal(decode_mp4(mp4, expected_frames=17, indices=indices), full[indices])


def test_channels_first_decoding_is_the_transposed_decode(mp4):
    full = decode_mp4(mp4)
    np.testing.assert_array_equal(decode_mp4(mp4, expected_frames=17, channels_first=True), full.transpose(3, 0, 1, 2))
    picked = decode_mp4(mp4, expected_frames=17, indices=[9, 1, 1], channels_first=True)
    assert picked.flags.c_contiguous
    np.testing.assert_array_equal(picked, full[[9, 1, 1]].transpose(3, 0, 1, 2))


def test_picking_past_the_end_or_a_short_stream_is_a_decode_error(mp4):
    with pytest.raises(VideoDecodeError, match="17 frames"):
        decode_mp4(mp4, indices=[2, 17])
    with pytest.raises(VideoDecodeError, match="num_frames=20"):
        decode_mp4(mp4, expected_frames=20)
    with pytest.raises(ValueError):
        decode_mp4(mp4, stop_after=3, indices=[1])


def test_channels_first_of_a_crop_view_and_float_conversion_match_torch():
    frames = np.random.default_rng(1).integers(0, 256, (5, 40, 72, 3), dtype=np.uint8)
    crop = resize_cover(frames, 64, 32)  # scaled to 64x36, then center-cropped: a view
    assert crop.base is not None
    video = to_channels_first(crop)
    assert video.is_contiguous()
    torch.testing.assert_close(video, torch.from_numpy(np.ascontiguousarray(crop)).permute(3, 0, 1, 2), rtol=0, atol=0)
    batch = torch.stack([video, video.flip(1)])
    assert torch.equal(uint8_to_model(batch), batch.float().mul_(1 / 127.5).sub_(1.0))
