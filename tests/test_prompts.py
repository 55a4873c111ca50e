import pytest

from drivelaw.data.prompts import PromptBins, motion_prompt

from helpers import arc_ego


def test_prompt_follows_the_paper_template_with_technical_grounding():
    prompt = motion_prompt(arc_ego(25, 8.0, speed=8.0), fps=8.0, history_frames=9)
    assert prompt.startswith("A high-quality, photorealistic dashboard camera view of autonomous driving.")
    assert "Based on the past 1.1 seconds, predict and generate the next 2.0 seconds" in prompt
    assert "moving at moderate speed with steady motion" in prompt
    assert "[Technical: forward 8.0 m, lateral 0.0 m, yaw 0.0\N{DEGREE SIGN}, speed 8.0 m/s]" in prompt


@pytest.mark.parametrize(
    "speed, yaw_rate, words",
    [
        (0.0, 0.0, "a standstill with the vehicle remaining stopped"),
        (3.0, 0.0, "low speed with steady motion"),
        (12.0, 0.0, "high speed"),
        (25.0, 0.0, "very high speed"),
        (6.0, 0.5, "turning left"),
        (6.0, -0.5, "turning right"),
    ],
)
def test_speed_bins_and_motion_descriptors(speed, yaw_rate, words):
    assert words in motion_prompt(arc_ego(17, 8.0, speed=speed, yaw_rate=yaw_rate), 8.0, history_frames=9)


def test_accelerating_and_braking_are_told_apart():
    ego = arc_ego(17, 8.0, speed=5.0)
    ego[:, 3] = 5.0 + ego[:, 0] * 0 + [i * 0.25 for i in range(17)]  # +2 m/s^2
    assert "accelerating" in motion_prompt(ego, 8.0, history_frames=9)
    ego[:, 3] = 10.0 - ego[:, 3] + 5.0
    assert "decelerating" in motion_prompt(ego, 8.0, history_frames=9)


def test_past_window_does_not_see_the_future():
    ego = arc_ego(25, 8.0, speed=8.0)
    turn = arc_ego(25, 8.0, speed=8.0, yaw_rate=0.6)
    ego[9:] = turn[9:]  # a turn only after the conditioning frames
    assert "steady motion" in motion_prompt(ego, 8.0, history_frames=9, motion_window="past")
    assert "turning left" in motion_prompt(ego, 8.0, history_frames=9, motion_window="future")


def test_video_only_clip_gets_the_template_without_motion_terms():
    prompt = motion_prompt(None, 8.0, history_frames=9, num_frames=25)
    assert "Technical" not in prompt and "moving at" not in prompt
    assert "past 1.1 seconds" in prompt and "next 2.0 seconds" in prompt


def test_bins_are_configurable():
    assert "low speed" in motion_prompt(arc_ego(17, 8.0, speed=8.0), 8.0, 9, bins=PromptBins(low_speed=9.0))


def test_one_frame_past_reads_frame_zero_only():
    ego = arc_ego(17, 8.0, speed=6.0)
    other_future = ego.copy()
    other_future[1:, :2] += 5.0  # a jump right after the one conditioning frame
    other_future[1:, 3] = 20.0
    assert motion_prompt(ego, 8.0, history_frames=1) == motion_prompt(other_future, 8.0, history_frames=1)
    turning = arc_ego(17, 8.0, speed=6.0, yaw_rate=0.5)
    assert "turning left" in motion_prompt(turning, 8.0, history_frames=1)  # from frame 0's own yaw rate
    assert "forward 0.0 m" in motion_prompt(turning, 8.0, history_frames=1)


def test_prompt_longer_than_the_text_encoder_warns_with_its_token_count(caplog):
    from drivelaw.models.build import build_text_encoder
    from drivelaw.models.presets import video_preset

    encoder = build_text_encoder(video_preset("tiny"))
    encoder(["moving at low speed"])
    assert "cut to" not in caplog.text
    encoder([" ".join(["moving at low speed"] * 60)])
    assert "prompt of 241 tokens cut to the text encoder's 128" in caplog.text


def test_planning_prompt_states_the_planned_horizon():
    history = arc_ego(4, 2.0, speed=6.0)  # the planning view's ego rows: 4 history frames at 2 Hz only
    prompt = motion_prompt(history, 2.0, history_frames=4, future_s=4.0)
    assert "Based on the past 2.0 seconds, predict and generate the next 4.0 seconds" in prompt
