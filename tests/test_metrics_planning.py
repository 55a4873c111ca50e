"""Planning metrics on hand-built scenes: L2 and collision protocols, PDMS-style local sub-scores."""

import math

import numpy as np
import pytest
import shapely
import torch

from drivelaw.data.schema import NAVSIM_EGO, NUSCENES_EGO
from drivelaw.metrics.planning import (
    CollisionRate,
    EgoShape,
    PDMSLocal,
    PlanningL2,
    boxes_overlap,
    collisions_per_step,
)
from drivelaw.metrics.planning.geometry import box_corners, ego_boxes
from drivelaw.metrics.planning.kinematics import kinematics
from drivelaw.metrics.planning.map_geometry import MapGeometry, ego_progress

STEPS = 8
TIMES = torch.arange(1, STEPS + 1, dtype=torch.float64) * 0.5  # 0.5 .. 4.0 s


def straight(speed: float = 10.0) -> torch.Tensor:
    """Poses (1, 8, 3) of a car driving along +x at ``speed`` m/s from the anchor."""
    return torch.stack([speed * TIMES, torch.zeros_like(TIMES), torch.zeros_like(TIMES)], dim=-1)[None]


def agents_at(rows_per_step: list[list[list[float]]]) -> torch.Tensor:
    """Agents (1, 1 + 8, A, 8) from per-time rows [x, y, yaw, length, width, vx, vy] (valid = 1)."""
    out = torch.zeros(1, STEPS + 1, len(rows_per_step[0]), 8, dtype=torch.float64)
    for time, rows in enumerate(rows_per_step):
        for slot, row in enumerate(rows):
            out[0, time, slot] = torch.tensor([1.0, *row], dtype=torch.float64)
    return out


def static_agent(x: float, y: float = 0.0, length: float = 4.0, width: float = 2.0) -> torch.Tensor:
    return agents_at([[[x, y, 0.0, length, width, 0.0, 0.0]]] * (STEPS + 1))


def clear_target(batch: int = 1) -> torch.Tensor:
    """GT poses (batch, 8, 3) of an expert standing 50 m to the side, clear of these tests' agents."""
    target = torch.zeros(batch, STEPS, 3, dtype=torch.float64)
    target[..., 1] = 50.0
    return target


ROAD = {
    "drivable_area": [np.array([[-10, -4], [60, -4], [60, 4], [-10, 4]], np.float32)],
    "lane_centerlines": [np.array([[-10, 0], [60, 0]], np.float32), np.array([[-10, 30], [60, 30]], np.float32)],
}
VELOCITY = torch.tensor([[10.0, 0.0]])


def pdms(trajectory, target=None, agents=None, maps=None, velocity=VELOCITY):
    target = straight() if target is None else target
    agents = torch.zeros(1, STEPS + 1, 0, 8) if agents is None else agents
    metric = PDMSLocal()
    metric.update(trajectory, target, agents, [ROAD] if maps is None else maps, velocity)
    return {name.removeprefix("pdms_local/"): float(value) for name, value in metric.compute().items()}


# ---------------------------------------------------------------------------------------------
# L2
# ---------------------------------------------------------------------------------------------


def test_l2_protocols_by_hand():
    target = straight()
    errors = torch.arange(1, STEPS + 1, dtype=torch.float64)  # 1, 2, ..., 8 m at 0.5, ..., 4 s
    first = target.clone()
    first[..., 0] += errors
    second = target.clone()
    second[..., 1] -= 2.0  # 2 m everywhere
    metric = PlanningL2()
    metric.update(first.float(), target.float())
    metric.update(second, target)
    out = {name: float(value) for name, value in metric.compute().items()}
    # ST-P3: mean over steps up to t -> (1+2)/2, (1+..+4)/4, (1+..+6)/6; UniAD: at t -> 2, 4, 6
    expected = {
        "l2_stp3_1s": (1.5 + 2) / 2, "l2_stp3_2s": (2.5 + 2) / 2, "l2_stp3_3s": (3.5 + 2) / 2,
        "l2_uniad_1s": (2 + 2) / 2, "l2_uniad_2s": (4 + 2) / 2, "l2_uniad_3s": (6 + 2) / 2,
    }
    expected["l2_stp3_avg"] = (expected["l2_stp3_1s"] + expected["l2_stp3_2s"] + expected["l2_stp3_3s"]) / 3
    expected["l2_uniad_avg"] = (expected["l2_uniad_1s"] + expected["l2_uniad_2s"] + expected["l2_uniad_3s"]) / 3
    assert out == pytest.approx(expected, rel=1e-6)


