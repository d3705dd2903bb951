"""The MPPI controller in closed loop against the exact kinematic car (with its rate limits)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
import torch

from carpush_common.config import CarModel
from carpush_common.control import (
    CarController,
    SegmentReference,
    circle_reference,
    formation_offsets,
)
from carpush_common.control.params import MppiParams
from carpush_common.errors import ControlError
from carpush_common.geometry import compose, integrate_twist, relative
from carpush_common.planning.plan import Contact, Segment

torch.set_num_threads(1)
CAR = CarModel()
SIZE_X = 0.1


class KinematicCar:
    """The exact rear-axle bicycle with the car's acceleration and steering-rate limits, integrated
    in substeps; written independently of the controller's torch model."""

    def __init__(self, pose: Sequence[float]) -> None:
        self.pose = tuple(float(v) for v in pose)
        self.actual = np.zeros(2)

    def drive(self, command: Sequence[float], duration: float, substeps: int = 10) -> None:
        h = duration / substeps
        u = np.clip(command, [-CAR.max_speed, -CAR.max_steer], [CAR.max_speed, CAR.max_steer])
        limit = np.array([CAR.max_accel, CAR.max_steer_rate]) * h
        for _ in range(substeps):
            self.actual = self.actual + np.clip(u - self.actual, -limit, limit)
            v, phi = self.actual
            self.pose = integrate_twist(self.pose, (v, 0.0, v * math.tan(phi) / CAR.wheelbase), h)


def push_segment(kind: str, length: float, radius: float = 1.5, speed: float = 0.3) -> Segment:
    """A formation segment built by hand: contacts at y = +/-0.2 on the rear face; for arcs the
    reference point (x_axle, 0) turns at ``radius`` (docs/architecture.md)."""
    x_axle = -SIZE_X / 2 - CAR.bumper_front
    if kind == "straight":
        twist = (speed, 0.0, 0.0)
    else:
        w = speed / radius * (1.0 if kind == "left" else -1.0)
        twist = (speed, -w * x_axle, w)
    duration = length / math.hypot(twist[0], twist[1])
    start = (0.0, 0.0, 0.3)
    contacts = tuple(
        Contact(i, (-SIZE_X / 2, y), (1.0, 0.0), 2.0, 0.0) for i, y in enumerate((0.2, -0.2))
    )
    return Segment(
        kind,
        start,
        integrate_twist(start, twist, duration),
        length,
        None,
        twist,
        None,
        contacts,
    )


def track_circle(params: MppiParams, seconds: float, offset=(0.0, 0.0, 0.0), seed: int = 0):
    ref = circle_reference((0.0, 0.0), 1.0, 0.3, 60.0)
    ctl = CarController(CAR, params, seed=seed)
    ctl.set_reference(ref, None)
    car = KinematicCar(compose(ref.sample(np.array([0.0])).poses[0], offset))
    errors, commands = [], []
    for k in range(round(seconds / params.dt)):
        t = k * params.dt
        u = ctl.command(car.pose, t)
        commands.append(u)
        car.drive(u, params.dt)
        r = ref.sample(np.array([t + params.dt])).poses[0]
        errors.append(math.hypot(car.pose[0] - r[0], car.pose[1] - r[1]))
    return np.array(errors), np.array(commands)


@pytest.mark.e2e  # seconds of closed-loop work on 2 cores (docs/testing.md)
def test_tracks_a_circle_within_a_few_centimetres() -> None:
    errors, commands = track_circle(MppiParams(), 12.0)
    settled = errors[40:]
    assert settled.max() < 0.03, f"max tracking error {settled.max():.3f} m"
    assert settled.mean() < 0.01
    # Steady steering is not biased towards zero: it matches the circle's atan(L / R).
    assert np.mean(commands[40:, 1]) == pytest.approx(math.atan(CAR.wheelbase / 1.0), abs=0.02)
    assert np.mean(commands[40:, 0]) == pytest.approx(0.3, abs=0.03)
    # Smooth commands: the steering changes by well under the servo's per-step reach.
    assert np.std(np.diff(commands[40:, 1])) < 0.05


@pytest.mark.e2e  # seconds of closed-loop work on 2 cores (docs/testing.md)
def test_recovers_from_an_initial_offset() -> None:
    errors, _ = track_circle(MppiParams(), 10.0, offset=(-0.1, 0.15, 0.2))
    assert errors[0] > 0.1
    # One overshoot (about 4 cm at 4-5 s, near the steering limit), then settled.
    assert errors[-20:].max() < 0.01, f"error after recovery {errors[-20:].max():.3f} m"


def test_same_seed_same_commands() -> None:
    _, a = track_circle(MppiParams(num_samples=256), 1.0, seed=4)
    _, b = track_circle(MppiParams(num_samples=256), 1.0, seed=4)
    _, c = track_circle(MppiParams(num_samples=256), 1.0, seed=5)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.e2e  # seconds of closed-loop work on 2 cores (docs/testing.md)
