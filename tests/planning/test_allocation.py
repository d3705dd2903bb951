"""Force allocation: contacts and forces per twist, checked against the constraints themselves."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from proxsuite import proxqp

from carpush_common.config import (
    AllocationParams,
    ObjectSpec,
    RobotsSpec,
    Scenario,
    StabilityMode,
)
from carpush_common.errors import AllocationError, ScenarioError
from carpush_common.geometry import integrate_twist
from carpush_common.planning.allocation import (
    Allocation,
    _context,
    _min_share,
    allocate,
    allocate_segments,
    contact_wrench,
)
from carpush_common.planning.mechanics import (
    composite_contact,
    composite_intervals,
    formation_radii,
    is_stable_icr,
    limit_surface,
    object_faces,
    team_radii,
)
from carpush_common.planning.plan import Contact, Segment

SPEED = 0.3


def make_scenario(count: int = 2, length: float = 0.8, **robots) -> Scenario:
    """Default scenario with ``count`` cars; heavier objects for more cars keep one car unable."""
    obj = ObjectSpec(size=(0.1, length, 0.1), mass=1.5 * max(count, 2) / 2)
    return Scenario(f"alloc-{count}", object=obj, robots=RobotsSpec(count=count, **robots))


def x_axle(sc: Scenario) -> float:
    return -sc.object.size[0] / 2 - sc.robots.car.bumper_front


def arc_twist(
    sc: Scenario, radius: float | None, speed: float = SPEED
) -> tuple[float, float, float]:
    """Twist of the formation reference point moving at ``speed`` on a signed ``radius`` (left > 0)."""
    if radius is None:
        return (speed, 0.0, 0.0)
    w = speed / radius
    return (speed, -w * x_axle(sc), w)


def check_allocation(sc: Scenario, twist, a: Allocation) -> None:
    """Every constraint of paper II-B, evaluated from the returned contacts."""
    team, car = sc.robots, sc.robots.car
    ls = limit_surface(sc.object, sc.allocation.limit_surface)
    np.testing.assert_allclose(a.wrench, ls.wrench_from_twist(twist), atol=1e-12)
    np.testing.assert_allclose(contact_wrench(a.contacts), a.wrench, atol=1e-6)
    assert [c.robot for c in a.contacts] == list(range(team.count))
    face = next(f for f in object_faces(sc.object.size) if f.name == a.face)
    pos = [float(np.dot(np.subtract(c.point, face.middle), face.tangent)) for c in a.contacts]
    assert pos == sorted(pos)
    gap = max(car.bumper_width, car.chassis_width) + sc.allocation.min_gap
    assert np.all(np.diff(pos) >= gap - 1e-9)
    assert max(abs(p) for p in pos) <= face.length / 2 - car.bumper_width / 2 + 1e-9
    r_car = team_radii(sc).r_min_car
    composite = team_radii(sc).stability == "composite"
    vx, vy, w = twist
    if composite and abs(w) > 1e-12:
        # the rotation centre lies in the stable set of the contacts' composite line contact
        lo = min(pos) - car.bumper_width / 2
        hi = max(pos) + car.bumper_width / 2
        spans = composite_intervals(
            sc.object.size, face, [lo], [hi], team.mu_contact, -car.bumper_front
        )
        icr = np.array([-vy / w, vx / w]) - np.array(face.middle)
        assert spans.contains(float(icr @ np.array(face.tangent)))[0]
    for c in a.contacts:
        assert c.normal == face.normal
        assert -1e-9 <= c.f_normal <= team.max_push_force + 1e-9
        assert abs(c.f_tangent) <= team.mu_contact * c.f_normal + 1e-9
        ax, ay, th = c.car_pose_in_object(car)
        v = np.array([vx - w * ay, vy + w * ax])
        heading = np.array([math.cos(th), math.sin(th)])
        lateral = np.array([-heading[1], heading[0]])
        assert abs(v @ lateral) <= 1e-3 * np.linalg.norm(v)
        assert v @ heading > 0
        if abs(w) > 1e-12:
            drivable = car.min_turning_radius if composite else r_car
            assert np.linalg.norm(v) / abs(w) >= drivable - 1e-9
    fn = np.array([c.f_normal for c in a.contacts])
    ft = np.array([c.f_tangent for c in a.contacts])
    p = sc.allocation
    expected = p.weight_l1 * (fn.sum() + np.abs(ft).sum()) + p.weight_linf * fn.max()
    assert a.objective == pytest.approx(expected, abs=1e-9)


def test_two_cars_straight_push_is_symmetric():
    sc = make_scenario()
    a = allocate((SPEED, 0.0, 0.0), sc)
    check_allocation(sc, (SPEED, 0.0, 0.0), a)
    assert a.face == "rear"
    (c0, c1) = a.contacts
    assert c0.point[0] == pytest.approx(-0.05) and c1.point[0] == pytest.approx(-0.05)
    assert c0.point[1] == pytest.approx(-c1.point[1], abs=1e-12) and c0.point[1] < 0
    assert c0.f_normal == pytest.approx(c1.f_normal, abs=1e-7)
    assert c0.f_normal == pytest.approx(1.5 * 9.81 * 0.4 / 2, abs=1e-6)
    assert abs(c0.f_tangent) < 1e-7 and abs(c1.f_tangent) < 1e-7
    assert a.candidates > 1 and a.qp_solves == 1


def test_one_car_alone_cannot_push_default():
    sc = make_scenario(count=1)
    with pytest.raises(AllocationError) as err:
        allocate((SPEED, 0.0, 0.0), sc)
    assert err.value.binding == "force_limit"
    assert "max_push_force" in str(err.value)
    # with a stronger car the same push works
    strong = make_scenario(count=1, max_push_force=6.0)
    check_allocation(strong, (SPEED, 0.0, 0.0), allocate((SPEED, 0.0, 0.0), strong))


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_defaults_two_cars_realise_straight_and_tightest_arcs(sign):
    sc = make_scenario()
    r_obj = formation_radii(sc)[1]
    for radius in (None, sign * r_obj, sign * 1.5 * r_obj):
        twist = arc_twist(sc, radius)
        check_allocation(sc, twist, allocate(twist, sc))


@pytest.mark.parametrize(("count", "length"), [(3, 0.8), (3, 1.2), (4, 1.2), (4, 1.6)])
def test_three_and_four_cars(count, length):
    sc = make_scenario(count=count, length=length)
    r_obj = formation_radii(sc)[1]
    for radius in (None, r_obj, -r_obj):
        twist = arc_twist(sc, radius)
        a = allocate(twist, sc)
        check_allocation(sc, twist, a)
        assert len(a.contacts) == count


def test_four_cars_do_not_fit_on_a_short_face():
    sc = make_scenario(count=4, length=0.8)
    with pytest.raises(AllocationError) as err:
        allocate((SPEED, 0.0, 0.0), sc)
    assert err.value.binding == "contact_space"


@pytest.mark.parametrize("twist", [(0.3, 0.1, 0.0), (0.2, 0.2, 0.0), (0.3, 0.0, 0.3)])
def test_kinematically_impossible_twist(twist):
    with pytest.raises(AllocationError) as err:
        allocate(twist, make_scenario())
    assert err.value.binding == "kinematics"


def test_sideways_twist_has_no_room_on_the_short_face():
    # pushing from the right face is kinematically fine, but a 0.22 m bumper needs more than 0.1 m
    with pytest.raises(AllocationError) as err:
        allocate((0.0, SPEED, 0.0), make_scenario())
    assert err.value.binding == "contact_space"


def test_backward_twist_uses_the_front_face():
    sc = make_scenario()
    twist = (-SPEED, 0.0, 0.0)
    a = allocate(twist, sc)
    assert a.face == "front"
    check_allocation(sc, twist, a)


def test_friction_and_car_radius_bindings():
    # a tight arc whose lateral force exceeds the friction cone (|f_t|/f_n = 0.428 / R)
    low = make_scenario(mu_contact=0.3)
    twist = arc_twist(low, 1.0)
    with pytest.raises(AllocationError) as err:
        allocate(twist, low)
    assert err.value.binding == "friction_cone"
    assert "mu_contact" in str(err.value)
    # with enough friction the same arc is still tighter than the stable car radius
    high = make_scenario(mu_contact=0.5)
    with pytest.raises(AllocationError) as err:
        allocate(arc_twist(high, 1.0), high)
    assert err.value.binding == "car_radius"
    assert high.robots.car.min_turning_radius < 1.0  # stability, not steering, binds here


def test_bad_twist_is_a_value_error():
    with pytest.raises(ValueError, match="zero twist"):
        allocate((0.0, 0.0, 0.0), make_scenario())


@pytest.mark.parametrize("stability", ["per_car", "composite"])
def test_closed_form_ranking_matches_brute_force_lp(stability: StabilityMode):
    """The layout the enumeration picks costs what the best LP over every layout costs, the
    layouts filtered by the stability rule evaluated independently (per car: |R_ref - s| >=
    r_car; composite: the scalar Lynch & Mason test of the layout's composite contact)."""
    sc = dataclasses.replace(
        make_scenario(), planner=dataclasses.replace(make_scenario().planner, stability=stability)
    )
    ctx = _context(sc.object, sc.robots, sc.allocation)
    rear = ctx.faces[0]
    ls = limit_surface(sc.object, sc.allocation.limit_surface)
    r_obj = formation_radii(sc)[1]
    car = sc.robots.car
    r_car = team_radii(sc).r_min_car
    for radius in (None, r_obj, -1.3 * r_obj, 4.0):
        twist = arc_twist(sc, radius)
        a = allocate(twist, sc)
        wrench = ls.wrench_from_twist(twist)
        best = math.inf
        for idx in rear.layouts:
            s = rear.positions[idx]
            if radius is not None and stability == "per_car":
                if np.any(np.abs(radius - s) < r_car - 1e-9):
                    continue
            elif radius is not None:
                if np.any(np.abs(radius - s) < car.min_turning_radius - 1e-9):
                    continue
                contact = composite_contact(
                    sc.object.size, rear.face, s, car.bumper_width, sc.robots.mu_contact
                )
                half, bw = rear.face.length / 2, car.bumper_width / 2
                mid = (max(s.min() - bw, -half) + min(s.max() + bw, half)) / 2  # contact frame
                if not is_stable_icr((-car.bumper_front, radius - mid), contact):
                    continue
            x = ctx.solve(ctx.jacobian(rear.face, s), wrench)
            if x is None or np.max(np.abs(ctx.jacobian(rear.face, s) @ x - wrench)) > 1e-7:
                continue
            n = sc.robots.count
            cost = x[:n].sum() + np.abs(x[n : 2 * n]).sum() + x[:n].max()
            best = min(best, cost)
        assert a.objective == pytest.approx(best, abs=1e-5)


@settings(max_examples=60, deadline=None)
@given(
    curvature=st.floats(-1.0, 1.0),
    speed=st.floats(0.05, 0.9),
    count_len=st.sampled_from([(2, 0.8), (3, 0.8), (3, 1.2), (4, 1.6)]),
)
def test_random_feasible_twists_residual(curvature, speed, count_len):
    count, length = count_len
    sc = make_scenario(count=count, length=length)
    r_obj = formation_radii(sc)[1]
    radius = None if abs(curvature) < 1e-3 else math.copysign(r_obj / abs(curvature), curvature)
    twist = arc_twist(sc, radius, speed)
    a = allocate(twist, sc)
    check_allocation(sc, twist, a)


def segments_for(sc: Scenario, radii) -> tuple[Segment, ...]:
    pose = (0.0, 0.0, 0.0)
    out = []
    for radius in radii:
        twist = arc_twist(sc, radius)
        end = integrate_twist(pose, twist, 2.0)
        kind = "straight" if radius is None else ("left" if radius > 0 else "right")
        r = None if radius is None else math.hypot(twist[0], twist[1]) / abs(twist[2])
        out.append(Segment(kind, pose, end, math.hypot(twist[0], twist[1]) * 2.0, r, twist))
        pose = end
    return tuple(out)


def test_allocate_segments_keeps_the_layout_when_cheap_enough():
    sc = make_scenario()
    r_obj = formation_radii(sc)[1]
    segs = segments_for(sc, [None, r_obj, None, -r_obj])
    out = allocate_segments(segs, sc)
    assert len(out) == len(segs)
    layouts = {tuple(c.point for c in s.contacts) for s in out}
    assert len(layouts) == 1  # no repositioning needed
    for seg, done in zip(segs, out, strict=True):
        assert done.twist == seg.twist and done.start_pose == seg.start_pose
        assert done.wrench is not None
        np.testing.assert_allclose(
            np.asarray(contact_wrench(done.contacts)), np.asarray(done.wrench), atol=1e-6
        )
    # with no slack the turns take their own optimal layouts
    strict = dataclasses.replace(sc, allocation=AllocationParams(keep_tolerance=0.0))
    out = allocate_segments(segs, strict)
    assert len({tuple(c.point for c in s.contacts) for s in out}) > 1
    for done in out:
        free = allocate(done.twist, strict)
        assert contact_wrench(done.contacts) == pytest.approx(free.wrench, abs=1e-6)


def test_preferred_layout_ignored_when_infeasible():
    sc = make_scenario()
    bad = (
        Contact(0, (-0.05, -0.05), (1.0, 0.0), 0.0, 0.0),
        Contact(1, (-0.05, 0.05), (1.0, 0.0), 0.0, 0.0),  # overlapping bumpers
    )
    a = allocate((SPEED, 0.0, 0.0), sc, preferred=bad)
    assert abs(a.contacts[1].point[1] - a.contacts[0].point[1]) > 0.2
    ok = allocate((SPEED, 0.0, 0.0), sc).contacts
    moved = tuple(dataclasses.replace(c, point=(c.point[0], c.point[1] * 0.5)) for c in ok)
    a = allocate((SPEED, 0.0, 0.0), sc, preferred=moved)  # off-grid but feasible and optimal
    assert [c.point for c in a.contacts] == [c.point for c in moved]


def test_allocate_segments_names_the_failing_segment():
    sc = make_scenario()
    segs = segments_for(sc, [None, 1.0])
    with pytest.raises(AllocationError) as err:
        allocate_segments(segs, sc)
    assert err.value.binding == "car_radius"
    assert "segment 1 (left)" in str(err.value)


@pytest.mark.parametrize(
    ("face_a", "face_b"),
    [("rear", "left"), ("rear", "right"), ("front", "left"), ("front", "right")],
)
def test_cars_on_two_adjacent_faces_never_both_drive_forward(face_a, face_b):
    """The reason the enumeration keeps all cars on one face (module docstring)."""
    sc = Scenario("square", object=ObjectSpec(size=(1.0, 1.0, 0.1)))
    car = sc.robots.car
    faces = {f.name: f for f in object_faces(sc.object.size)}
    poses = []
    for name in (face_a, face_b):
        f = faces[name]
        c = Contact(0, f.middle, f.normal, 0.0, 0.0)
        poses.append(c.car_pose_in_object(car))
    # the ICR where both rear-axle lines cross
    (x1, y1, t1), (x2, y2, t2) = poses
    d1 = np.array([-math.sin(t1), math.cos(t1)])
    d2 = np.array([-math.sin(t2), math.cos(t2)])
    k = np.linalg.solve(np.stack([d1, -d2], axis=1), np.array([x2 - x1, y2 - y1]))
    icr = np.array([x1, y1]) + k[0] * d1
    for w in (1.0, -1.0):
        forward = []
        for ax, ay, th in poses:
            v = w * np.array([-(ay - icr[1]), ax - icr[0]])
            forward.append(v @ np.array([math.cos(th), math.sin(th)]) > 0)
        assert not all(forward)


def test_allocation_params_validation():
    with pytest.raises(ScenarioError, match="kinematic_tolerance"):
        AllocationParams(kinematic_tolerance=0.0)
    with pytest.raises(ScenarioError, match="keep_tolerance"):
        AllocationParams(keep_tolerance=-0.1)


def test_min_share_closed_form_matches_an_lp():
    """The closed-form ranking's core: smallest largest share of a distribution with a given mean."""
    rng = np.random.default_rng(3)
    for n in (2, 3, 4, 5):
        rows = np.sort(rng.uniform(-0.7, 0.7, size=(30, n)), axis=1)
        for s in rows:
            target = float(rng.uniform(s[0] - 0.05, s[-1] + 0.05))
            q, ok = _min_share(s[None, :], target)
            reachable = s[0] <= target <= s[-1]
            assert bool(ok[0]) == reachable
            if not reachable:
                continue
            # variables (p_1..p_n, t): min t, sum p = 1, p . s = target, 0 <= p <= t
            qp = proxqp.dense.QP(n + 1, 2, 2 * n)
            A = np.zeros((2, n + 1))
            A[0, :n], A[1, :n] = 1.0, s
            C = np.zeros((2 * n, n + 1))
            C[:n, :n] = np.eye(n)
            C[n:, :n], C[n:, n] = -np.eye(n), 1.0
            lo = np.zeros(2 * n)
            hi = np.full(2 * n, 1e20)
            g = np.zeros(n + 1)
            g[n] = 1.0
            qp.settings.eps_abs = 1e-10
            qp.init(1e-9 * np.eye(n + 1), g, A, np.array([1.0, target]), C, lo, hi)
            qp.solve()
            assert q[0] == pytest.approx(qp.results.x[n], abs=1e-6)
