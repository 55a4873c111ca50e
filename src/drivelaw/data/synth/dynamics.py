"""Traffic dynamics of the synthetic driving world: every vehicle moves along its lane.

Every vehicle (the ego included) follows one longitudinal rule, so the ego's future is caused by
what lies ahead of it and is drawn by the renderer:

* speed is bounded by ``lateral_accel_max`` over the curvature of the next
  ``curve_lookahead_m`` metres, with the braking distance at ``comfort_decel`` folded in;
* an IDM-like term keeps ``time_gap_s`` to the vehicle ahead in the same lane;
* a red light (or a yellow one that can still be stopped for) acts as a standing obstacle at the
  stop line;
* a crossing vehicle near the conflict point of a junction makes the ego yield, and a vehicle
  with a scheduled stop brakes, stands and pulls away.

Units as in :mod:`drivelaw.data.synth.world` (metres, seconds, radians). Deterministic: nothing
here draws random numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivelaw.data.synth.world import (
    LIGHT_GREEN,
    Crossing,
    Vehicle,
    World,
    WorldParams,
    curve_limits,
    curve_speeds,
)


@dataclass(frozen=True)
class Trajectory:
    """Sampled states at the output frames: ``ego`` (T, 8) and ``agents`` (T, A, 8) in the
    :mod:`drivelaw.data.schema` column order, ``agent_accel`` (T, A) m/s^2 (for brake lights),
    ``light_states`` (T,) int (-1 without a light), ``ego_cause`` (T,) what set the ego's
    acceleration at each frame (``free``, ``curve``, ``lead``, ``light``, ``crossing``)."""

    ego: np.ndarray
    agents: np.ndarray
    agent_accel: np.ndarray
    light_states: np.ndarray
    ego_cause: tuple[str, ...] = ()


def _idm_follow(speed: float, lead_speed: float, gap: float, standstill: float, params: WorldParams) -> float:
    """IDM interaction term a * (1 - (s*/gap)^2)."""
    if gap <= 0.1:
        return -params.max_decel
    closing = speed * (speed - lead_speed) / (2 * math.sqrt(params.max_accel * params.comfort_decel))
    desired = standstill + max(0.0, speed * params.time_gap_s + closing)
    return params.max_accel * (1.0 - (desired / gap) ** 2)


def _stop_braking(speed: float, to_line: float, params: WorldParams, onset: float | None = None) -> float:
    """Braking for a stop line ``to_line`` metres ahead of the front bumper: a constant
    deceleration that ends ``stop_gap_m`` before it, engaged once it exceeds ``onset``
    (default ``stop_onset_decel``)."""
    room = to_line - params.stop_gap_m
    need = -(speed**2) / (2 * max(room, 0.05))
    if room <= params.stop_hold_m:
        return max(need, -params.max_decel)  # at the line: finish stopping, then stay put
    return need if need < -(params.stop_onset_decel if onset is None else onset) else math.inf


class _Traffic:
    """Mutable simulation state: arc length ``s`` and ``speed`` per vehicle, on its lane."""

    def __init__(self, world: World, params: WorldParams) -> None:
        self.world, self.params = world, params
        vehicles = world.vehicles
        self.lane = np.array([v.lane for v in vehicles])
        self.s = np.array([v.s for v in vehicles], dtype=np.float64)
        self.speed = np.array([v.speed for v in vehicles], dtype=np.float64)
        self.length = np.array([v.length for v in vehicles])
        self.active = np.ones(len(vehicles), dtype=bool)
        self.committed = np.zeros(len(vehicles), dtype=bool)  # going through a yellow/red
        self.curve_speed = [curve_speeds(lane, params) for lane in world.lanes]
        self.previous_light: int | None = None
        self.stood_since: dict[int, float] = {}  # vehicle -> time it came to its scheduled stop
        self.ego_cause = "free"
        """What set the ego's last acceleration: free, curve, lead, light, crossing (or schedule)."""

    def accelerations(self, t: float) -> np.ndarray:
        params, world = self.params, self.world
        light = world.light
        light_state = light.state(t) if light is not None else LIGHT_GREEN
        if light is not None and light_state != LIGHT_GREEN and self.previous_light in (None, LIGHT_GREEN):
            # The light just left green: each vehicle decides once whether it can still stop.
            to_line = light.stop_s - params.stop_gap_m - (self.s + self.length / 2)
            self.committed = self.speed**2 > 2 * params.yellow_decel * np.maximum(to_line, 0.05)
        if light_state == LIGHT_GREEN:
            self.committed[:] = False
        self.previous_light = light_state

        accel = np.zeros(len(self.s))
        for lane_index, lane in enumerate(world.lanes):
            members = np.nonzero((self.lane == lane_index) & self.active)[0]
            members = members[np.argsort(self.s[members])]
            for rank, i in enumerate(members):
                vehicle = world.vehicles[i]
                bound, braking = curve_limits(lane, self.curve_speed[lane_index], self.s[i], self.speed[i], params)
                target = min(vehicle.cruise, bound)
                terms = {"free": float(np.clip(params.speed_gain_per_s * (target - self.speed[i]), -params.max_decel, params.max_accel))}
                if target < vehicle.cruise:
                    terms["curve"] = terms.pop("free")
                if braking < -params.comfort_decel:  # the bound is active: brake exactly as needed
                    terms["curve"] = min(terms.get("curve", math.inf), braking)
                if rank + 1 < len(members):
                    j = members[rank + 1]
                    gap = self.s[j] - self.s[i] - (self.length[i] + self.length[j]) / 2
                    terms["lead"] = _idm_follow(self.speed[i], self.speed[j], gap, params.min_gap_m, params)
                front = self.s[i] + self.length[i] / 2
                if (
                    light is not None and vehicle.obeys_light and lane_index == 0
                    and light_state != LIGHT_GREEN and not self.committed[i] and front < light.stop_s
                ):
                    terms["light"] = _stop_braking(self.speed[i], light.stop_s - front, params)
                if vehicle.stop_at_s is not None:
                    terms["schedule"] = self._scheduled_stop(vehicle, i, t)
                if lane_index == 0:
                    for crossing in world.crossings:
                        if front < crossing.ego_s and self._crossing_blocked(crossing):
                            terms["crossing"] = _stop_braking(self.speed[i], crossing.ego_s - front, params, onset=0.5)
                cause = min(terms, key=terms.get)
                accel[i] = np.clip(terms[cause], -params.max_decel, params.max_accel)
                if i == 0:
                    self.ego_cause = cause
        return accel

    def _scheduled_stop(self, vehicle: Vehicle, i: int, t: float) -> float:
        """Braking of a vehicle that stops on schedule: ``lead_brake_decel`` from ``stop_at_s``
        until it stands, then held ``stop_hold_s`` seconds (the release time is set when it stands)."""
        if t < vehicle.stop_at_s:
            return math.inf
        if self.speed[i] > 0.05 and i not in self.stood_since:
            return -self.params.lead_brake_decel
        since = self.stood_since.setdefault(i, t)
        return -self.params.max_decel if t < since + vehicle.stop_hold_s else math.inf

    def _crossing_blocked(self, crossing: Crossing) -> bool:
        """Whether a crossing vehicle is on, or within ``yield_gap_s`` of, the conflict point."""
        members = np.nonzero((self.lane == crossing.lane) & self.active)[0]
        for j in members:
            to_conflict = crossing.conflict_s - self.s[j]
            if -self.params.yield_clear_m - self.length[j] / 2 < to_conflict < self.params.yield_gap_s * max(self.speed[j], 1.0):
                return True
        return False

    def step(self, accel: np.ndarray, dt: float) -> None:
        new_speed = np.maximum(self.speed + accel * dt, 0.0)
        self.s += 0.5 * (self.speed + new_speed) * dt
        self.speed = new_speed
        lane_length = np.array([self.world.lanes[k].length for k in self.lane])
        self.active &= self.s + self.length / 2 < lane_length


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def simulate(world: World, num_frames: int, fps: float, params: WorldParams | None = None) -> Trajectory:
    """Integrate all vehicles and sample them at ``num_frames`` frames of ``1/fps`` seconds."""
    params = params or WorldParams()
    frame_dt = 1.0 / fps
    substeps = max(1, math.ceil(frame_dt / params.max_substep_s - 1e-9))
    dt = frame_dt / substeps
    traffic = _Traffic(world, params)
    count = len(world.vehicles)
    s = np.zeros((num_frames, count))
    speed = np.zeros((num_frames, count))
    accel = np.zeros((num_frames, count))
    active = np.zeros((num_frames, count), dtype=bool)
    light_states = np.full(num_frames, -1, dtype=np.int64)
    causes: list[str] = []
    for frame in range(num_frames):
        for substep in range(substeps):
            t = (frame * substeps + substep) * dt
            a = traffic.accelerations(t)
            if substep == 0:
                s[frame], speed[frame], accel[frame], active[frame] = traffic.s, traffic.speed, a, traffic.active
                causes.append(traffic.ego_cause)
                if world.light is not None:
                    light_states[frame] = world.light.state(t)
            if frame == num_frames - 1:
                break
            traffic.step(a, dt)

    poses = np.zeros((num_frames, count, 4))  # x, y, yaw, curvature
    for i, vehicle in enumerate(world.vehicles):
        x, y, yaw, curvature = world.lanes[vehicle.lane].pose(s[:, i])
        poses[:, i] = np.stack([x, y, yaw, curvature], axis=1)

    ego_speed, ego_curvature = speed[:, 0], poses[:, 0, 3]
    yaw_rate = ego_speed * ego_curvature
    ego = np.stack(
        [poses[:, 0, 0], poses[:, 0, 1], _wrap(poses[:, 0, 2]), ego_speed, np.zeros(num_frames),
         accel[:, 0], ego_speed * yaw_rate, yaw_rate],
        axis=1,
    ).astype(np.float32)

    others = list(range(1, count))
    agents = np.zeros((num_frames, max(len(others), 1), 8), dtype=np.float32)
    agent_accel = np.zeros((num_frames, max(len(others), 1)), dtype=np.float32)
    for column, i in enumerate(others):
        vehicle, yaw = world.vehicles[i], poses[:, i, 2]
        agents[:, column] = np.stack(
            [active[:, i].astype(np.float64), poses[:, i, 0], poses[:, i, 1], _wrap(yaw),
             np.full(num_frames, vehicle.length), np.full(num_frames, vehicle.width),
             speed[:, i] * np.cos(yaw), speed[:, i] * np.sin(yaw)],
            axis=1,
        )
        agent_accel[:, column] = accel[:, i]
    return Trajectory(ego, agents, agent_accel, light_states, tuple(causes))