def test_l2_rejects_horizon_beyond_trajectory():
    metric = PlanningL2(horizons_s=(1.0, 5.0))
    with pytest.raises(ValueError, match="horizon 5.0 s"):
        metric.update(straight(), straight())


# ---------------------------------------------------------------------------------------------
# Collision
# ---------------------------------------------------------------------------------------------


def test_collision_at_second_step_only():
    # Ego at x = 5, 10, 15, ... m; a 4 m box at x = 10 overlaps only the ego box at step index 1 (1.0 s):
    # at 0.5 s ego spans [2.96, 7.04] vs [8, 12]; at 1.5 s [12.96, 17.04].
    metric = CollisionRate()
    metric.update(straight(), static_agent(10.0), target=clear_target())
    out = {name: float(value) for name, value in metric.compute().items()}
    assert out["collision_uniad_1s"] == 1 and out["collision_uniad_2s"] == 0 and out["collision_uniad_3s"] == 0
    assert out["collision_stp3_1s"] == pytest.approx(1 / 2)
    assert out["collision_stp3_2s"] == pytest.approx(1 / 4)
    assert out["collision_stp3_3s"] == pytest.approx(1 / 6)
    assert [out[f"collision_any_{t}s"] for t in (1, 2, 3)] == [1, 1, 1]


def test_collision_at_two_seconds_and_rates_over_scenes():
    # Box at x = 20 overlaps only step index 3 (2.0 s); a second scene without agents.
    metric = CollisionRate()
    agents = torch.cat([static_agent(20.0), torch.zeros(1, STEPS + 1, 1, 8, dtype=torch.float64)])
    metric.update(torch.cat([straight(), straight()]), agents, target=clear_target(2))
    out = {name: float(value) for name, value in metric.compute().items()}
    assert [out[f"collision_uniad_{t}s"] for t in (1, 2, 3)] == [0, 0.5, 0]
    assert [out[f"collision_stp3_{t}s"] for t in (1, 2, 3)] == pytest.approx([0, 1 / 8, 1 / 12])
    assert [out[f"collision_any_{t}s"] for t in (1, 2, 3)] == [0, 0.5, 0.5]
    assert out["collision_uniad_avg"] == pytest.approx(0.5 / 3)


def test_invalid_agents_are_ignored():
    agents = static_agent(10.0)
    agents[..., 0] = 0.0
    metric = CollisionRate()
    metric.update(straight(), agents, target=clear_target())
    assert float(metric.compute()["collision_any_3s"]) == 0


def test_steps_where_the_ground_truth_collides_do_not_count():
    # ST-P3 / UniAD / VAD mask (m2 = ~gt_box_coll): the plan (10 m/s along +x) hits the 4 m box at x = 10
    # at step 1 (1.0 s) in both scenes; in scene 0 the expert drove the same path, so its box hits it
    # too and the step does not count; in scene 1 the expert stood aside. Rates divide by both scenes.
    agents = static_agent(10.0).repeat(2, 1, 1, 1)
    plan, target = torch.cat([straight(), straight()]), torch.cat([straight(), clear_target()])
    masked, counted = CollisionRate(), CollisionRate(exclude_gt_collisions=False)
    masked.update(plan, agents, target=target)
    counted.update(plan, agents, target=target)
    out = {name: float(value) for name, value in masked.compute().items()}
    assert [out[f"collision_uniad_{t}s"] for t in (1, 2, 3)] == [0.5, 0, 0]
    assert [out[f"collision_stp3_{t}s"] for t in (1, 2, 3)] == pytest.approx([1 / 4, 1 / 8, 1 / 12])
    assert out["collision_any_3s"] == 0.5
    assert float(counted.compute()["collision_uniad_1s"]) == 1.0
    with pytest.raises(ValueError, match="needs the GT poses as target.*exclude_gt_collisions=False"):
        CollisionRate().update(plan, agents)


