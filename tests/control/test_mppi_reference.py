"""Timed references: segment references ride with the object, interpolation, circle, formation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carpush_common.config import CarModel
from carpush_common.control.reference import (
    SegmentReference,
    TimedReference,
    circle_reference,
    formation_offsets,
)
from carpush_common.errors import ControlError
from carpush_common.geometry import (
    compose,
    compose_many,
    integrate_twist,
    integrate_twist_many,
    inverse,
    inverse_many,
    relative,
    wrap_angle,
)
from carpush_common.planning.plan import Contact, Segment

CAR = CarModel()
SIZE_X = 0.1


def contacts(offsets: tuple[float, ...] = (0.2, -0.2)) -> tuple[Contact, ...]:
    return tuple(Contact(i, (-SIZE_X / 2, y), (1.0, 0.0), 2.0, 0.0) for i, y in enumerate(offsets))


def left_arc(start: tuple[float, float, float], radius: float, speed: float, duration: float):
    """A left arc of the formation's reference point (x_axle, 0) (docs/architecture.md)."""
    x_axle = -SIZE_X / 2 - CAR.bumper_front
    w = speed / radius
    twist = (speed, -w * x_axle, w)
    centre_speed = math.hypot(twist[0], twist[1])
    return Segment(
        "left",
        start,
        integrate_twist(start, twist, duration),
        centre_speed * duration,
        centre_speed / w,
        twist,
        None,
        contacts(),
    )


def test_vectorised_pose_helpers_match_geometry() -> None:
    rng = np.random.default_rng(3)
    a = rng.uniform(-3, 3, (20, 3))
    b = rng.uniform(-3, 3, (20, 3))
    got = compose_many(a, b)
    inv = inverse_many(a)
    for i in range(20):
        np.testing.assert_allclose(got[i], compose(a[i], b[i]), atol=1e-12)
        np.testing.assert_allclose(inv[i], inverse(a[i]), atol=1e-12)
    durations = np.linspace(0.0, 4.0, 9)
    for twist in ((0.3, 0.0, 0.0), (0.3, 0.1, 0.5), (0.2, -0.05, -0.3)):
        many = integrate_twist_many((1.0, -2.0, 0.4), twist, durations)
        for d, pose in zip(durations, many, strict=True):
            np.testing.assert_allclose(
                pose, integrate_twist((1.0, -2.0, 0.4), twist, d), atol=1e-12
            )


def test_segment_reference_rides_with_the_object() -> None:
    seg = left_arc((0.5, 0.2, 0.3), radius=1.5, speed=0.3, duration=6.0)
    for contact in seg.contacts:
        ref = SegmentReference(seg, contact, CAR, t0=2.0)
        times = np.array([2.0, 3.0, 5.5, 8.0])
        sample = ref.sample(times)
        for t, pose in zip(times, sample.poses, strict=True):
            obj = integrate_twist(seg.start_pose, seg.twist, t - 2.0)
            np.testing.assert_allclose(pose, contact.car_pose(obj, CAR), atol=1e-9)
        # Speed: the rear axle's distance to the rotation centre times the yaw rate.
        radius_car = 1.5 - contact.point[1]
        assert sample.speeds[1] == pytest.approx(0.3 / 1.5 * radius_car, rel=1e-9)
        assert sample.curvatures[1] == pytest.approx(1.0 / radius_car, rel=1e-9)
        # Finite differences of the poses agree with the speed.
        a, b = ref.sample(np.array([3.0, 3.001])).poses
        assert math.hypot(b[0] - a[0], b[1] - a[1]) / 0.001 == pytest.approx(
            sample.speeds[1], rel=1e-4
        )


def test_segment_reference_holds_the_end_pose_with_zero_speed() -> None:
    seg = left_arc((0.0, 0.0, 0.0), radius=1.5, speed=0.3, duration=4.0)
    ref = SegmentReference(seg, seg.contacts[0], CAR)
    assert ref.end_time == pytest.approx(seg.duration)
    late = ref.sample(np.array([ref.end_time, ref.end_time + 3.0]))
    np.testing.assert_allclose(late.poses[0], late.poses[1], atol=1e-12)
    np.testing.assert_allclose(
        late.poses[1], seg.contacts[0].car_pose(seg.end_pose, CAR), atol=1e-9
    )
    assert late.speeds[1] == 0.0 and late.curvatures[1] == 0.0
    early = ref.sample(np.array([-1.0]))
    np.testing.assert_allclose(early.poses[0], seg.contacts[0].car_pose(seg.start_pose, CAR))
    assert early.speeds[0] == 0.0


def test_straight_segment_reference_speed_and_heading() -> None:
    start = (1.0, 1.0, math.pi / 2)
    seg = Segment(
        "straight", start, (1.0, 3.0, math.pi / 2), 2.0, None, (0.25, 0.0, 0.0), None, contacts()
    )
    ref = SegmentReference(seg, seg.contacts[1], CAR)
    s = ref.sample(np.array([0.0, 4.0]))
    assert np.all(s.speeds == 0.25) and np.all(s.curvatures == 0.0)
    assert s.poses[1][1] - s.poses[0][1] == pytest.approx(1.0)
    assert s.poses[0][2] == pytest.approx(math.pi / 2)


