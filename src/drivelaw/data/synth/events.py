"""Events of the synthetic world whose effect on the ego's future only the camera shows.

Ego status and command (speed, acceleration, left/straight/right) cannot tell that the ego will
brake for a red light ahead, for a lead that is about to stop, for a car about to cross its path,
or for a tight curve it is approaching too fast; nor when it will pull away again. Each of these
is drawn by the renderer before it changes the ego's motion, so a planner that reads what the
video model sees can anticipate it and one that reads ego status alone cannot.

:class:`EventMix` says which share of clips is built around one event (:func:`event_scenario`
forces the scenario; the rest are drawn freely and may hold events of their own), and
:func:`detect_events` finds in every simulated clip when the ego's motion changed and why, from
the cause the dynamics recorded per frame: ``{"kind", "t0"}`` with the onset time in seconds.

Kinds: ``red_light_stop`` (braking for a red or yellow light), ``red_light_go`` (pulling away
when it turns green), ``lead_brake`` (braking for a lead vehicle), ``lead_go`` (pulling away
behind it), ``cross_traffic`` (yielding to a crossing vehicle), ``cross_go`` (going once it
passed), ``curve_at_speed`` (braking for a curve ahead).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from drivelaw.data.synth.dynamics import Trajectory

EVENT_SCENARIOS = ("red_light_stop", "lead_brake", "cross_traffic", "curve_at_speed")
"""Kinds of clip :class:`EventMix` can build around an event."""

EVENT_KINDS = ("red_light_stop", "red_light_go", "lead_brake", "lead_go", "cross_traffic", "cross_go", "curve_at_speed")
"""Kinds :func:`detect_events` reports."""

_BRAKE_KIND = {"light": "red_light_stop", "lead": "lead_brake", "schedule": "lead_brake", "crossing": "cross_traffic",
               "curve": "curve_at_speed"}  # fmt: skip
_GO_KIND = {"light": "red_light_go", "lead": "lead_go", "schedule": "lead_go", "crossing": "cross_go"}

BRAKE_ONSET = -0.5
"""m/s^2: the ego's acceleration below this, caused by an event, is a braking event."""
STOPPED = 0.5
"""m/s: at or below this the ego stands (no new braking event starts)."""
GO_ONSET = 0.3
"""m/s^2: after braking for a light, a lead or crossing traffic, an acceleration above this is
pulling away again (the ``*_go`` events)."""


@dataclass(frozen=True)
class EventMix:
    """Shares of clips built around one event (the rest, ``1 - sum``, are drawn freely)."""

    red_light_stop: float = 0.15
    """A red light ahead that the ego brakes for, stops and waits at, then goes on green."""
    lead_brake: float = 0.15
    """A lead at the ego's speed that brakes to a stop, waits, and pulls away."""
    cross_traffic: float = 0.15
    """A car crossing the next junction just when the ego would reach it: the ego yields."""
    curve_at_speed: float = 0.1
    """A tight curve ahead of an ego at high speed: it brakes before the curve."""
    onset_s: tuple[float, float] = (1.5, 4.5)
    """When the event should change the ego's motion (s into the clip): after the planning view's
    1.5 s of history, so that anchors before it have the change in their future."""

    def __post_init__(self) -> None:
        shares = [getattr(self, kind) for kind in EVENT_SCENARIOS]
        if any(share < 0 for share in shares) or sum(shares) > 1.0 + 1e-9:
            raise ValueError(f"event shares must be >= 0 and sum to at most 1; got {dict(zip(EVENT_SCENARIOS, shares))}")
        if not 0 <= self.onset_s[0] <= self.onset_s[1]:
            raise ValueError(f"onset_s must be an increasing (low, high) pair, got {self.onset_s}")

    def draw(self, rng: np.random.Generator) -> str | None:
        """An event kind by the shares, or None for a freely drawn clip."""
        shares = np.array([getattr(self, kind) for kind in EVENT_SCENARIOS] + [0.0])
        shares[-1] = max(0.0, 1.0 - shares.sum())
        index = int(rng.choice(len(shares), p=shares / shares.sum()))
        return EVENT_SCENARIOS[index] if index < len(EVENT_SCENARIOS) else None

    def as_dict(self) -> dict:
        return asdict(self)