def test_ego_footprint_keeps_the_anchor_heading_unless_asked_to_turn():
    # At (10, 0) with a planned heading of 90 deg. An agent 1 m x 0.5 m at (10, 1.6) spans y in [1.35, 1.85].
    # The reference code's fixed footprint (4.084 along x, 1.85 across) reaches y = 0.925: clear; turned by
    # the planned heading it reaches y = 2.042: a hit.
    plan = torch.zeros(1, STEPS, 3, dtype=torch.float64)
    plan[0, :, 0], plan[0, :, 2] = 10.0, math.pi / 2
    agents = static_agent(10.0, y=1.6, length=1.0, width=0.5)
    assert not collisions_per_step(plan, agents, NUSCENES_EGO, "anchor").any()
    assert collisions_per_step(plan, agents, NUSCENES_EGO, "plan").all()
    fixed, turned = CollisionRate(), CollisionRate(ego_heading="plan")
    for metric in (fixed, turned):
        metric.update(plan, agents, target=clear_target())
    assert float(fixed.compute()["collision_uniad_1s"]) == 0.0 and float(turned.compute()["collision_uniad_1s"]) == 1.0
    with pytest.raises(ValueError, match="ego_heading must be one of .*'yaw'"):
        CollisionRate(ego_heading="yaw")


@pytest.mark.filterwarnings("ignore:.*compute.*before.*update.*")
def test_metrics_without_scenes_are_nan_not_zero():
    values = {**PlanningL2().compute(), **CollisionRate().compute(), **PDMSLocal().compute()}
    rates = {name: float(value) for name, value in values.items() if not name.endswith("scenes")}
    assert rates and all(math.isnan(value) for value in rates.values())
    unscored = PDMSLocal()  # one scene without a drivable area: skipped, and the means are NaN
    unscored.update(straight(), straight(), torch.zeros(1, STEPS + 1, 0, 8), [{"drivable_area": []}], VELOCITY)
    assert math.isnan(float(unscored.compute()["pdms_local/score"])) and float(unscored.compute()["pdms_local/skipped_scenes"]) == 1


def test_non_finite_plans_are_refused_with_the_count():
    plan = straight()
    plan[0, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="1 of 1 trajectories hold NaN or inf"):
        PlanningL2().update(plan, straight())
    with pytest.raises(ValueError, match="1 of 1 trajectories hold NaN or inf"):
        CollisionRate().update(plan, static_agent(10.0), target=clear_target())


def test_box_overlap_agrees_with_shapely():
    generator = torch.Generator().manual_seed(0)
    count = 400
    first = torch.cat([torch.rand(count, 2, generator=generator) * 6, torch.rand(count, 1, generator=generator) * 6.3,
                       1 + 4 * torch.rand(count, 2, generator=generator)], dim=1).double()
    second = torch.cat([torch.rand(count, 2, generator=generator) * 6, torch.rand(count, 1, generator=generator) * 6.3,
                        1 + 4 * torch.rand(count, 2, generator=generator)], dim=1).double()
    ours = boxes_overlap(first, second).numpy()
    polygons = [shapely.polygons(box_corners(boxes).numpy()) for boxes in (first, second)]
    reference = shapely.area(shapely.intersection(*polygons)) > 1e-9
    assert (ours == reference).all() and 0 < ours.sum() < count


# ---------------------------------------------------------------------------------------------
# PDMS-style, local
# ---------------------------------------------------------------------------------------------


def test_expert_on_empty_straight_road_scores_one():
    out = pdms(straight())
    assert out == pytest.approx({"nc": 1, "dac": 1, "ttc": 1, "comfort": 1, "ep": 1, "score": 1, "scenes": 1, "skipped_scenes": 0})


def test_head_on_agent_fails_no_collision():
    # Oncoming car from x = 30 at 10 m/s: it meets the ego around 1.5 s.
    rows = [[[30.0 - 10.0 * t, 0.0, math.pi, 4.5, 1.9, -10.0, 0.0]] for t in np.arange(STEPS + 1) * 0.5]
    out = pdms(straight(), agents=agents_at(rows))
    assert out["nc"] == 0 and out["ttc"] == 0 and out["score"] == 0


def test_leaving_the_drivable_area_fails_dac():
    swerve = straight()
    swerve[0, :, 1] = torch.linspace(0.5, 8.0, STEPS, dtype=torch.float64)  # drifts past the road edge at y = 4
    swerve[0, :, 2] = 0.3
    out = pdms(swerve)
    assert out["dac"] == 0 and out["score"] == 0 and out["nc"] == 1


def test_agent_within_one_second_ahead_fails_ttc_only():
    # A parked car whose rear is 2.96 m beyond the final ego box: no overlap at the pose times,
    # but the constant-velocity projection from the last pose reaches it within 0.3 s.
    out = pdms(straight(), agents=static_agent(47.0))
    assert out["nc"] == 1 and out["ttc"] == 0 and out["dac"] == 1
    assert out["score"] == pytest.approx((5 * 0 + 5 * 1 + 2 * 1) / 12)


