"""The mission state machine against a fake world (no network, no physics engine).

The fake world moves the cars exactly along their latest references while positioning, and
while pushing moves the object by the motion its references imply, plus an optional yaw-rate
bias (a slipping object), with the cars riding rigidly on it.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from carpush_common.config import Scenario
from carpush_common.errors import CarpushError, ClcbsError
from carpush_common.fleet.messages import MissionState, SegmentReference
from carpush_common.geometry import compose, integrate_twist, inverse, relative
from carpush_common.mission.legs import Mission
from carpush_common.mission.metrics import SuccessTolerance, goal_error
from carpush_common.mission.params import MissionParams, Observation
from carpush_common.mission.plan_legs import initial_car_poses, split_legs
from carpush_common.mission.references import sample_reference, straight_reference
from carpush_common.planning.plan import Contact, Plan, Segment

SCENARIO = Scenario(name="fake")
CAR = SCENARIO.robots.car
X_AXLE = -SCENARIO.object.size[0] / 2 - CAR.bumper_front
V = 0.3


def _contacts(y0: float, y1: float) -> tuple[Contact, ...]:
    return tuple(
        Contact(robot=i, point=(-0.05, y), normal=(1.0, 0.0), f_normal=2.0, f_tangent=0.0)
        for i, y in enumerate((y0, y1))
    )


def _straight(start, length: float, contacts) -> Segment:
    twist = (V, 0.0, 0.0)
    end = integrate_twist(start, twist, length / V)
    return Segment("straight", tuple(start), end, length, None, twist, (1.0, 0.0, 0.0), contacts)


def _left(start, angle: float, radius_ref: float, contacts) -> Segment:
    w = V / radius_ref
    twist = (V, -w * X_AXLE, w)
    duration = angle / w
    end = integrate_twist(start, twist, duration)
    centre_radius = math.hypot(radius_ref, X_AXLE)
    length = centre_radius * angle
    return Segment(
        "left", tuple(start), end, length, centre_radius, twist, (1.0, 0.1, 0.1), contacts
    )


def _plan(two_legs: bool = True) -> Plan:
    a = _straight((0.0, 0.0, 0.0), 1.0, _contacts(0.2, -0.2))
    segs = [a, _straight(a.end_pose, 0.5, _contacts(0.2, -0.2))]
    if two_legs:
        segs.append(_left(segs[-1].end_pose, 0.5, 1.5, _contacts(0.1, -0.3)))
    return Plan("fake", 0.8, 1.2, tuple(segs))


def _fake_reposition(calls: list):
    def reposition(obj, starts, goals):
        calls.append((obj, starts.copy(), goals.copy()))
        out = []
        for s, g in zip(starts, goals, strict=True):
            t, p, v = straight_reference(tuple(s), tuple(g), 0.3, 0.0, 0.05)
            out.append((t, p, v))
        return out

    return reposition


class FakeWorld:
    def __init__(
        self,
        plan: Plan,
        yaw_bias: float = 0.0,
        frozen_car: int | None = None,
        stuck_object: bool = False,
        slide: tuple[int, float] | None = None,
        slide_until: float = math.inf,
        object_delay: float = 0.0,
        stamped: bool = True,
    ):
        # the object's pose reaches the mission object_delay s late, stamped with its sample
        # time (stamped) or not
        self.object_delay = object_delay
        self.stamped = stamped
        self._seen: list[tuple[float, tuple]] = []
        self.stuck_object = stuck_object
        # (car, m/s): that car's bumper slides along the face while pushing, until slide_until s
        self.slide = slide
        self.slide_until = slide_until
        self.t = 0.0
        self.tick = 0
        self.dt = 0.05
        self.object = plan.segments[0].start_pose
        self.cars = initial_car_poses(plan, CAR, gap=0.02)
        self.refs: dict[int, SegmentReference] = {}
        self.yaw_bias = yaw_bias
        self.frozen_car = frozen_car
        self._in_obj: dict[int, tuple] = {}

    def obs(self) -> Observation:
        self._seen.append((self.t, tuple(self.object)))
        while len(self._seen) > 1 and self._seen[1][0] <= self.t - self.object_delay + 1e-9:
            self._seen.pop(0)
        t_obj, obj = self._seen[0]
        return Observation(
            self.tick,
            self.t,
            self.cars.copy(),
            np.zeros(len(self.cars)),
            obj,
            object_pose_t=t_obj if self.stamped and self.object_delay > 0 else None,
        )

    def apply(self, refs: list[SegmentReference]) -> None:
        for r in refs:
            self.refs[r.car] = r

    def step(self) -> None:
        t1 = self.t + self.dt
        pushing = len(self.refs) == len(self.cars) and all(
            r.phase == "push" for r in self.refs.values()
        )
        if pushing:
            if not self._in_obj:
                self._in_obj = {i: relative(self.object, tuple(self.cars[i])) for i in self.refs}
            r0 = self.refs[0]
            inv0 = inverse(self._in_obj[0])
            o0 = compose(sample_reference(r0.times, r0.poses, r0.speeds, self.t)[0], inv0)
            o1 = compose(sample_reference(r0.times, r0.poses, r0.speeds, t1)[0], inv0)
            delta = relative(o0, o1)
            if self.stuck_object:
                delta = (0.0, 0.0, -self.yaw_bias * self.dt)
            self.object = compose(
                self.object, (delta[0], delta[1], delta[2] + self.yaw_bias * self.dt)
            )
            for i in range(len(self.cars)):
                if self.stuck_object:
                    r = self.refs[i]
                    self.cars[i] = sample_reference(r.times, r.poses, r.speeds, t1)[0]
                elif i != self.frozen_car:
                    if self.slide is not None and i == self.slide[0] and t1 < self.slide_until:
                        x, y, th = self._in_obj[i]
                        self._in_obj[i] = (x, y + self.slide[1] * self.dt, th)
                    self.cars[i] = compose(self.object, self._in_obj[i])
        else:
            self._in_obj = {}
            for i, r in self.refs.items():
                self.cars[i] = sample_reference(r.times, r.poses, r.speeds, t1)[0]
        self.t = t1
        self.tick += 1


def _run(mission: Mission, world: FakeWorld, max_ticks: int = 4000) -> list[MissionState]:
    states = [mission.state]
    for _ in range(max_ticks):
        world.apply(mission.update(world.obs()))
        if states[-1] != mission.state:
            states.append(mission.state)
        if mission.finished:
            break
        world.step()
    return states


def test_legs_group_segments_with_unchanged_contacts() -> None:
    legs = split_legs(_plan())
    assert [(leg.first, len(leg.segments)) for leg in legs] == [(0, 2), (2, 1)]
    # a zero-length piece (a degenerate Dubins word) is skipped, indices stay the plan's
    plan = _plan()
    empty = _left(plan.segments[0].start_pose, 0.0, 1.5, _contacts(0.0, -0.35))
    padded = Plan("fake", 0.8, 1.2, (empty, *plan.segments))
    legs = split_legs(padded)
    assert [leg.indices for leg in legs] == [(1, 2), (3,)]
    bare = Plan("x", 0.8, 1.2, (Segment("straight", (0, 0, 0), (1, 0, 0), 1.0, None, (V, 0, 0)),))
    with pytest.raises(CarpushError, match="no contacts"):
        split_legs(bare)


def test_two_leg_mission_open_loop_reaches_the_goal() -> None:
    plan = _plan()
    calls: list = []
    mission = Mission("m1", SCENARIO, plan, _fake_reposition(calls))
    world = FakeWorld(plan)
    states = _run(mission, world)
    assert states == ["positioning", "pushing", "repositioning", "pushing", "done"]
    assert mission.reason == "" and mission.estop_reason is None
    end = plan.segments[-1].end_pose
    assert math.dist(world.object[:2], end[:2]) < 0.01
    assert abs(world.object[2] - end[2]) < 0.01
    # one repositioning between the legs, from the cars' poses to the next contact poses
    assert len(calls) == 1
    _, starts, goals = calls[0]
    target = np.array([c.car_pose(plan.segments[2].start_pose, CAR) for c in _contacts(0.1, -0.3)])
    assert np.allclose(goals, target)
    before = np.array([c.car_pose(plan.segments[1].end_pose, CAR) for c in _contacts(0.2, -0.2)])
    assert np.allclose(starts, before, atol=1e-6)
    assert mission.ref_ids[0] >= 0 and mission.ref_ids[0] != mission.ref_ids[1]


def test_push_references_ride_with_the_object_and_keep_formation() -> None:
    plan = _plan(two_legs=False)
    mission = Mission("m2", SCENARIO, plan, _fake_reposition([]))
    world = FakeWorld(plan)
    for _ in range(2000):
        refs = mission.update(world.obs())
        world.apply(refs)
        if any(r.phase == "push" for r in refs):
            break
        world.step()
    push = {r.car: r for r in refs}
    assert set(push) == {0, 1}
    in_obj = _contacts(0.2, -0.2)[0].car_pose_in_object(CAR)
    expected_end = compose(plan.segments[-1].end_pose, in_obj)
    assert np.allclose(push[0].poses[-1], expected_end, atol=1e-9)
    assert push[0].speeds[0] == pytest.approx(V) and push[0].speeds[-1] == 0.0
    # the planned 1.5 m at V, braking into the end at stop_decel: v / (2 a) longer
    decel = MissionParams().stop_decel
    duration = push[0].times[-1] - push[0].times[0]
    hold = MissionParams().push_hold  # and the end pose held that long
    assert duration == pytest.approx(1.5 / V + V / (2 * decel) + hold, abs=0.06)
    assert np.allclose(push[0].poses[-2], push[0].poses[-1]) and push[0].speeds[-2] == 0.0
    moving = slice(0, len(push[0].times) - 1)
    ref_speed = np.hypot(*np.diff(push[0].poses[moving, :2], axis=0).T) / np.diff(
        push[0].times[moving]
    )
    assert np.max(-np.diff(ref_speed) / np.diff(push[0].times[moving])[1:]) <= 1.5 * decel
    # car 0 sits 0.4 m left of car 1
    assert np.allclose(push[0].formation, [[1.0, 0.0, 0.4, 0.0]])


def test_feedback_corrects_a_slipping_object_and_open_loop_does_not() -> None:
    plan = _plan(two_legs=False)
    errors = {}
    for feedback in (False, True):
        mission = Mission("m3", SCENARIO, plan, _fake_reposition([]), feedback=feedback)
        world = FakeWorld(plan, yaw_bias=0.02)
        states = _run(mission, world)
        end = plan.segments[-1].end_pose
        errors[feedback] = abs(relative(end, world.object)[1])
        # done only within the goal tolerance: open loop, the slip takes the object out of it
        within = goal_error(world.object, end).within(SuccessTolerance())
        assert states[-1] == ("done" if within else "failed"), mission.reason
        assert within == feedback and (within or mission.reason.startswith("off_goal: "))
        if feedback:
            assert mission.replans > 0
    assert errors[False] > 0.015
    assert errors[True] < errors[False] / 3


def test_feedback_dates_a_late_object_pose_by_its_stamp_when_not_told_the_latency() -> None:
    """The sensor delays the object's pose 0.1 s and the mission assumes 0 (object_latency):
    stamped poses are compared with the formation of their stamp, so the slipping object ends
    about as close as with no delay; undated, the late pose reads as a slip that is not there."""
    plan = _plan(two_legs=False)
    end = plan.segments[-1].end_pose
    errors = {}
    for delay, stamped in ((0.0, True), (0.1, True), (0.1, False)):
        mission = Mission("m8", SCENARIO, plan, _fake_reposition([]), feedback=True)
        world = FakeWorld(plan, yaw_bias=0.02, object_delay=delay, stamped=stamped)
        _run(mission, world)
        errors[delay, stamped] = goal_error(world.object, end).distance_m
    # measured: 1.49 cm with no delay, 1.75 stamped, 2.79 undated
    assert errors[0.1, True] < errors[0.0, True] + 0.004, errors
    assert errors[0.1, True] < errors[0.1, False] - 0.005, errors


def test_frozen_car_loses_contact_and_fails() -> None:
    plan = _plan(two_legs=False)
    mission = Mission("m4", SCENARIO, plan, _fake_reposition([]))
    world = FakeWorld(plan, frozen_car=1)
    states = _run(mission, world)
    assert states[-1] == "failed"
    assert mission.reason.startswith("contact_lost: car 1")
    assert mission.estop_reason == mission.reason


@pytest.mark.parametrize("feedback", [False, True])
def test_a_bumper_that_keeps_sliding_fails_with_how_far_it_slid(feedback: bool) -> None:
    """Open loop at once; with feedback after max_regrasps re-grasps that each slid again."""
    plan = _plan(two_legs=False)
    params = MissionParams()
    calls: list = []
    mission = Mission("m6", SCENARIO, plan, _fake_reposition(calls), feedback=feedback)
    world = FakeWorld(plan, slide=(1, 0.04))  # 4 cm/s along the face: past 5 cm in 1.3 s
    states = _run(mission, world)
    assert states[-1] == "failed"
    regrasps = params.max_regrasps if feedback else 0
    assert len(mission.regrasps) == regrasps and len(calls) == regrasps
    pattern = r"slip: car 1 slid (\d+\.\d) cm along the face \(limit 5\.0 cm\) in leg 0"
    if feedback:
        pattern += f"; {regrasps} re-grasps before"
    m = re.fullmatch(pattern, mission.reason)
    assert m, mission.reason
    assert params.contact_slip_limit < mission.max_slide < params.contact_slip_limit + 0.005
    assert float(m.group(1)) == pytest.approx(mission.max_slide * 100, abs=0.05)
    assert mission.estop_reason == mission.reason


def test_a_slid_bumper_is_regrasped_and_the_push_goes_on_to_the_goal() -> None:
    plan = _plan(two_legs=False)
    calls: list = []
    mission = Mission("m9", SCENARIO, plan, _fake_reposition(calls), feedback=True)
    # car 1 slides 2 cm/s for the first 3.5 s (past 5 cm once), then holds
    world = FakeWorld(plan, slide=(1, 0.02), slide_until=3.5)
    states = _run(mission, world)
    assert states == ["positioning", "pushing", "repositioning", "pushing", "done"], mission.reason
    assert len(mission.regrasps) == 1 and mission.regrasps[0].startswith("car 1 slid 5.")
    # the re-grasp took the cars back to the leg's contacts on the object as it then lay
    obj, _, goals = calls[0]
    leg = split_legs(plan)[0]
    for c in leg.contacts:
        assert np.allclose(goals[c.robot], c.car_pose(obj, CAR), atol=1e-9)
    assert goal_error(world.object, plan.segments[-1].end_pose).distance_m < 0.01


def test_a_bumper_that_slides_within_the_bound_does_not_fail() -> None:
    plan = _plan(two_legs=False)
    mission = Mission("m7", SCENARIO, plan, _fake_reposition([]))
    world = FakeWorld(plan, slide=(0, 0.005))  # the 1.5 m leg at 0.3 m/s: about 3 cm in all
    states = _run(mission, world)
    assert states[-1] == "done", mission.reason
    assert 0.02 < mission.max_slide < MissionParams().contact_slip_limit


def test_object_far_from_plan_fails_with_deviation() -> None:
    plan = _plan(two_legs=False)
    mission = Mission("m5", SCENARIO, plan, _fake_reposition([]))
    world = FakeWorld(plan)
    for _ in range(3000):
        world.apply(mission.update(world.obs()))
        if mission.state == "pushing" and world.t > 2.0:
            # drifting off sideways at 0.2 m/s (a teleport would be a pose jump)
            world.object = compose(world.object, (0.0, 0.01, 0.0))
        if mission.finished:
            break
        world.step()
    assert mission.state == "failed"
    assert mission.reason.startswith("object_deviation")


def test_cars_that_never_move_time_out_while_positioning() -> None:
    plan = _plan(two_legs=False)
    mission = Mission("m6", SCENARIO, plan, _fake_reposition([]))
    world = FakeWorld(plan)
    world.cars[:, 0] -= 0.3  # 0.3 m back: a straight approach, never driven
    for _ in range(3000):
        mission.update(world.obs())
        if mission.finished:
            break
        world.t += world.dt
    assert mission.state == "failed"
    assert mission.reason.startswith("positioning_timeout: car")


def test_far_start_uses_the_repositioning_planner_and_its_failure_fails_the_mission() -> None:
    plan = _plan(two_legs=False)
    calls: list = []
    mission = Mission("m7", SCENARIO, plan, _fake_reposition(calls))
    world = FakeWorld(plan)
    world.cars[0] = (-1.0, 1.0, 1.0)
    assert _run(mission, world)[-1] == "done"
    assert len(calls) == 1

    def broken(obj, starts, goals):
        raise ClcbsError("no_solution", "boxed in")

    mission = Mission("m8", SCENARIO, plan, broken)
    world = FakeWorld(plan)
    world.cars[0] = (-1.0, 1.0, 1.0)
    _run(mission, world)
    assert mission.state == "failed"
    assert "no_solution: boxed in" in mission.reason


def test_external_failure_requests_an_emergency_stop_once() -> None:
    plan = _plan(two_legs=False)
    mission = Mission("m9", SCENARIO, plan, _fake_reposition([]))
    world = FakeWorld(plan)
    world.apply(mission.update(world.obs()))
    mission.fail("car_lost: car 1 liveliness token disappeared")
    assert mission.state == "failed"
    assert mission.estop_reason is not None and mission.estop_reason.startswith("car_lost")
    mission.fail("something else")
    assert mission.reason.startswith("car_lost")
    assert mission.update(world.obs()) == []


def _u_turn_plan() -> Plan:
    c = _contacts(0.2, -0.2)
    a = _left((0.0, 0.0, 0.0), math.pi / 2, 1.5, c)
    b = _straight(a.end_pose, 1.0, c)
    d = _left(b.end_pose, math.pi / 2, 1.5, c)
    return Plan("uturn", 0.8, 1.5, (a, b, d))


@pytest.mark.parametrize("feedback", [False, True])
def test_u_turn_runs_to_its_end_in_both_modes(feedback: bool) -> None:
    # the path passes behind its own end pose: the end must be decided by progress, not by the
    # end pose's half-plane alone
    plan = _u_turn_plan()
    # open loop the slip takes the object some cm off: judged with a tolerance of that size
    params = MissionParams() if feedback else MissionParams(goal_tolerance=0.2)
    mission = Mission("u1", SCENARIO, plan, _fake_reposition([]), params, feedback=feedback)
    world = FakeWorld(plan, yaw_bias=0.01 if feedback else 0.002)
    assert _run(mission, world)[-1] == "done", mission.reason
    end = plan.segments[-1].end_pose
    assert math.dist(world.object[:2], end[:2]) < (0.03 if feedback else 0.2)
    assert world.t > plan.path_length / V


def test_a_push_that_ends_far_from_the_goal_fails() -> None:
    plan = _plan(two_legs=False)
    params = MissionParams(deviation_limit=100.0, contact_gap_limit=100.0)
    mission = Mission("m10", SCENARIO, plan, _fake_reposition([]), params)
    world = FakeWorld(plan, stuck_object=True)
    assert _run(mission, world)[-1] == "failed"
    assert mission.reason.startswith("off_goal: 150.0 cm and +0.000 rad from the goal")
    assert mission.estop_reason == mission.reason


def test_done_only_within_the_goal_tolerance_else_off_goal_with_the_miss() -> None:
    # open loop, a slipping object ends a few cm off: done under a loose tolerance, failed
    # (off_goal, the miss in the reason) under one tighter than the miss, in position or heading
    plan = _plan(two_legs=False)
    loose = MissionParams(goal_tolerance=1.0, goal_heading_tolerance=1.0)
    mission = Mission("m11", SCENARIO, plan, _fake_reposition([]), loose)
    world = FakeWorld(plan, yaw_bias=0.02)
    assert _run(mission, world)[-1] == "done" and mission.reason == ""
    end = plan.segments[-1].end_pose
    miss = math.dist(world.object[:2], end[:2])
    turn = world.object[2] - end[2]
    assert miss > 0.02 and abs(turn) > 0.02
    for tight in (
        MissionParams(goal_tolerance=miss / 2, goal_heading_tolerance=1.0),
        MissionParams(goal_tolerance=1.0, goal_heading_tolerance=abs(turn) / 2),
    ):
        mission = Mission("m12", SCENARIO, plan, _fake_reposition([]), tight)
        assert _run(mission, FakeWorld(plan, yaw_bias=0.02))[-1] == "failed"
        assert mission.reason.startswith(f"off_goal: {100 * miss:.1f} cm and {turn:+.3f} rad")
        assert f"tolerance {100 * tight.goal_tolerance:.1f} cm" in mission.reason
    # the default is the success tolerance of carpush run (metrics.SuccessTolerance)
    default = MissionParams()
    assert (default.goal_tolerance, default.goal_heading_tolerance) == (0.05, 0.1)


def test_clcbs_paths_become_signed_speed_references() -> None:
    from carpush_common.mission.acceptance import clcbs_path_to_reference

    r = 1.0
    times = np.array([0.0, 0.5, 1.0, 1.5])
    # forward 0.2 m straight, then reverse along a left arc of radius 1 (0.2 rad), then wait
    p1 = (0.2, 0.0, 0.0)
    p2 = (0.2 - r * math.sin(0.2), r * (1 - math.cos(0.2)), -0.2)
    poses = np.array([(0.0, 0.0, 0.0), p1, p2, p2])
    direction = np.array([0.0, 1.0, -1.0, 0.0])
    t, p, v = clcbs_path_to_reference(times, poses, direction)
    assert np.allclose(t, times) and p is poses
    assert v[0] == pytest.approx(0.2 / 0.5)
    assert v[1] == pytest.approx(-0.2 * r / 0.5)  # arc length, not chord
    assert v[2] == 0.0 and v[3] == 0.0


def _front_contacts(y0: float, y1: float) -> tuple[Contact, ...]:
    """Bumpers on the front face (body x = +0.05), pushing the object along body -x."""
    return tuple(
        Contact(robot=i, point=(0.05, y), normal=(-1.0, 0.0), f_normal=2.0, f_tangent=0.0)
        for i, y in enumerate((y0, y1))
    )


def _front_segment(start, length: float, contacts, radius_ref: float | None = None) -> Segment:
    """A front-face push: the formation (behind the front face, heading -x of the object) drives
    straight, or left on ``radius_ref``; the object's body twist is (-V, w x_axle, w)."""
    if radius_ref is None:
        twist = (-V, 0.0, 0.0)
        end = integrate_twist(start, twist, length / V)
        return Segment("straight", tuple(start), end, length, None, twist, None, contacts, "front")
    w = V / radius_ref
    twist = (-V, w * X_AXLE, w)
    duration = length / math.hypot(twist[0], twist[1])
    end = integrate_twist(start, twist, duration)
    radius = math.hypot(twist[0], twist[1]) / w
    return Segment("left", tuple(start), end, length, radius, twist, None, contacts, "front")


