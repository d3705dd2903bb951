"""The stand-in MuSHR car's core (carpush_common/onboard/standin.py) and the dry run's verdicts
(carpush_common/fleet/preflight.py), without ROS: mux priorities and timeouts, the VESC's speed limits,
the car's arc motion, the pushed box, and which observations pass or fail a car."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpush_common.config import CarModel
from carpush_common.errors import CarpushError
from carpush_common.fleet.preflight import PreflightObservation, passed, preflight_checks, report
from carpush_common.kinematics import advance
from carpush_common.onboard.standin import AckermannMux, KinematicCar, StickyObject


def test_mux_passes_the_highest_live_input_and_times_each_out_after_0_2_s() -> None:
    mux = AckermannMux()
    assert mux.select(0.0).source == "none"
    mux.command("default", 0.0, 0.0, 0.0)
    mux.command("navigation", 0.5, 0.1, 0.0)
    assert mux.select(0.1) == mux.select(0.1) and mux.select(0.1).source == "navigation"
    mux.command("teleop", 0.2, -0.2, 0.05)
    assert (mux.select(0.1).speed, mux.select(0.1).source) == (0.2, "teleop")
    mux.command("safety", 0.0, 0.0, 0.1)
    assert mux.select(0.15).source == "safety"
    # safety (last at 0.1) lives until 0.3, then teleop (0.05) is gone too: navigation (0.0) also
    assert mux.select(0.3).source == "safety"
    out = mux.select(0.301)
    assert out.source == "none" and out.speed == 0.0 and out.steer == 0.0  # steering held
    mux.command("navigation", 0.4, 0.3, 1.0)
    mux.command("navigation", math.nan, 0.0, 1.05)  # dropped
    assert mux.select(1.1).speed == 0.4
    assert mux.select(1.3).steer == 0.3  # timed out: zero speed, the last steering held
    with pytest.raises(CarpushError):
        mux.command("joystick", 0.0, 0.0, 0.0)


@given(st.floats(-2.0, 2.0))
def test_vesc_limits_and_minimum_speed(speed: float) -> None:
    car = KinematicCar(CarModel(), vesc_min_speed=0.26)
    v = car.drive_target(speed)
    assert abs(v) <= 0.93
    if speed == 0.0:
        assert v == 0.0
    else:
        assert abs(v) >= 0.26 and math.copysign(1.0, v) == math.copysign(1.0, speed)
    older = KinematicCar(CarModel())  # the older driver: no minimum
    assert older.drive_target(0.05) == 0.05


def test_car_accelerates_within_its_limit_and_drives_the_arc() -> None:
    model = CarModel()
    car = KinematicCar(model, (1.0, 2.0, 0.5))
    car.step(0.9, 0.0, 0.1)
    assert car.speed == pytest.approx(model.max_accel * 0.1)
    for _ in range(100):
        car.step(0.5, 0.2, 0.01)
    assert car.speed == pytest.approx(0.5) and car.steer == pytest.approx(0.2)
    before = car.pose
    car.step(0.5, 0.2, 0.01)
    expect = advance(before, math.tan(0.2) / model.wheelbase, 0.5 * 0.01)
    assert car.pose == pytest.approx(expect)
    car.step(0.5, 1.0, 1.0)
    assert car.steer == pytest.approx(model.max_steer)  # the servo's clamp
    bx, by, th = car.base_link(-0.158)
    assert math.hypot(bx - car.pose[0], by - car.pose[1]) == pytest.approx(0.158)
    assert (bx - car.pose[0]) * math.cos(th) + (by - car.pose[1]) * math.sin(th) > 0  # ahead


def test_box_moves_only_with_a_car_pushing_it_and_keeps_its_grip() -> None:
    model = CarModel()
    box = StickyObject((0.1, 0.8), (0.0, 0.0, 0.0))
    # rear axle 2 cm short of the face at x = -0.05: not touching, the box stays
    car = (-0.05 - model.bumper_front - 0.02, 0.2, 0.0)
    assert box.update([(0, car, 0.3)], model.bumper_front) == (0.0, 0.0, 0.0)
    touching = (car[0] + 0.015, car[1], car[2])
    assert box.touches(touching, model.bumper_front)
    box.update([(0, touching, 0.3)], model.bumper_front)
    assert box.pushers == (0,)
    pushed = (touching[0] + 0.5, touching[1], 0.0)
    x, y, th = box.update([(0, pushed, 0.3)], model.bumper_front)
    assert (x, y, th) == pytest.approx((0.5, 0.0, 0.0))
    # stopping lets go; backing away leaves the box where it is
    box.update([(0, pushed, 0.0)], model.bumper_front)
    assert not box.pushers
    assert box.update([(0, (0.0, 0.2, 0.0), -0.3)], model.bumper_front) == pytest.approx(
        (0.5, 0.0, 0.0)
    )


def test_two_pushers_carry_the_box_by_the_mean_of_their_grips() -> None:
    model = CarModel()
    box = StickyObject((0.1, 0.8), (0.0, 0.0, 0.0))
    x0 = -0.05 - model.bumper_front
    cars = [(0, (x0, -0.29, 0.0), 0.3), (1, (x0, 0.29, 0.0), 0.3)]
    box.update(cars, model.bumper_front)
    assert box.pushers == (0, 1)
    # car 1 runs 2 cm ahead of car 0: the box takes the mean of the two poses they imply
    x, y, th = box.update(
        [(0, (x0 + 0.10, -0.29, 0.0), 0.3), (1, (x0 + 0.12, 0.29, 0.0), 0.3)], model.bumper_front
    )
    assert x == pytest.approx(0.11) and y == pytest.approx(0.0) and th == 0.0


OK = PreflightObservation(
    window=2.0,
    ros=None,
    pose_rate=100.0,
    pose_age=0.01,
    poses_rejected=0,
    odom_rate=50.0,
    speed=0.0,
    navigation_subscribers=("/standin_car",),
    safety_subscribers=("/standin_car",),
    navigation_publishers=(),
    mux_zeros=True,
    router=None,
    clock_rate=20.0,
    driver_token_taken=False,
    coordinator_alive=False,
)


def test_preflight_passes_a_fit_car_and_warns_without_a_coordinator() -> None:
    checks = preflight_checks(OK)
    assert passed(checks)
    warn = [c for c in checks if not c.ok]
    assert [c.name for c in warn] == ["coordinator"] and not warn[0].required
    assert report(checks).endswith("dry run passed: the car may move")
    # no odometry and no mux output topic to watch: still fit, with a warning
    assert passed(preflight_checks(dataclasses.replace(OK, odom_rate=0.0, mux_zeros=None)))


@pytest.mark.parametrize(
    ("change", "failing"),
    [
        ({"ros": "no ROS master at http://car:11311"}, "ROS"),
        ({"pose_age": None, "pose_rate": 0.0}, "pose"),
        ({"pose_age": 0.8}, "pose"),
        ({"pose_rate": 5.0}, "pose"),
        ({"poses_rejected": 3}, "pose"),
        ({"navigation_subscribers": ()}, "mux navigation input"),
        ({"safety_subscribers": ()}, "mux safety input"),
        ({"navigation_publishers": ("/other_driver",)}, "navigation free"),
        ({"speed": 0.2}, "car at rest"),
        ({"speed": None}, "car at rest"),
        ({"mux_zeros": False}, "mux passes safety zeros"),
        ({"router": "cannot open a zenoh session"}, "router"),
        ({"clock_rate": 0.0}, "fleet clock"),
        ({"driver_token_taken": True}, "car id free"),
        (
            {"teleop_rate": 20.0, "teleop_age": 0.04, "teleop_publishers": ("/car/teleop/joy",)},
            "joystick",
        ),
    ],
)
def test_preflight_fails_what_is_missing(change: dict[str, object], failing: str) -> None:
    checks = preflight_checks(dataclasses.replace(OK, **change))  # type: ignore[arg-type]
    assert not passed(checks)
    assert [c.name for c in checks if not c.ok and c.required] == [failing]
    assert "FAIL  " + failing in report(checks) and report(checks).endswith("dry run FAILED")


def test_preflight_says_when_the_joystick_blocks_navigation() -> None:
    blocked = dataclasses.replace(
        OK, teleop_rate=20.0, teleop_age=0.05, teleop_publishers=("/car0/teleop/joy_teleop",)
    )
    line = next(c for c in preflight_checks(blocked) if c.name == "joystick")
    assert not line.ok and line.required
    assert (
        "/car0/teleop/joy_teleop sends 20 Hz" in line.detail and "blocks navigation" in line.detail
    )
    # RB held for the last second: joy_teleop went quiet, the mux's 0.2 s timeout passed
    held = dataclasses.replace(blocked, teleop_rate=10.0, teleop_age=1.0)
    assert passed(preflight_checks(held))
    assert passed(preflight_checks(dataclasses.replace(blocked, teleop_age=None, teleop_rate=0.0)))