def test_harsh_brake_fails_comfort():
    # From 10 m/s to a stop within 1 s: about -10 m/s^2, beyond NAVSIM's -4.05 m/s^2.
    x = torch.tensor([3.75, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0], dtype=torch.float64)
    brake = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], dim=-1)[None]
    motion = kinematics(brake, VELOCITY, 0.5)
    assert float(motion["lon_acceleration"].min()) < -4.05
    out = pdms(brake)
    assert out["comfort"] == 0 and out["nc"] == 1 and out["dac"] == 1


def test_gentle_acceleration_is_comfortable():
    t = TIMES
    x = 10.0 * t + 0.5 * 1.0 * t**2  # 1 m/s^2
    plan = torch.stack([x, torch.zeros_like(t), torch.zeros_like(t)], dim=-1)[None]
    assert pdms(plan)["comfort"] == 1


def test_standing_still_makes_no_progress():
    still = torch.zeros(1, STEPS, 3, dtype=torch.float64)
    assert ego_progress(still[0].numpy(), straight()[0].numpy(), ROAD["lane_centerlines"]) == 0.0
    assert ego_progress(still[0].numpy(), straight()[0].numpy(), []) == 0.0  # along the expert path
    assert pdms(still, velocity=torch.zeros(1, 2))["ep"] == 0


def test_half_the_expert_progress():
    half = straight(5.0)
    assert ego_progress(half[0].numpy(), straight()[0].numpy(), ROAD["lane_centerlines"]) == pytest.approx(0.5)
    assert ego_progress(half[0].numpy(), straight()[0].numpy(), []) == pytest.approx(0.5)


def test_scene_without_map_is_skipped_and_counted():
    metric = PDMSLocal()
    empty = {"drivable_area": [], "lane_centerlines": []}
    metric.update(torch.cat([straight(), straight()]), torch.cat([straight(), straight()]),
                  torch.zeros(2, STEPS + 1, 0, 8), [ROAD, empty], VELOCITY.repeat(2, 1))
    out = metric.compute()
    assert float(out["pdms_local/score"]) == 1 and float(out["pdms_local/scenes"]) == 1
    assert float(out["pdms_local/skipped_scenes"]) == 1
    assert all(name.startswith("pdms_local/") for name in out)
    per_scene = metric.per_scene(straight(), straight(), torch.zeros(1, STEPS + 1, 0, 8), [empty], VELOCITY)
    assert not per_scene["scored"][0] and math.isnan(float(per_scene["score"][0]))


def test_a_map_built_once_scores_every_plan_as_its_dict_does():
    empty = {"drivable_area": [], "lane_centerlines": []}
    maps = [ROAD, ROAD, empty]
    geometry = [MapGeometry.of(map_data) for map_data in maps]
    assert MapGeometry.of(geometry[0]) is geometry[0] and geometry[2].drivable is None
    target = torch.cat([straight()] * 3)
    for plan in (target, torch.cat([straight(5.0), straight(12.0), straight()]), torch.cat([stopped(), straight(), stopped()])):
        args = (target, torch.zeros(3, STEPS + 1, 0, 8))
        from_dicts, from_geometry = (PDMSLocal().per_scene(plan, *args, source, VELOCITY.repeat(3, 1)) for source in (maps, geometry))
        for name, value in from_dicts.items():
            assert torch.equal(value.nan_to_num(-1.0), from_geometry[name].nan_to_num(-1.0)), name


def test_ego_shape_offset_moves_the_box():
    # Agent spans x in [8, 10]. At 0.5 s (pose x = 5) a centred 4 m box spans [3, 7]: clear; with the
    # pose 1.5 m behind the centre (rear axle) it spans [4.5, 8.5]: overlap.
    agents = static_agent(9.0, length=2.0)
    centred = collisions_per_step(straight(), agents, EgoShape(4.0, 2.0))
    rear_axle = collisions_per_step(straight(), agents, EgoShape(4.0, 2.0, pose_to_center=1.5))
    assert not centred[0, 0] and rear_axle[0, 0]


def ego_rows(*shapes: EgoShape) -> torch.Tensor:
    """A planning batch's ``ego_shape`` ``(B, 3)`` float32: one row per sample."""
    return torch.from_numpy(np.stack([shape.as_array() for shape in shapes]))


def stopped(batch: int = 1) -> torch.Tensor:
    """Poses (batch, 8, 3) of a car standing at the anchor."""
    return torch.zeros(batch, STEPS, 3, dtype=torch.float64)