def _face_change_plan() -> Plan:
    a = _straight((0.0, 0.0, 0.0), 1.0, _contacts(-0.2, 0.2))
    b = _front_segment(a.end_pose, 0.8, _front_contacts(-0.2, 0.2), radius_ref=1.5)
    return Plan("faces", 0.8, 1.5, (a, b))


@pytest.mark.parametrize("feedback", [False, True])
def test_a_change_of_face_repositions_the_cars_and_pushes_back(feedback: bool) -> None:
    plan = _face_change_plan()
    calls: list = []
    mission = Mission("f1", SCENARIO, plan, _fake_reposition(calls), feedback=feedback)
    world = FakeWorld(plan, yaw_bias=0.01 if feedback else 0.0)
    states = _run(mission, world)
    assert states == ["positioning", "pushing", "repositioning", "pushing", "done"], mission.reason
    # the repositioning takes every car from the rear face round to its front-face contact
    ((obj, starts, goals),) = calls
    assert np.allclose(goals, [c.car_pose(obj, CAR) for c in _front_contacts(-0.2, 0.2)], atol=1e-9)
    for s, g in zip(starts, goals, strict=True):
        assert relative(obj, tuple(s))[0] < 0.0 < relative(obj, tuple(g))[0]
    end = plan.segments[-1].end_pose
    assert math.dist(world.object[:2], end[:2]) < 0.03
    # the object went forwards, then backwards along body x
    assert world.object[0] < plan.segments[0].end_pose[0]


