"""Physics checks of the MuJoCo world against the models the planner and controllers assume.

Each test measures a quantity in the simulator and compares it with the analytic value:
limit-surface resistance (f_max, m_max), quasistatic stopping, the bicycle model's turning radius,
and a stable push of the rigid formation around a full circle.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from carpush_common.config import ObjectSpec, RobotsSpec, Scenario
from carpush_common.geometry import relative, wrap_angle
from carpush_common.planning.mechanics import LimitSurface, formation_radii, support_mean_distance
from carpush_common.sim import Simulator, car_poses_for_contacts, rear_face_contacts
from carpush_common.sim.params import SimParams

_FAR_CAR = [[-0.9, -1.9, 0.0]]  # a lone car parked out of the way


def _lone_object(obj: ObjectSpec) -> Simulator:
    sc = Scenario(name="physics", object=obj, robots=RobotsSpec(count=1))
    return Simulator(sc, SimParams(control_period=0.005))


def _resistance(sim: Simulator, axis: int, load: float) -> float:
    """Hold ``load`` (N or N m) on one object axis (0: x, 1: y, 2: yaw) while it slides and return
    the friction it meets: load - inertia * acceleration, fitted over the last 0.4 s of 0.6 s."""
    obj = sim.scenario.object
    inertia = obj.mass if axis < 2 else obj.mass * (obj.size[0] ** 2 + obj.size[1] ** 2) / 12
    sim.reset(0, _FAR_CAR)
    wrench = [0.0, 0.0, 0.0]
    wrench[axis] = load
    sim.set_object_wrench(wrench)
    t, v = [], []
    for _ in range(120):
        sim.step([[0.0, 0.0]])
        t.append(sim.time)
        v.append(sim.object_twist()[axis])
    accel = np.polyfit(t[40:], v[40:], 1)[0]
    return load - inertia * accel


@pytest.mark.parametrize(
    "obj",
    [
        ObjectSpec(size=(0.1, 0.8, 0.1), mass=1.5, mu_ground=0.4),
        ObjectSpec(size=(0.5, 0.5, 0.2), mass=3.0, mu_ground=0.3),
    ],
    ids=["bar-0.1x0.8", "square-0.5"],
)
def test_support_resists_translation_and_rotation_like_the_limit_surface(obj: ObjectSpec) -> None:
    """f_max = mu_s M g and m_max = mu_s M g c (uniform pressure, c of the rectangle), 15 %."""
    ls = LimitSurface.from_object(obj)
    c = support_mean_distance(obj.size[0], obj.size[1])
    assert ls.m_max == pytest.approx(ls.f_max * c)
    sim = _lone_object(obj)
    fx = _resistance(sim, 0, 1.3 * ls.f_max)
    fy = _resistance(sim, 1, 1.3 * ls.f_max)
    mz = _resistance(sim, 2, 1.3 * ls.m_max)
    assert fx == pytest.approx(ls.f_max, rel=0.15)
    assert fy == pytest.approx(ls.f_max, rel=0.15)
    assert mz == pytest.approx(ls.m_max, rel=0.15)
    # Four corner contacts would resist rotation with about f_max times the half-diagonal.
    half_diagonal = math.hypot(obj.size[0], obj.size[1]) / 2
    assert mz < 0.5 * (ls.m_max + ls.f_max * half_diagonal)


def test_object_holds_below_the_friction_limit() -> None:
    obj = ObjectSpec()
    ls = LimitSurface.from_object(obj)
    sim = _lone_object(obj)
    for wrench in ([0.8 * ls.f_max, 0.0, 0.0], [0.0, 0.0, 0.8 * ls.m_max]):
        sim.reset(0, _FAR_CAR)
        start = sim.object_pose()
        sim.set_object_wrench(wrench)
        for _ in range(100):  # 0.5 s
            sim.step([[0.0, 0.0]])
        moved = sim.object_pose() - start
        assert math.hypot(moved[0], moved[1]) < 0.005  # slow creep only (documented in mjcf)
        assert abs(moved[2]) < 0.02


def test_released_object_stops_within_a_few_centimetres() -> None:
    sim = _lone_object(ObjectSpec())
    sim.reset(0, _FAR_CAR)
    start = sim.object_pose()
    sim.set_object_twist([0.3, 0.0, 0.0])
    for _ in range(100):  # 0.5 s
        sim.step([[0.0, 0.0]])
    travelled = float(np.hypot(*(sim.object_pose() - start)[:2]))
    # Coulomb friction alone: v^2 / (2 mu g) = 1.15 cm; measured about 2.7 cm, the last
    # centimetre at low speed (the weak support friction damping, see mjcf).
    assert 0.005 < travelled < 0.04
    assert float(np.linalg.norm(sim.object_twist())) < 0.005


def _fitted_radius(points: np.ndarray) -> float:
    a = np.c_[2 * points[:, 0], 2 * points[:, 1], np.ones(len(points))]
    b = (points[:, :2] ** 2).sum(axis=1)
    cx, cy, c0 = np.linalg.lstsq(a, b, rcond=None)[0]
    return math.sqrt(c0 + cx * cx + cy * cy)


@pytest.mark.parametrize(
    ("steer", "params"),
    [
        (0.2, SimParams()),
        (-0.3, SimParams()),
        (0.38, SimParams()),
        (0.3, SimParams(drive="4wd")),
        (0.3, SimParams(planar_cars=True)),
    ],
    ids=["left-0.2", "right-0.3", "limit-0.38", "4wd-0.3", "planar-0.3"],
)
def test_turning_radius_matches_the_bicycle_model(steer: float, params: SimParams) -> None:
    sc = Scenario(name="circle", robots=RobotsSpec(count=1))
    sim = Simulator(sc, params)
    sim.reset(0, [[0.0, -1.0, 0.0]])
    poses, speeds = [], []
    for _ in range(160):  # 8 s at 0.5 m/s: more than one lap at the tightest radius
        sim.step([[0.5, steer]])
        poses.append(sim.car_poses()[0])
        speeds.append(sim.car_speeds()[0])
    radius = _fitted_radius(np.array(poses[30:]))
    expected = sc.robots.car.wheelbase / math.tan(abs(steer))
    assert radius == pytest.approx(expected, rel=0.05)
    assert np.mean(speeds[30:]) == pytest.approx(0.5, rel=0.02)
    heading_change = wrap_angle(poses[-1][2] - poses[30][2])
    expected_change = wrap_angle(math.copysign(0.5 / expected, steer) * 130 * 0.05)
    assert heading_change == pytest.approx(expected_change, abs=0.1)


# Documented tolerance of the stable-push test: over a full circle, each bumper may slide along
# the face by at most 1.5 cm, open a gap (or press in) by at most 5 mm, and turn against the
# object by at most 0.02 rad. Measured (wheeled cars, dt 0.005 s): 7.9 mm of slide, which
# settles after about 25 s instead of growing, 1.5 mm and 0.011 rad.
_SLIDE_TOL = 0.015
_GAP_TOL = 0.005
_TURN_TOL = 0.02


@pytest.mark.parametrize("side", [1.0, -1.0], ids=["left", "right"])
def test_stable_push_at_the_planned_radius_keeps_contact_over_a_full_circle(side: float) -> None:
    """Two cars on the rear face at +/-0.2 m, open-loop constant commands from the rigid
    formation's kinematics: ICR on the rear-axle line at the planner's r_min_object from the
    formation reference point; car i turns about it with radius R_i = R -/+ y_i."""
    sc = Scenario(name="push")
    car = sc.robots.car
    _, radius = formation_radii(sc)
    offsets = (-0.2, 0.2)
    omega = car.push_speed / radius
    commands = np.array(
        [
            [omega * (radius - side * y), side * math.atan(car.wheelbase / (radius - side * y))]
            for y in offsets
        ]
    )
    sim = Simulator(sc)
    sim.reset(0, car_poses_for_contacts(rear_face_contacts(sc, offsets), sc.object.start, car))
    start = [relative(sim.object_pose(), p) for p in sim.car_poses()]
    worst = np.zeros(3)
    turned = 0.0
    last_heading = sim.object_pose()[2]
    forces = []
    for _ in range(round(2 * math.pi / omega / sim.params.control_period)):
        sim.step(commands)
        heading = sim.object_pose()[2]
        turned += wrap_angle(heading - last_heading)
        last_heading = heading
        for i, pose in enumerate(sim.car_poses()):
            rel = relative(sim.object_pose(), pose)
            drift = np.abs(np.subtract(rel, start[i]))
            drift[2] = abs(wrap_angle(rel[2] - start[i][2]))
            worst = np.maximum(worst, drift)
        forces.append(sim.bumper_forces())
    assert worst[1] < _SLIDE_TOL
    assert worst[0] < _GAP_TOL
    assert worst[2] < _TURN_TOL
    assert side * turned == pytest.approx(2 * math.pi, rel=0.05)
    # Both bumpers carry load throughout (no car lags out of contact).
    assert np.all(np.mean(forces, axis=0) > 0.5)
    assert np.mean(np.sum(forces, axis=1)) == pytest.approx(
        LimitSurface.from_object(sc.object).f_max, rel=0.25
    )


def test_same_seed_gives_the_same_push() -> None:
    sc = dataclasses.replace(Scenario(name="det"), robots=RobotsSpec(count=2))
    car = sc.robots.car

    def run() -> np.ndarray:
        sim = Simulator(sc)
        sim.reset(3, car_poses_for_contacts(rear_face_contacts(sc, (-0.2, 0.2)), (0, 0, 0), car))
        out = []
        for k in range(40):
            sim.step([[0.3, 0.1 * math.sin(k / 5)], [0.3, 0.1 * math.sin(k / 5)]])
            out.append(np.concatenate([sim.object_pose(), sim.car_poses().ravel()]))
        return np.array(out)

    np.testing.assert_array_equal(run(), run())