@pytest.mark.parametrize("kind", ["straight", "left"])
def test_two_cars_restore_their_formation(kind: str) -> None:
    seg = push_segment(kind, 2.0)
    refs = [SegmentReference(seg, c, CAR) for c in seg.contacts]
    params = MppiParams()
    ctls = [CarController(CAR, params, seed=i) for i in range(2)]
    for i, ctl in enumerate(ctls):
        ctl.set_reference(refs[i], formation_offsets(seg.contacts, CAR, i))
    start = [r.sample(np.array([0.0])).poses[0] for r in refs]
    cars = [KinematicCar(start[0]), KinematicCar(compose(start[1], (-0.06, 0.0, 0.0)))]
    wanted = relative(*(c.car_pose_in_object(CAR) for c in seg.contacts))
    spread = []
    for k in range(round(seg.duration / params.dt)):
        t = k * params.dt
        poses = [c.pose for c in cars]
        cmds = [ctl.command(poses[i], t, {1 - i: poses[1 - i]}) for i, ctl in enumerate(ctls)]
        for car, u in zip(cars, cmds, strict=True):
            car.drive(u, params.dt)
        rel = relative(cars[0].pose, cars[1].pose)
        spread.append(math.hypot(rel[0] - wanted[0], rel[1] - wanted[1]))
    assert spread[0] > 0.05
    assert max(spread[30:]) < 0.01, f"formation error {max(spread[30:]):.3f} m"
    for car, ref in zip(cars, refs, strict=True):
        end = ref.sample(np.array([seg.duration])).poses[0]
        assert math.hypot(car.pose[0] - end[0], car.pose[1] - end[1]) < 0.03


def test_formation_term_follows_the_other_car() -> None:
    """With the reference weights off, a car keeps its pose relative to its partner: a partner
    running 1 s late makes it run 1 s late too, 0.3 m behind its own reference."""
    seg = push_segment("straight", 2.0)
    ref = SegmentReference(seg, seg.contacts[0], CAR)
    partner_ref = SegmentReference(seg, seg.contacts[1], CAR)
    params = MppiParams(weight_position=0.0, weight_heading=0.0)
    ctl = CarController(CAR, params)
    ctl.set_reference(ref, formation_offsets(seg.contacts, CAR, 0))
    car = KinematicCar(ref.sample(np.array([0.0])).poses[0])
    steps = 80
    for k in range(steps):
        t = k * params.dt
        partner = partner_ref.sample(np.array([t - 1.0])).poses[0]
        car.drive(ctl.command(car.pose, t, {1: partner}), params.dt)
    t_end = steps * params.dt
    late = ref.sample(np.array([t_end - 1.0])).poses[0]
    now = ref.sample(np.array([t_end])).poses[0]
    assert math.hypot(car.pose[0] - late[0], car.pose[1] - late[1]) < 0.03
    assert math.hypot(car.pose[0] - now[0], car.pose[1] - now[1]) > 0.25


def test_timing_follows_the_callers_clock() -> None:
    """Calls every 2 dt shift the nominal sequence by two steps; the reference is sampled at t."""
    ref = circle_reference((0.0, 0.0), 1.0, 0.3, 60.0)
    params = MppiParams(num_samples=256)
    ctl = CarController(CAR, params)
    ctl.set_reference(ref)
    car = KinematicCar(ref.sample(np.array([0.0])).poses[0])
    for k in range(60):
        t = 2 * k * params.dt
        car.drive(ctl.command(car.pose, t), 2 * params.dt)
    r = ref.sample(np.array([120 * params.dt])).poses[0]
    assert math.hypot(car.pose[0] - r[0], car.pose[1] - r[1]) < 0.05
    assert ctl.nominal_controls().shape == (params.horizon, 2)
    assert ctl.predicted_trajectory().shape == (params.horizon, 5)


def test_rejects_bad_calls() -> None:
    ctl = CarController(CAR, MppiParams(num_samples=64))
    with pytest.raises(ControlError, match="before set_reference"):
        ctl.command((0.0, 0.0, 0.0), 0.0)
    ctl.set_reference(circle_reference((0.0, 0.0), 1.0, 0.3, 5.0))
    with pytest.raises(ControlError, match="3 or 5 finite"):
        ctl.command((0.0, math.nan, 0.0), 0.0)
    with pytest.raises(ControlError, match="3 or 5 finite"):
        ctl.command((0.0, 0.0), 0.0)
    ctl.command((1.0, 0.0, math.pi / 2), 1.0)
    with pytest.raises(ControlError, match="backwards"):
        ctl.command((1.0, 0.0, math.pi / 2), 0.5)
    with pytest.raises(ControlError, match=r"formation\[1\]"):
        ctl.set_reference(circle_reference((0.0, 0.0), 1.0, 0.3, 5.0), {1: (0.0, math.inf, 0.0)})


def test_a_non_finite_partner_pose_is_skipped_like_a_missing_one() -> None:
    seg = push_segment("straight", 2.0)
    ref = SegmentReference(seg, seg.contacts[0], CAR)
    params = MppiParams(num_samples=64)
    pose = ref.sample(np.array([0.0])).poses[0]
    out = []
    for others in ({1: (math.nan, 0.0, 0.0)}, {}):
        ctl = CarController(CAR, params, seed=3)
        ctl.set_reference(ref, formation_offsets(seg.contacts, CAR, 0))
        out.append(ctl.command(pose, 0.0, others))
    assert all(math.isfinite(v) for v in out[0])
    assert out[0] == out[1]