def test_feedback_on_the_front_face_corrects_a_slipping_object() -> None:
    seg = _front_segment((0.0, 0.0, 0.0), 1.5, _front_contacts(-0.2, 0.2))
    plan = Plan("front", 0.8, 1.5, (seg,))
    errors = {}
    for feedback in (False, True):
        mission = Mission("f2", SCENARIO, plan, _fake_reposition([]), feedback=feedback)
        world = FakeWorld(plan, yaw_bias=0.02)
        # open loop, the slip takes the object out of the goal tolerance (off_goal)
        assert _run(mission, world)[-1] == ("done" if feedback else "failed"), mission.reason
        assert feedback or mission.reason.startswith("off_goal: ")
        errors[feedback] = abs(relative(seg.end_pose, world.object)[1])
    assert errors[False] > 0.015
    assert errors[True] < errors[False] / 3


# ---------------------------------------------------------------------------------------------
# stale and contradicted poses (carpush_common.fleet.pose_watch)


def _push_until(mission: Mission, world: FakeWorld, t: float) -> None:
    for _ in range(4000):
        world.apply(mission.update(world.obs()))
        if mission.state == "pushing" and world.t >= t:
            return
        world.step()
    raise AssertionError("never got to push")


def _pause(mission: Mission, world: FakeWorld, seconds: float, which: str = "object"):
    """``seconds`` of a frozen pose stream (the pose and its stamp held at the pause's start):
    the cars drive on blind until the mission holds, then hold. Returns every reference the
    mission sent meanwhile and the reasons it gave."""
    t0, frozen = world.t, world.obs()
    sent, reasons = [], set()
    while world.t < t0 + seconds - 1e-9:
        if mission.holding:
            world.t += world.dt
            world.tick += 1
        else:
            world.step()
        o = world.obs()
        if which == "object":
            o = Observation(o.tick, o.t, o.car_poses, o.car_speeds, frozen.object_pose, None, t0)
        else:
            cars, stamps = o.car_poses.copy(), [o.t] * len(world.cars)
            cars[int(which)], stamps[int(which)] = frozen.car_poses[int(which)], t0
            o = Observation(o.tick, o.t, cars, o.car_speeds, o.object_pose, stamps)
        sent += mission.update(o)
        reasons.add(mission.reason)
        if mission.finished:
            break
    return sent, reasons