NO_EVENTS = EventMix(0.0, 0.0, 0.0, 0.0)
"""Every clip drawn freely (the world before events)."""


def event_scenario(kind: str, rng: np.random.Generator, mix: EventMix) -> dict:
    """Scenario keys (:func:`~drivelaw.data.synth.world.build_world`) that stage event ``kind``.

    Timings aim the ego's motion change at ``mix.onset_s``; the simulation decides the rest, and
    :func:`detect_events` reports what actually happened.
    """
    onset = float(rng.uniform(*mix.onset_s))
    if kind == "red_light_stop":
        speed = float(rng.uniform(8.0, 13.0))
        # The ego brakes once stopping needs 1.5 m/s^2 (world stop_onset_decel): v^2 / 3 before the line.
        distance = speed * onset + speed**2 / 3.0 + 1.0
        red_s = onset + speed / 1.5 + float(rng.uniform(1.0, 4.0))
        return {"traffic_light": "red_then_green", "light_distance_m": distance, "red_s": red_s, "ego_speed": speed,
                "ego_cruise": speed, "lead_vehicle": False, "route": ["straight"]}  # fmt: skip
    if kind == "lead_brake":
        speed = float(rng.uniform(7.0, 13.0))
        # Beyond the time gap the ego keeps to a lead (world: 2 m + 1.5 s), so it follows freely until the lead brakes.
        gap = 2.0 + 1.6 * speed + float(rng.uniform(0.0, 8.0))
        return {"lead_vehicle": True, "lead_speed": speed, "lead_gap_m": gap, "ego_speed": speed,
                "ego_cruise": speed, "lead_stop_at_s": onset - 0.5, "lead_stop_hold_s": float(rng.uniform(1.0, 3.0)),
                "traffic_light": False}  # fmt: skip
    if kind == "cross_traffic":
        speed = float(rng.uniform(7.0, 11.0))
        # The crossing car blocks the junction from 3 s before it reaches it (world yield_gap_s); the
        # ego's braking passes -0.5 m/s^2 about a second later.
        arrival = onset + 4.0
        return {"route": ["junction_straight"], "first_piece_m": max(5.0, speed * arrival - 35.0), "cross_traffic": True,
                "cross_arrival_s": float(rng.uniform(0.0, 1.0)), "ego_speed": speed, "ego_cruise": speed,
                "lead_vehicle": False, "traffic_light": False}  # fmt: skip
    if kind == "curve_at_speed":
        speed = float(rng.uniform(12.5, 15.0))
        return {"route": [str(rng.choice(["sharp_left", "sharp_right"]))], "first_piece_m": 30.0 + speed * onset,
                "ego_speed": speed, "ego_cruise": speed, "lead_vehicle": False, "traffic_light": False}  # fmt: skip
    raise ValueError(f"unknown event {kind!r}; events are {list(EVENT_SCENARIOS)}")


def detect_events(trajectory: Trajectory, fps: float) -> list[dict]:
    """When the ego's motion changed and why: ``[{"kind", "t0"}]`` in time order (see the module docstring)."""
    accel = trajectory.ego[:, 5].astype(np.float64)
    speed = trajectory.ego[:, 3].astype(np.float64)
    causes = trajectory.ego_cause or ("free",) * len(accel)
    events: list[dict] = []
    braking_for: str | None = None  # the cause of the braking run under way
    held_by: str | None = None  # what the ego last braked for that it may pull away from
    for frame, cause in enumerate(causes):
        t0 = round(frame / fps, 3)
        brakes = cause in _BRAKE_KIND and accel[frame] < BRAKE_ONSET
        if brakes and braking_for != cause and speed[frame] > STOPPED:
            events.append({"kind": _BRAKE_KIND[cause], "t0": t0})
        if brakes and cause in _GO_KIND:
            held_by = cause
        braking_for = cause if brakes else (braking_for if accel[frame] < 0 and cause == braking_for else None)
        if held_by is not None and accel[frame] > GO_ONSET:
            events.append({"kind": _GO_KIND[held_by], "t0": t0})
            held_by = None
    return events


def events_between(events: list[dict], start_s: float, end_s: float) -> list[str]:
    """Kinds of the events whose onset lies in ``(start_s, end_s]`` (an example's future)."""
    return [event["kind"] for event in events if start_s < event["t0"] <= end_s + 1e-6]
