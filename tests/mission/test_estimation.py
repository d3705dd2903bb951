"""The car pose filter: odometry prediction, measurement correction, latency compensation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carpush_common.config import SENSING_PRESETS
from carpush_common.kinematics import advance
from carpush_common.mission.estimation import CarPoseFilter, EstimatorParams, FleetPoseFilter
from carpush_common.sim.sensing import PoseSensor

WHEELBASE = 0.29
SPEED, STEER, DT = 0.3, 0.1, 0.05


def _drive(preset: str, estimate: bool, seconds: float = 20.0, seed: int = 1):
    """A car on a circle, measured by the preset's sensor; errors (along, lateral) of what the
    controller would use (the estimate, or the raw measurement) against the truth."""
    sensing = SENSING_PRESETS[preset]
    sensor = PoseSensor(sensing, 1, seed)
    params = EstimatorParams.for_sensing(sensing) if estimate else EstimatorParams()
    f = CarPoseFilter(params, WHEELBASE)
    pose = (0.0, 0.0, 0.3)
    kappa = math.tan(STEER) / WHEELBASE
    errors = []
    for k in range(round(seconds / DT)):
        t = k * DT
        z = sensor.observe(t, [pose])[0]
        est = f.update(t, z, SPEED, STEER)
        if t > 5.0:
            c, s = math.cos(pose[2]), math.sin(pose[2])
            dx, dy = est[0] - pose[0], est[1] - pose[1]
            errors.append(
                (c * dx + s * dy, -s * dx + c * dy, math.remainder(est[2] - pose[2], 2 * math.pi))
            )
        pose = advance(pose, kappa, SPEED * DT)
    return np.array(errors)


def test_gains_follow_the_sensor() -> None:
    assert EstimatorParams.for_sensing(SENSING_PRESETS["ideal"]) == EstimatorParams()
    mocap = EstimatorParams.for_sensing(SENSING_PRESETS["mocap"])
    vision = EstimatorParams.for_sensing(SENSING_PRESETS["vision"])
    assert mocap.position_gain == pytest.approx(0.39, abs=0.01)
    assert vision.position_gain == pytest.approx(0.025, abs=0.001)
    assert vision.latency == pytest.approx(0.05 + 1 / 60)
    assert 0 < vision.heading_gain < mocap.heading_gain < 1


def test_vision_estimate_is_an_order_better_than_the_measurement_and_not_late() -> None:
    raw = _drive("vision", estimate=False)
    est = _drive("vision", estimate=True)
    # the measurement: 2 cm of noise, 50 ms late and held up to 1/30 s (1.5-2.5 cm behind)
    assert np.std(raw[:, 1]) == pytest.approx(0.02, rel=0.2)
    assert -SPEED * (0.05 + 1 / 30) < np.mean(raw[:, 0]) < -SPEED * 0.05
    # the estimate: a few millimetres, and on time
    assert np.std(est[:, 1]) < 0.005 and np.std(est[:, 0]) < 0.005
    assert abs(np.mean(est[:, 0])) < 0.002 and abs(np.mean(est[:, 1])) < 0.002
    assert np.std(est[:, 2]) < 0.3 * np.std(raw[:, 2])


def test_without_noise_the_estimate_is_the_truth_even_with_latency() -> None:
    s = SENSING_PRESETS["mocap"]
    est = _drive("ideal", estimate=True)
    assert np.abs(est).max() < 1e-9
    late = EstimatorParams(position_gain=0.3, heading_gain=0.3, latency=0.1)
    f = CarPoseFilter(late, WHEELBASE)
    sensor = PoseSensor(type(s)(latency=0.1, rate=100.0), 1)
    pose = (0.0, 0.0, 0.0)
    kappa = math.tan(STEER) / WHEELBASE
    for k in range(200):
        est1 = f.update(k * DT, sensor.observe(k * DT, [pose])[0], SPEED, STEER)
        err = math.dist(est1[:2], pose[:2])
        pose = advance(pose, kappa, SPEED * DT)
    assert err < 1e-6  # odometry exact, the 0.1 s delay compensated


def test_restarts_after_a_gap_and_keeps_one_filter_per_car() -> None:
    bank = FleetPoseFilter(EstimatorParams(position_gain=0.1, heading_gain=0.1), WHEELBASE)
    a = bank.update({0: (0.0, (0.0, 0.0, 0.0), 0.0, 0.0), 1: (0.0, (5.0, 0.0, 0.0), 0.0, 0.0)})
    assert a == {0: (0.0, 0.0, 0.0), 1: (5.0, 0.0, 0.0)}
    b = bank.update({0: (0.05, (0.1, 0.0, 0.0), 0.0, 0.0)})
    assert b[0][0] == pytest.approx(0.01)  # a tenth of the innovation
    c = bank.update({0: (3.0, (1.0, 0.0, 0.0), 0.0, 0.0)})  # after a 3 s gap: start afresh
    assert c[0] == (1.0, 0.0, 0.0)
    d = bank.update({0: (2.0, (7.0, 0.0, 0.0), 0.0, 0.0)})  # time went back (a new trial)
    assert d[0] == (7.0, 0.0, 0.0)


def test_the_innovation_gate_refuses_a_jumped_pose_and_restarts_on_a_lasting_one() -> None:
    f = CarPoseFilter(EstimatorParams(position_gain=0.5, heading_gain=0.5), WHEELBASE)
    for k in range(10):  # driving along x at 0.3 m/s, measured exactly
        f.update(0.05 * k, (0.015 * k, 0.0, 0.0), 0.3, 0.0)
    est = f.update(0.5, (0.0075 * 20 + 0.0, 0.4, 0.0), 0.3, 0.0)  # 0.4 m sideways: a jump
    assert f.outliers == 1 and est[1] == pytest.approx(0.0, abs=1e-9)
    assert est[0] == pytest.approx(0.15, abs=1e-6)  # the odometry's prediction
    # a measurement that stays there (the estimate was wrong, not the sensor) is taken after
    # gate_restart outliers in a row
    for k in range(11, 11 + f.params.gate_restart):
        est = f.update(0.05 * k, (0.015 * k, 0.4, 0.0), 0.3, 0.0)
    assert est[1] == pytest.approx(0.4, abs=1e-6)
    assert f.outliers == f.params.gate_restart