@pytest.mark.parametrize("feedback", [False, True])
def test_a_pose_pause_mid_push_holds_then_resumes_shifted_and_finishes(feedback: bool) -> None:
    plan = _plan()
    mission = Mission("mp", SCENARIO, plan, _fake_reposition([]), feedback=feedback)
    world = FakeWorld(plan)
    _push_until(mission, world, 2.0)
    before = {r.car: r for r in world.refs.values()}
    sent, reasons = _pause(mission, world, 4.0)
    # held from the first tick the pose is older than stale_after (0.15 s)
    assert sent == [] and reasons == {"", "holding: object pose stale"}
    assert mission.state == "pushing" and mission.holds == 1
    refs = mission.update(world.obs())
    assert mission.reason == "" and len(refs) == 2
    for r in refs:  # the held references again, as much later as the cars held
        old = before[r.car]
        assert r.ref_id > old.ref_id
        # the cars drove on their reference until the pose was stale, then held
        held = 4.0 - mission.pose_watch.stale_after
        assert r.times[0] - old.times[0] == pytest.approx(held, abs=0.06)
        assert np.allclose(r.poses, old.poses)
    world.apply(refs)
    world.step()
    states = _run(mission, world)
    assert states[-1] == "done", mission.reason
    end = plan.segments[-1].end_pose
    assert math.dist(world.object[:2], end[:2]) < 0.02


