import numpy as np
import pytest
import torch

from drivelaw.data.collate import collate_clips
from drivelaw.data.ego import driving_commands, interpolate_poses, nearest_frames, to_ego_frame
from drivelaw.data.features import decode_planning_fields, encode_planning_fields
from drivelaw.data.planning_view import PlanningView
from drivelaw.data.schema import (
    COMMAND_LEFT,
    COMMAND_RIGHT,
    COMMAND_STRAIGHT,
    COMMAND_UNKNOWN,
    DEFAULT_EGO,
    NAVSIM_EGO,
    SchemaError,
    decode_json,
    encode_json,
    encode_npy,
)

from helpers import arc_ego, make_clip_sample


def test_to_ego_frame_puts_a_point_ahead_on_plus_x_and_left_on_plus_y():
    anchor = np.array([10.0, 5.0, np.pi / 2])  # facing world +y
    ahead_left = np.array([[9.0, 8.0, np.pi]])  # 3 m ahead, 1 m to the left, facing world -x
    np.testing.assert_allclose(to_ego_frame(ahead_left, anchor), [[3.0, 1.0, np.pi / 2]], atol=1e-9)


def test_interpolation_does_not_spin_across_pi():
    poses = np.array([[0, 0, np.pi - 0.1], [1, 0, -np.pi + 0.1]])
    yaw = interpolate_poses(np.array([0, 10]), poses, np.array([5]))[0, 2]
    assert abs(abs(yaw) - np.pi) < 1e-6


def test_nearest_frames_refuses_a_gap():
    with pytest.raises(ValueError, match="no frame within"):
        nearest_frames(np.array([0, 500_000, 2_000_000]), np.array([1_200_000]), tolerance_us=100_000)


@pytest.mark.parametrize(
    "yaw_rate, command", [(0.0, COMMAND_STRAIGHT), (0.25, COMMAND_LEFT), (-0.25, COMMAND_RIGHT), (0.02, COMMAND_STRAIGHT)]
)
def test_commands_follow_the_future_path(yaw_rate, command):
    ego = arc_ego(49, 8.0, speed=8.0, yaw_rate=yaw_rate)
    timestamps = np.arange(49) * 125_000
    commands = driving_commands(ego, timestamps)
    assert (commands[:16] == command).all()
    assert (commands[-7:] == COMMAND_UNKNOWN).all()  # less than 1 s of future left


def test_straight_constant_speed_clip_gives_y_zero_and_x_equal_v_t():
    view = PlanningView(width=64, height=32, train=False)
    example = view(make_clip_sample(num_frames=49, speed=8.0, yaw_rate=0.0))
    trajectory = example["trajectory"].numpy()
    times = np.arange(1, 9) * 0.5
    assert trajectory.shape == (8, 3)
    np.testing.assert_allclose(trajectory[:, 0], 8.0 * times, atol=1e-3)
    np.testing.assert_allclose(trajectory[:, 1:], 0.0, atol=1e-3)
    np.testing.assert_allclose(example["history_poses"][:, 0].numpy(), -8.0 * np.array([1.5, 1.0, 0.5, 0.0]), atol=1e-3)
    np.testing.assert_allclose(example["velocity"].numpy(), [8.0, 0.0])
    assert example["command"].tolist() == [0, 1, 0, 0]
    assert example["history"].shape == (3, 4, 32, 64)


def test_left_arc_bends_the_trajectory_left_with_growing_heading():
    example = PlanningView(width=64, height=32, train=False)(make_clip_sample(num_frames=49, speed=8.0, yaw_rate=0.2))
    trajectory = example["trajectory"].numpy()
    assert (np.diff(trajectory[:, 1]) > 0).all() and (np.diff(trajectory[:, 2]) > 0).all()
    np.testing.assert_allclose(trajectory[-1, 2], 0.2 * 4.0, atol=1e-3)


def test_agents_and_map_come_in_the_anchor_frame():
    example = PlanningView(width=64, height=32, train=False)(make_clip_sample(num_frames=49, speed=8.0))
    agents = example["agents"].numpy()
    assert agents.shape == (9, 2, 8)
    assert agents[0, 0, 0] == 1 and agents[0, 1, 0] == 0  # second row is padding
    # the agent is +30 m, +30 m in world from the ego at every frame; the anchor faces yaw 0.3
    yaw = 0.3
    expected = [np.cos(yaw) * 30 + np.sin(yaw) * 30, -np.sin(yaw) * 30 + np.cos(yaw) * 30]
    np.testing.assert_allclose(agents[0, 0, 1:3], expected, atol=1e-3)
    assert example["map"]["drivable_area"][0].shape == (4, 2)


def test_too_short_clip_names_what_the_view_needs():
    with pytest.raises(ValueError, match="clip too short"):
        PlanningView(width=64, height=32)(make_clip_sample(num_frames=17))


# ---------------------------------------------------------------------------------------------
# The ego box through the planning view, collate and derived shards
# ---------------------------------------------------------------------------------------------


def clip_with_meta(key: str = "clip-000", **changes) -> dict:
    sample = make_clip_sample(key, num_frames=49, speed=8.0)
    meta = {**decode_json(sample["json"]), **changes}
    return {**sample, "json": encode_json(meta)}


def test_planning_examples_carry_their_clips_ego_box_and_batches_stack_them():
    view = PlanningView(width=64, height=32, train=False)
    navsim = view(clip_with_meta("clip-a", ego_shape=NAVSIM_EGO.to_json()))
    old_navsim = view(clip_with_meta("clip-b", source="navsim"))  # converted before json["ego_shape"]
    handmade = view(clip_with_meta("clip-c"))  # unknown source, no box: the ST-P3 size, centred
    assert navsim["ego_shape"].dtype == torch.float32 and navsim["ego_shape"].shape == (3,)
    batch = collate_clips([navsim, old_navsim, handmade])
    expected = np.stack([NAVSIM_EGO.as_array(), NAVSIM_EGO.as_array(), DEFAULT_EGO.as_array()])
    np.testing.assert_array_equal(batch["ego_shape"].numpy(), expected)  # (B, 3)


def test_derived_samples_keep_the_ego_box_and_older_ones_read_their_sources():
    example = PlanningView(width=64, height=32, train=False)(clip_with_meta(ego_shape=NAVSIM_EGO.to_json()))
    stored = encode_planning_fields(example)
    assert "ego_shape.npy" in stored
    decoded = decode_planning_fields(stored, meta={}, with_map=False)
    np.testing.assert_array_equal(decoded["ego_shape"].numpy(), NAVSIM_EGO.as_array())
    older = {name: value for name, value in stored.items() if name != "ego_shape.npy"}  # a cache from before the box
    np.testing.assert_array_equal(decode_planning_fields(older, {"source": "navsim"}, with_map=False)["ego_shape"].numpy(),
                                  NAVSIM_EGO.as_array())  # fmt: skip
    np.testing.assert_array_equal(decode_planning_fields(older, {}, with_map=False)["ego_shape"].numpy(), DEFAULT_EGO.as_array())
    broken = {**stored, "ego_shape.npy": encode_npy(np.float32([5.0, 0.0, 1.0]))}
    with pytest.raises(SchemaError, match=r"ego_shape.npy is \[5.0, 0.0, 1.0\]: length and width must be positive"):
        decode_planning_fields(broken, {}, with_map=False)
