"""Feedback inside the physics: whatever the feedback law makes of a disturbed push, no car's
reference turns tighter than its limit and the formation's no tighter than the bound of the
stability notion the feedback uses (``mission.feedback.push_radius_limits``): by default the composite
contact's radius of the leg's contacts (every car then within its steering limit, eq. 6), with
``feedback_stability = "plan"`` the plan's r_min_object (and r_min_car per car under the paper's
eq. 2), on every bundled scenario. The references are recorded from the real Mission driving a
kinematic fake world whose object slips (no network, no physics engine); the fleet tests check
the same on the references recorded over Zenoh (tests/fleets/test_fleet_scenarios.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from carpush_common.config import load_scenario
from carpush_common.fleet.messages import SegmentReference
from carpush_common.geometry import compose, inverse, relative
from carpush_common.mission.feedback import FeedbackStability, push_curvatures, push_radius_limits
from carpush_common.mission.legs import Mission
from carpush_common.mission.params import MissionParams, Observation
from carpush_common.mission.plan_legs import initial_car_poses, split_legs
from carpush_common.mission.references import sample_reference, straight_reference
from carpush_common.planning.pipeline import make_plan

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = sorted(p.stem for p in (ROOT / "scenarios").glob("*.toml"))
# e2e tier: seconds each on 2 cores (planning, allocation and a mission for each bias)
SLOW = {
    "four_cars",
    "obstacles",
    "three_cars",
    "reposition",
    "case3",
    "face_change",
    "four_cars_turn",
    "three_cars_turn",
}
TOL = 1e-3  # relative: finite differences of sampled arcs


def _reposition(obj, starts, goals):
    return [
        straight_reference(tuple(s), tuple(g), 0.3, 0.0, 0.05)
        for s, g in zip(starts, goals, strict=True)
    ]


def _record(
    name: str, yaw_bias: float, slide: float, stability: FeedbackStability = "composite"
) -> tuple[Mission, list[SegmentReference]]:
    """Run a feedback mission of scenario ``name`` in a fake world: cars follow their references
    exactly; while pushing, the object moves as the references imply plus a yaw-rate bias
    (rad/s) and a sideways slide along the bumpers (m/s, object frame), the cars riding on it."""
    scenario = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    plan = make_plan(scenario)
    params = MissionParams(feedback_stability=stability)
    mission = Mission("limits", scenario, plan, _reposition, params, feedback=True)
    car = scenario.robots.car
    cars = initial_car_poses(plan, car, gap=0.02)
    obj = plan.segments[0].start_pose
    refs: dict[int, SegmentReference] = {}
    recorded: list[SegmentReference] = []
    in_obj: dict[int, tuple[float, float, float]] = {}
    t, dt = 0.0, 0.05
    for tick in range(int(3 * plan.path_length / car.push_speed / dt) + 4000):
        new = mission.update(Observation(tick, t, cars.copy(), np.zeros(len(cars)), obj))
        for r in new:
            refs[r.car] = r
        recorded += new
        if mission.finished:
            break
        t1 = t + dt
        if refs and all(r.phase == "push" for r in refs.values()) and len(refs) == len(cars):
            if not in_obj:
                in_obj = {i: relative(obj, tuple(cars[i])) for i in refs}
            r0 = refs[0]
            inv0 = inverse(in_obj[0])
            o0 = compose(sample_reference(r0.times, r0.poses, r0.speeds, t)[0], inv0)
            o1 = compose(sample_reference(r0.times, r0.poses, r0.speeds, t1)[0], inv0)
            dx, dy, dth = relative(o0, o1)
            obj = compose(obj, (dx, dy + slide * dt, dth + yaw_bias * dt))
            for i in range(len(cars)):
                cars[i] = compose(obj, in_obj[i])
        else:
            in_obj = {}
            for i, r in refs.items():
                cars[i] = sample_reference(r.times, r.poses, r.speeds, t1)[0]
        t = t1
    return mission, recorded


def _worst_formation_curvature(name: str, stability: FeedbackStability) -> tuple[Mission, float]:
    """Record feedback missions of ``name`` with slips of both signs and check every push
    reference against its leg's limits; returns the mission and the largest |curvature| of the
    formation's reference point over them, relative to its leg's limit (1: at the limit)."""
    worst = 0.0
    for yaw_bias, slide in ((0.03, -0.01), (-0.03, 0.01)):
        mission, refs = _record(name, yaw_bias, slide, stability)
        plan, car = mission.plan, mission.car
        pushes = [r for r in refs if r.phase == "push"]
        assert pushes and mission.replans > 0, mission.reason
        point = (mission.x_axle, 0.0, 0.0)
        for r in pushes:
            k = next(k for k, leg in enumerate(mission.legs) if r.segment in leg.indices)
            leg = mission.legs[k]
            contact = next(c for c in leg.contacts if c.robot == r.car)
            car_limit, formation_limit = push_radius_limits(
                mission.scenario, plan, leg.contacts, stability
            )
            assert (car_limit, formation_limit) == mission.radius_limits[k]
            # never looser than what the plan itself may turn at, never tighter than eq. 6
            assert formation_limit <= plan.r_min_object + 1e-9
            assert car_limit >= car.wheelbase / math.tan(car.max_steer) - 1e-9
            kappa_car, kappa_formation = push_curvatures(
                r.poses, r.speeds, contact.car_pose_in_object(car), point
            )
            assert np.max(np.abs(kappa_car)) <= (1 + TOL) / car_limit, (r.car, r.ref_id)
            assert np.max(np.abs(kappa_formation)) <= (1 + TOL) / formation_limit
            worst = max(worst, float(np.max(np.abs(kappa_formation))) * formation_limit)
    return mission, worst


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in SCENARIOS]
)
def test_push_references_stay_inside_the_stable_push_limits(name: str) -> None:
    mission, worst = _worst_formation_curvature(name, "composite")
    turns = any(s.kind != "straight" for s in mission.plan.segments)
    if turns:  # the limit is reached (the check is not vacuous) but never passed
        assert worst > 0.98


def test_feedback_tightens_a_per_car_plan_only_to_the_composite_bound() -> None:
    # case 2 is planned with the paper's per-car bound (1.962 m) and ends in a turn at it; the
    # feedback may tighten that turn down to its contacts' composite radius (1.456 m) and no
    # further; with feedback_stability = "plan" it never passes the plan's own bound
    scenario = load_scenario(ROOT / "scenarios" / "case2.toml")
    plan = make_plan(scenario)
    (leg,) = split_legs(plan)
    car = scenario.robots.car
    r_car, r_formation = push_radius_limits(scenario, plan, leg.contacts)
    assert plan.stability == "per_car" and plan.r_min_object == pytest.approx(1.962, abs=1e-3)
    assert r_formation == pytest.approx(1.456, abs=1e-3)
    # the innermost car (0.29 m off the middle) still turns wider than it can steer
    assert r_formation - 0.29 > car.wheelbase / math.tan(car.max_steer) == pytest.approx(r_car)
    assert push_radius_limits(scenario, plan, leg.contacts, "plan") == (
        plan.r_min_car,
        plan.r_min_object,
    )
    _, worst_plan = _worst_formation_curvature("case2", "plan")
    assert 0.98 < worst_plan <= 1 + TOL  # at the plan's bound, never past it
    _, worst = _worst_formation_curvature("case2", "composite")
    # past the plan's bound (the turn is tightened), at most to the composite one
    assert worst * plan.r_min_object / r_formation > 1.0 + 0.02


def test_curvatures_of_a_reference_are_those_of_its_arcs() -> None:
    # a car 0.25 m to the left of the reference point, the formation turning left at R = 2 m:
    # the car turns about the same centre at 1.75 m
    r_ref, y = 2.0, 0.25
    car_in_obj = (-0.4, y, 0.0)
    point = (-0.4, 0.0, 0.0)
    s = np.linspace(0.0, 1.0, 40)
    centre = (0.0, r_ref)
    poses = np.stack(
        [
            centre[0] + (r_ref - y) * np.sin(s / r_ref),
            centre[1] - (r_ref - y) * np.cos(s / r_ref),
            s / r_ref,
        ],
        axis=1,
    )
    k_car, k_formation = push_curvatures(poses, np.full(40, 0.3), car_in_obj, point)
    np.testing.assert_allclose(k_car, 1 / (r_ref - y), rtol=1e-4)
    np.testing.assert_allclose(k_formation, 1 / r_ref, rtol=1e-4)
    assert math.isclose(float(np.mean(k_car)), 1 / 1.75, rel_tol=1e-4)