def test_an_object_moved_during_a_pause_is_replanned_from_its_measured_pose() -> None:
    plan = _plan(two_legs=False)
    mission = Mission("mr", SCENARIO, plan, _fake_reposition([]))
    world = FakeWorld(plan)
    _push_until(mission, world, 2.0)
    _pause(mission, world, 1.0)
    world.object = compose(world.object, (0.0, 0.08, 0.0))  # pushed aside while unseen
    replans = mission.replans
    refs = mission.update(world.obs())
    assert len(refs) == 2 and mission.replans == replans + 1
    # the new references start where the cars are (not on the old path 8 cm away)
    for r in refs:
        assert math.dist(r.poses[0][:2], world.cars[r.car][:2]) < 0.02


def test_poses_stale_past_the_limit_fail_the_mission_naming_the_pose() -> None:
    plan = _plan(two_legs=False)
    mission = Mission("ms", SCENARIO, plan, _fake_reposition([]))
    world = FakeWorld(plan)
    _push_until(mission, world, 1.0)
    _, reasons = _pause(mission, world, 10.5, which="1")
    assert "holding: car 1 pose stale" in reasons
    assert mission.state == "failed"
    assert mission.reason.startswith("pose_stale: car 1 pose stale for 10.0 s")
    assert mission.estop_reason == mission.reason


def test_a_jumping_pose_and_swapped_cars_stop_the_mission_naming_the_car() -> None:
    plan = _plan(two_legs=False)
    for kind in ("jump", "swap"):
        mission = Mission("mj", SCENARIO, plan, _fake_reposition([]))
        world = FakeWorld(plan)
        _push_until(mission, world, 1.0)
        world.step()
        o = world.obs()
        cars = o.car_poses.copy()
        if kind == "jump":
            cars[1, 1] += 0.4
        else:
            cars[[0, 1]] = cars[[1, 0]]
        mission.update(Observation(o.tick, o.t, cars, o.car_speeds, o.object_pose))
        assert mission.state == "failed"
        if kind == "jump":
            assert mission.reason.startswith("pose_jump: car 1 pose jumped 0.4")
        else:
            assert mission.reason.startswith("pose_swap: car 0 and car 1 swapped identities")
        assert mission.estop_reason == mission.reason
