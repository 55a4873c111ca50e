"""The synthetic world's events: staged ones happen when they should, are detected and recorded,
and reach the planning view; lit lamps stay visible in fog."""

from __future__ import annotations

import numpy as np
import pytest

from drivelaw.data.planning_view import PlanningView
from drivelaw.data.synth import make_scene
from drivelaw.data.synth.dynamics import simulate
from drivelaw.data.synth.events import EVENT_SCENARIOS, NO_EVENTS, EventMix, events_between
from drivelaw.data.synth.world import build_world


def only(kind: str) -> EventMix:
    """A mix that builds every scene around ``kind``."""
    return EventMix(**{name: float(name == kind) for name in EVENT_SCENARIOS})


@pytest.mark.parametrize("kind", EVENT_SCENARIOS)
def test_a_staged_event_changes_the_egos_motion_in_the_planning_window(kind):
    onsets = []
    for seed in range(6):
        scene = make_scene(seed, 49, 8.0, 32, 32, events=only(kind))
        assert scene.info["event_scenario"] == kind
        onsets += [event["t0"] for event in scene.events if event["kind"] == kind]
    # Mostly after the planning view's 1.5 s of history and within the 4 s horizon of its first anchor.
    assert sum(1.5 < t0 <= 5.5 for t0 in onsets) >= 4, onsets


def test_lead_that_stops_makes_the_ego_stop_and_then_both_go():
    scenario = {"route": ["straight"], "ego_speed": 10, "ego_cruise": 10, "lead_vehicle": True, "lead_speed": 10,
                "lead_gap_m": 25, "lead_stop_at_s": 2.0, "lead_stop_hold_s": 1.0, "oncoming": 0, "traffic_light": False}  # fmt: skip
    scene = make_scene(0, 121, 8.0, 32, 32, scenario=scenario, events=NO_EVENTS)
    lead_speed = np.hypot(scene.agents[:, 0, 6], scene.agents[:, 0, 7])
    assert lead_speed[:16].min() > 9.0 and lead_speed.min() < 0.1 and lead_speed[-1] > 3.0
    kinds = [event["kind"] for event in scene.events]
    assert kinds[0] == "lead_brake" and "lead_go" in kinds
    gap = np.linalg.norm(scene.agents[:, 0, 1:3] - scene.ego[:, :2], axis=1)
    assert gap.min() > 4.6  # bumper to bumper > 0 with 4.6 m cars: no crash


def test_the_ego_yields_to_crossing_traffic_then_goes():
    scenario = {"route": ["junction_straight"], "first_piece_m": 10.0, "cross_traffic": True, "ego_speed": 9,
                "ego_cruise": 9, "lead_vehicle": False, "oncoming": 0, "traffic_light": False}  # fmt: skip
    world = build_world(np.random.default_rng(0), 10.0, scenario)
    assert len(world.crossings) == 1 and len(world.lanes) == 3
    trajectory = simulate(world, 81, 8.0)
    assert "crossing" in trajectory.ego_cause
    speed = trajectory.ego[:, 3]
    assert speed.min() < 0.7 * speed[0] and speed[-1] > speed.min() + 1.0  # slows down, then goes on
    cross = world.vehicles[-1]
    assert cross.lane == 2 and not cross.obeys_light
    # It waits outside the junction: the crossing car never comes near it.
    cross_xy = trajectory.agents[:, -1, 1:3]
    assert np.linalg.norm(cross_xy - trajectory.ego[:, :2], axis=1).min() > 5.0


def test_events_are_written_to_the_shard_json_and_reach_the_planning_view(tmp_path):
    from drivelaw.data.schema import decode_json
    from drivelaw.data.synthetic import SynthSpec, render_clip_sample

    spec = SynthSpec(scenes=1, seed=3, split="val", frames=49, fps=8.0, width=64, height=32, events=only("red_light_stop"))
    sample = render_clip_sample(spec, 0)
    meta = decode_json(sample["json"])
    assert meta["events"] and meta["events"][0]["kind"] == "red_light_stop"
    example = PlanningView(width=64, height=32, train=False)(sample)
    assert example["events"] == ",".join(events_between(meta["events"], 1.5, 5.5))


def test_event_mix_is_checked_and_can_be_off():
    with pytest.raises(ValueError, match="sum to at most 1"):
        EventMix(red_light_stop=0.6, lead_brake=0.6)
    rng = np.random.default_rng(0)
    assert all(NO_EVENTS.draw(rng) is None for _ in range(20))
    drawn = [EventMix().draw(rng) for _ in range(2000)]
    assert abs(drawn.count("red_light_stop") / 2000 - 0.15) < 0.03 and abs(drawn.count(None) / 2000 - 0.45) < 0.04


def test_a_red_signal_stays_red_in_fog_at_its_braking_distance():
    scenario = {"traffic_light": "red", "light_distance_m": 45.0, "ego_speed": 8, "ego_cruise": 8, "lead_vehicle": False,
                "route": ["straight"], "oncoming": 0, "variant": "day", "weather": "fog"}  # fmt: skip
    frame = make_scene(11, 1, 8.0, 256, 128, scenario=scenario, events=NO_EVENTS).frames[0].astype(int)
    redness = frame[..., 0] - frame[..., 1:].max(axis=-1)
    assert redness.max() > 60  # a clearly red lamp pixel, not haze-pink
