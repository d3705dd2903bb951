"""Mechanics against the reference values in ../shared/reference/mechanics.md, plus properties."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carpush_common.config import CarModel, ObjectSpec, PlannerParams, RobotsSpec, Scenario
from carpush_common.geometry import integrate_twist
from carpush_common.planning.mechanics import (
    LimitSurface,
    arc_length,
    arc_radius,
    formation_radii,
    icr_of_twist,
    is_stable_icr,
    line_contact_on_face,
    max_lateral_offset,
    object_faces,
    r_min_car,
    r_min_object,
    stable_icrs_on_line,
    stable_turn_radii,
    support_mean_distance,
    to_contact_frame,
    twist_for_arc,
    twist_of_rotation,
)

BAR = (0.1, 0.8, 0.1)


def rear(size=BAR):
    return object_faces(size)[0]


@pytest.mark.parametrize(
    ("a", "b", "c"),
    [(0.8, 0.1, 0.203757), (1.0, 1.0, 0.382598), (2.0, 2.0, 0.765196), (0.1, 0.1, 0.038260)],
)
def test_support_mean_distance_reference(a, b, c):
    assert support_mean_distance(a, b) == pytest.approx(c, abs=1e-6)
    assert support_mean_distance(b, a) == pytest.approx(c, abs=1e-6)


def test_support_mean_distance_matches_monte_carlo():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, size=(200_000, 2)) * np.array([0.8, 0.1])
    assert support_mean_distance(0.8, 0.1) == pytest.approx(
        np.linalg.norm(pts, axis=1).mean(), rel=3e-3
    )
    # below the half-diagonal, as the reference notes
    assert support_mean_distance(0.8, 0.1) < 0.5 * math.hypot(0.8, 0.1)


def test_support_mean_distance_rejects_bad_sides():
    with pytest.raises(ValueError, match="positive"):
        support_mean_distance(0.0, 1.0)


def ref_surface() -> LimitSurface:
    return LimitSurface.from_object(ObjectSpec(size=BAR, mass=1.0, mu_ground=0.5), gravity=9.81)


def test_limit_surface_from_object_reference():
    ls = ref_surface()
    assert ls.f_max == pytest.approx(4.905, abs=1e-9)
    assert ls.m_max == pytest.approx(0.99943, abs=1e-5)


@pytest.mark.parametrize(
    ("twist", "wrench"),
    [
        ((0.2, 0.0, 0.0), (4.905, 0.0, 0.0)),
        ((0.0, 0.0, 1.0), (0.0, 0.0, 0.99943)),
        ((0.2, 0.0, 0.2), (4.806244, 0.0, 0.199541)),
        ((0.2, 0.082, 0.2), (4.459797, 1.828517, 0.185158)),
    ],
)
def test_wrench_from_twist_reference(twist, wrench):
    ls = ref_surface()
    w = ls.wrench_from_twist(twist)
    np.testing.assert_allclose(w, wrench, atol=2e-6)
    assert ls.value(w) == pytest.approx(1.0, abs=1e-12)
    t = np.asarray(twist) / np.linalg.norm(twist)
    np.testing.assert_allclose(ls.twist_direction(w), t, atol=1e-12)


def test_limit_surface_rejects_zero_and_bad_input():
    ls = ref_surface()
    with pytest.raises(ValueError, match="zero twist"):
        ls.wrench_from_twist((0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="3 finite"):
        ls.wrench_from_twist((0.0, math.nan, 1.0))
    with pytest.raises(ValueError, match="zero wrench"):
        ls.twist_direction((0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="m_max"):
        LimitSurface(1.0, 0.0)


finite = st.floats(-5.0, 5.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    vx=finite,
    vy=finite,
    w=finite,
    mass=st.floats(0.1, 50.0),
    mu=st.floats(0.05, 2.0),
    sx=st.floats(0.05, 3.0),
    sy=st.floats(0.05, 3.0),
)
def test_random_twists_map_to_surface_and_back(vx, vy, w, mass, mu, sx, sy):
    t = np.array([vx, vy, w])
    if np.linalg.norm(t) < 1e-6:
        return
    ls = LimitSurface.from_object(ObjectSpec(size=(sx, sy, 0.1), mass=mass, mu_ground=mu))
    wrench = ls.wrench_from_twist(t)
    assert ls.value(wrench) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(ls.twist_direction(wrench), t / np.linalg.norm(t), atol=1e-9)
    # the gradient is a positive multiple of the twist (eq. 5, lambda > 0)
    assert float(ls.gradient(wrench) @ t) > 0.0


def test_icr_example_and_arc():
    twist = (0.2, 0.0, 0.2)
    assert icr_of_twist(twist) == pytest.approx((0.0, 1.0))
    assert arc_radius(twist) == pytest.approx(1.0)
    end = integrate_twist((0.0, 0.0, 0.0), twist, (math.pi / 2) / 0.2)
    assert end == pytest.approx((1.0, 1.0, math.pi / 2))
    assert icr_of_twist((0.3, 0.1, 0.0)) is None
    assert arc_radius((0.3, 0.1, 0.0)) is None


@settings(max_examples=100, deadline=None)
@given(
    px=st.floats(-3, 3), py=st.floats(-3, 3), w=st.floats(0.05, 2.0), sign=st.sampled_from([-1, 1])
)
def test_twist_of_rotation_inverts_icr(px, py, w, sign):
    twist = twist_of_rotation((px, py), sign * w)
    assert icr_of_twist(twist) == pytest.approx((px, py), abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(
    vx=st.floats(0.05, 1.0),
    vy=st.floats(-0.5, 0.5),
    w=st.floats(-1.0, 1.0),
    duration=st.floats(0.1, 2.0),
    speed=st.floats(0.1, 1.0),
)
def test_arc_round_trip(vx, vy, w, duration, speed):
    if abs(w * duration) > 3.0:
        return
    start = (0.3, -0.2, 0.4)
    end = integrate_twist(start, (vx, vy, w), duration)
    assert arc_length(start, end) == pytest.approx(math.hypot(vx, vy) * duration, rel=1e-7)
    twist = twist_for_arc(start, end, speed)
    assert math.hypot(twist[0], twist[1]) == pytest.approx(speed, rel=1e-9)
    d = arc_length(start, end) / speed
    assert integrate_twist(start, twist, d) == pytest.approx(end, abs=1e-7)
    # the same direction as the original twist
    np.testing.assert_allclose(
        np.array(twist) / speed, np.array((vx, vy, w)) / math.hypot(vx, vy), atol=1e-6
    )


def test_twist_for_arc_rejects_rotation_in_place():
    with pytest.raises(ValueError, match="rotation in place"):
        twist_for_arc((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.3)
    with pytest.raises(ValueError, match="speed"):
        twist_for_arc((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.0)


def test_faces_and_contact_frame():
    faces = object_faces(BAR)
    assert [f.name for f in faces] == ["rear", "left", "front", "right"]
    f = faces[0]
    assert f.middle == (-0.05, 0.0) and f.normal == (1.0, 0.0) and f.tangent == (0.0, 1.0)
    assert f.length == pytest.approx(0.8)
    assert faces[1].length == pytest.approx(0.1)
    # the object's centre seen from the middle of the rear face: 0.05 m ahead
    p = to_contact_frame(f, 0.0, np.zeros((1, 2)))[0]
    np.testing.assert_allclose(p, (0.05, 0.0))
    # a point on the left face seen from a contact at +0.2 on the right face
    right = faces[3]
    assert right.tangent == (-1.0, 0.0)
    q = to_contact_frame(right, 0.2, np.array([[-0.2, -0.4]]))[0]
    np.testing.assert_allclose(q, (0.0, 0.0), atol=1e-12)


@pytest.mark.parametrize(("mu", "expected"), [(0.3, 1.9333), (0.5, 1.32), (0.8, 0.975)])
def test_r_min_full_edge_reference(mu, expected):
    c = line_contact_on_face(BAR, rear(), 0.0, 0.8, mu)
    left, right = stable_turn_radii(c, 0.36)
    assert left == pytest.approx(expected, abs=1e-4)
    assert right == pytest.approx(expected, abs=1e-4)
    # closed form when (F) binds: w/2 + (d_ax + D)/mu_c
    assert left == pytest.approx(0.4 + (0.36 + 0.1) / mu, abs=1e-9)


def test_r_min_icr_line_on_contact_line_and_block():
    c = line_contact_on_face(BAR, rear(), 0.0, 0.8, 0.5)
    assert stable_turn_radii(c, 0.0)[0] == pytest.approx(0.60, abs=1e-9)
    block = (0.1, 0.1, 0.1)
    c = line_contact_on_face(block, rear(block), 0.0, 0.1, 0.5)
    assert stable_turn_radii(c, 0.36)[0] == pytest.approx(0.97, abs=1e-9)


def test_stable_set_agrees_with_pointwise_conditions():
    rng = np.random.default_rng(1)
    for position in (-0.15, -0.05, 0.0, 0.08):
        c = line_contact_on_face(BAR, rear(), position, 0.22, 0.5)
        s = stable_icrs_on_line(c, -0.378)
        for y in rng.uniform(-20.0, 20.0, 400):
            if abs(y) < 1e-6:
                continue
            side = s.left if y > 0 else s.right
            inside = side is not None and side[0] - 1e-9 <= abs(y) <= side[1] + 1e-9
            near_edge = (
                side is not None and min(abs(abs(y) - side[0]), abs(abs(y) - side[1])) < 1e-6
            )
            if not near_edge:
                assert is_stable_icr((-0.378, y), c) == inside, (position, y, side)


def test_stability_conditions_individually():
    c = line_contact_on_face(BAR, rear(), 0.0, 0.8, 0.5)
    # straight-ish push far away: stable both ways
    assert is_stable_icr((-0.36, 50.0), c) and is_stable_icr((-0.36, -50.0), c)
    # (F) violated just inside the closed-form radius
    assert not is_stable_icr((-0.36, 1.31), c)
    assert is_stable_icr((-0.36, 1.33), c)
    # rotation about a point on the push line is never stable
    assert not is_stable_icr((-0.36, 0.0), c)
    # a short bumper far off the middle: the object would pivot about the contact end (W1/W2)
    off = line_contact_on_face(BAR, rear(), -0.29, 0.22, 0.5)
    assert stable_icrs_on_line(off, -0.378).left is None
    assert stable_icrs_on_line(off, -0.378).right is None
    assert r_min_car(BAR, rear(), -0.29, 0.22, 0.5, 0.378) == math.inf


def test_lone_car_sides_mirror():
    left_off = line_contact_on_face(BAR, rear(), -0.09, 0.22, 0.5)
    right_off = line_contact_on_face(BAR, rear(), 0.09, 0.22, 0.5)
    a = stable_turn_radii(left_off, 0.378)
    b = stable_turn_radii(right_off, 0.378)
    assert a[0] == pytest.approx(b[1]) and a[1] == pytest.approx(b[0])
    assert a[0] != pytest.approx(a[1])


@pytest.mark.parametrize(("steer", "radius"), [(0.185, 1.5496), (0.18, 1.5937), (0.314, 0.8930)])
def test_steering_limit_radii(steer, radius):
    car = CarModel(max_steer=steer)
    assert car.min_turning_radius == pytest.approx(radius, abs=1e-4)
    # r_min_car never goes below the steering limit
    r = r_min_car(BAR, rear(), 0.0, 0.8, 5.0, 0.0, car.min_turning_radius)
    assert r == pytest.approx(radius, abs=1e-4)


def test_r_min_car_is_the_worse_side():
    args = (BAR, rear(), -0.09, 0.22, 0.5, 0.378)
    left, right = stable_turn_radii(line_contact_on_face(*args[:4], 0.5), 0.378)
    assert r_min_car(*args) == pytest.approx(max(left, right))


def test_r_min_object_reference():
    assert r_min_object(1.55, [0.25, -0.25]) == pytest.approx(1.80)
    assert r_min_object(1.55, [-0.3, 0.1, 0.2]) == pytest.approx(1.85)
    with pytest.raises(ValueError):
        r_min_object(1.55, [])


def test_formation_radii_default():
    sc = Scenario("default", planner=PlannerParams(stability="per_car"))
    r_car, r_obj = formation_radii(sc)
    car = sc.robots.car
    contact = line_contact_on_face(sc.object.size, rear(sc.object.size), 0.0, car.bumper_width, 0.5)
    left, right = stable_turn_radii(contact, car.bumper_front)
    assert r_car == pytest.approx(max(left, right, car.min_turning_radius))
    assert r_car > car.min_turning_radius  # stability, not steering, binds at the defaults
    assert max_lateral_offset(0.8, 0.22) == pytest.approx(0.29)
    assert r_obj == pytest.approx(r_car + 0.29)
    # higher contact friction never makes the formation turn wider
    sc2 = dataclasses.replace(sc, robots=RobotsSpec(mu_contact=0.9))
    assert formation_radii(sc2)[0] <= r_car + 1e-12


def test_formation_radii_steering_bound_and_error():
    sc = Scenario("slow-steer", robots=RobotsSpec(car=CarModel(max_steer=0.08)))
    r_car, _ = formation_radii(sc)
    assert r_car == pytest.approx(0.29 / math.tan(0.08))
    sc = Scenario("tiny", object=ObjectSpec(size=(0.1, 0.05, 0.1)))
    r_car, r_obj = formation_radii(sc)  # bumper wider than the face: contact = whole face
    assert r_obj == pytest.approx(r_car)
    # a deep object: (W2) binds far out, the radius is large but finite
    sc = Scenario("deep", object=ObjectSpec(size=(3.0, 0.3, 0.1)))
    r_car, _ = formation_radii(sc)
    assert 10.0 < r_car < math.inf