def test_timed_reference_interpolates_across_the_heading_wrap() -> None:
    ref = TimedReference(
        np.array([0.0, 1.0]),
        np.array([[0.0, 0.0, math.pi - 0.1], [1.0, 0.0, -math.pi + 0.1]]),
        np.array([0.5, 0.5]),
    )
    mid = ref.sample(np.array([0.5]))
    assert abs(wrap_angle(mid.poses[0][2] - math.pi)) < 1e-9
    assert mid.poses[0][0] == pytest.approx(0.5)
    after = ref.sample(np.array([2.0]))
    assert after.speeds[0] == 0.0 and after.poses[0][0] == pytest.approx(1.0)


def test_single_sample_reference_holds_its_pose() -> None:
    ref = TimedReference(np.array([2.0]), np.array([[1.0, 2.0, 0.5]]), np.array([0.3]))
    s = ref.sample(np.array([0.0, 2.0, 5.0]))
    np.testing.assert_allclose(s.poses, np.tile([1.0, 2.0, 0.5], (3, 1)))
    np.testing.assert_array_equal(s.speeds, 0.0)


def test_circle_reference_is_on_the_circle_with_tangent_heading() -> None:
    ref = circle_reference((1.0, -1.0), 0.8, 0.4, 10.0, start_angle=0.3, left=False)
    s = ref.sample(np.linspace(0.0, 10.0, 37))
    r = np.hypot(s.poses[:, 0] - 1.0, s.poses[:, 1] + 1.0)
    np.testing.assert_allclose(r, 0.8, atol=1e-3)  # chords between samples every 0.01 s
    np.testing.assert_allclose(s.curvatures, -1.0 / 0.8)
    # Clockwise: the heading is the polar angle minus pi/2.
    polar = np.arctan2(s.poses[:, 1] + 1.0, s.poses[:, 0] - 1.0)
    err = (s.poses[:, 2] - (polar - math.pi / 2) + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(err, 0.0, atol=1e-2)


def test_estimated_curvature_of_a_sampled_circle() -> None:
    exact = circle_reference((0.0, 0.0), 1.2, 0.3, 5.0)
    ref = TimedReference(exact.times, exact.poses, exact.speeds)
    np.testing.assert_allclose(ref.sample(np.array([1.0, 2.5])).curvatures, 1.0 / 1.2, rtol=1e-3)


def test_estimated_curvature_of_a_reversing_car_has_the_steering_sign() -> None:
    # Backing along the left circle (heading kept, motion reversed): theta falls while the car
    # steers left, and the feedforward atan(L curvature) must still steer left.
    exact = circle_reference((0.0, 0.0), 1.2, 0.3, 5.0)
    rev = TimedReference(exact.times, exact.poses[::-1].copy(), -exact.speeds)
    k = rev.sample(np.array([1.0, 2.5])).curvatures
    np.testing.assert_allclose(k, 1.0 / 1.2, rtol=1e-3)


def test_formation_offsets_are_relative_poses() -> None:
    cs = contacts((0.25, -0.15, 0.0))
    off = formation_offsets(cs, CAR, 0)
    assert sorted(off) == [1, 2]
    p0 = cs[0].car_pose_in_object(CAR)
    p1 = cs[1].car_pose_in_object(CAR)
    np.testing.assert_allclose(off[1], relative(p1, p0), atol=1e-12)
    np.testing.assert_allclose(off[1], (0.0, 0.4, 0.0), atol=1e-12)
    with pytest.raises(ControlError, match="no contact for robot 7"):
        formation_offsets(cs, CAR, 7)


@pytest.mark.parametrize(
    ("times", "poses", "speeds", "match"),
    [
        ([], np.zeros((0, 3)), [], "1 or more"),
        ([0.0, 1.0], [[0, 0, 0]], [0.0, 0.0], "poses must be"),
        ([0.0, 0.0], [[0, 0, 0], [1, 0, 0]], [0.0, 0.0], "strictly increasing"),
        ([0.0, 1.0], [[0, 0, 0], [np.nan, 0, 0]], [0.0, 0.0], "finite"),
    ],
)
def test_timed_reference_rejects_malformed_input(times, poses, speeds, match) -> None:
    with pytest.raises(ControlError, match=match):
        TimedReference(np.array(times), np.array(poses, dtype=float), np.array(speeds))


@pytest.mark.parametrize(
    ("radius", "duration"), [(0.0, 1.0), (math.nan, 1.0), (1.0, math.inf), (1.0, -2.0)]
)
def test_circle_reference_rejects_bad_sizes(radius: float, duration: float) -> None:
    with pytest.raises(ControlError, match="finite and > 0"):
        circle_reference((0.0, 0.0), radius, 0.3, duration)