def test_rear_axle_boxes_reach_as_far_ahead_as_their_offset_says():
    # Agents whose rear bumper is 3.0 / 3.6 m ahead of the pose. NAVSIM's Pacifica at its rear-axle pose
    # reaches 1.461 + 5.176 / 2 = 4.049 m ahead: it hits both; the nuScenes box, 0.5 m ahead of a LiDAR
    # 0.96 m ahead of the rear axle, reaches 1.46 + 4.084 / 2 = 3.502 m: it hits the first only; the
    # same box centred at the pose reaches 2.042 m and misses both.
    near, far = static_agent(5.0, length=4.0), static_agent(5.6, length=4.0)
    assert collisions_per_step(stopped(), near, NAVSIM_EGO).all() and collisions_per_step(stopped(), far, NAVSIM_EGO).all()
    assert collisions_per_step(stopped(), near, NUSCENES_EGO).all()
    assert not collisions_per_step(stopped(), far, NUSCENES_EGO).any()
    centred = EgoShape(NUSCENES_EGO.length, NUSCENES_EGO.width)
    assert not collisions_per_step(stopped(), near, centred).any()
    centred_pacifica = EgoShape(NAVSIM_EGO.length, NAVSIM_EGO.width)  # 2.588 m ahead: the offset decides it
    assert not collisions_per_step(stopped(), far, centred_pacifica).any()


def test_ego_boxes_take_one_shape_or_a_row_per_sample():
    poses = torch.tensor([[[1.0, 2.0, math.pi / 2]], [[0.0, 0.0, 0.0]]], dtype=torch.float64)  # (2, 1, 3)
    shapes = ego_rows(NAVSIM_EGO, NUSCENES_EGO).double()  # (2, 3)
    boxes = ego_boxes(poses, shapes)  # (2, 1, 5)
    # Facing +y, the Pacifica's centre is 1.461 m up from its rear-axle pose.
    torch.testing.assert_close(boxes[0, 0], torch.tensor([1.0, 2.0 + 1.461, math.pi / 2, 5.176, 2.297], dtype=torch.float64),
                               atol=1e-6, rtol=0)  # fmt: skip
    torch.testing.assert_close(boxes[1, 0], torch.tensor([1.46, 0.0, 0.0, 4.084, 1.85], dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(ego_boxes(poses[:1], NAVSIM_EGO), boxes[:1], atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match=r"\(B, 3\) = \(2, 3\) per-sample boxes .* got \(3, 3\)"):
        ego_boxes(poses, torch.zeros(3, 3))


def test_per_sample_ego_shapes_score_each_scene_with_its_own_box():
    # Two identical scenes, a NAVSIM clip and a nuScenes clip: only the Pacifica reaches the agent 3.6 m ahead.
    agents = static_agent(5.6, length=4.0).repeat(2, 1, 1, 1)
    shapes = ego_rows(NAVSIM_EGO, NUSCENES_EGO)  # (2, 3) float32, as batches carry it
    assert collisions_per_step(stopped(2), agents, shapes).all(dim=1).tolist() == [True, False]

    metric = CollisionRate()
    metric.update(stopped(2), agents, shapes, clear_target(2))
    assert float(metric.compute()["collision_any_1s"]) == 0.5
    default = CollisionRate()
    default.update(stopped(2), agents, target=clear_target(2))  # no shapes: the metric's own (nuScenes) box
    assert float(default.compute()["collision_any_1s"]) == 0.0

    scores = PDMSLocal().per_scene(stopped(2), stopped(2), agents, [ROAD, ROAD], torch.zeros(2, 2), shapes)
    assert scores["nc"].tolist() == [0.0, 1.0]


def test_drivable_area_compliance_uses_each_scenes_width():
    # A 2.2 m wide road: the 1.85 m nuScenes box fits, the 2.297 m Pacifica does not.
    narrow = {"drivable_area": [np.array([[-10, -1.1], [60, -1.1], [60, 1.1], [-10, 1.1]], np.float32)], "lane_centerlines": []}
    shapes = ego_rows(NAVSIM_EGO, NUSCENES_EGO)
    scores = PDMSLocal().per_scene(torch.cat([straight(), straight()]), torch.cat([straight(), straight()]),
                                   torch.zeros(2, STEPS + 1, 0, 8), [narrow, narrow], VELOCITY.repeat(2, 1), shapes)  # fmt: skip
    assert scores["dac"].tolist() == [0.0, 1.0]
