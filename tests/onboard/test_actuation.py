"""One actuation model: the simulator's drive, the MPPI prediction, the onboard clamp and the
loopback car all run a command the same way (carpush_common/kinematics.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from carpush_common.config import RobotsSpec, Scenario
from carpush_common.control.dynamics import STOP_FRACTION, BicycleModel
from carpush_common.kinematics import (
    STALE_COMMAND_TIMEOUT,
    clamp_command,
    clamp_commands,
    drive_step,
    raise_to_min_speed,
)
from carpush_common.onboard import driver as onboard
from carpush_common.onboard.driver import OnboardParams
from carpush_common.sim import Simulator
from carpush_common.sim.params import SimParams

VESC = dataclasses.replace(RobotsSpec().car, min_speed=0.26)
START = np.array([-0.5, -1.5, 0.0])
# a manoeuvre with full acceleration, steering reversals, a creep command below the minimum speed,
# reversing and a stop: (speed m/s, steering rad), one row per 0.05 s
COMMANDS = np.array(
    [[0.4, 0.3]] * 20
    + [[0.2, -0.2]] * 20
    + [[0.6, 0.0]] * 10
    + [[-0.15, 0.35]] * 20
    + [[0.0, 0.0]] * 10
)


def _scenario() -> Scenario:
    base = RobotsSpec(count=1)
    return Scenario(
        name="actuation", robots=dataclasses.replace(base, car=VESC), bounds=(-5, -5, 5, 5)
    )


@given(st.floats(-3.0, 3.0), st.floats(-1.5, 1.5))
def test_every_clamp_is_the_same_function(v: float, s: float) -> None:
    want = clamp_command(v, s, VESC)
    assert onboard.clamp_command(v, s, VESC) == want  # the onboard adapter's
    assert tuple(clamp_commands([[v, s]], VESC)[0]) == want  # the simulator's (vectorised)
    model = BicycleModel(VESC, 0.05, dtype=torch.float64)
    u = model.clamp_controls(torch.tensor([v, s], dtype=torch.float64))
    # the MPPI's drive: the same, for every speed the controller itself would send
    if abs(float(u[0])) >= STOP_FRACTION * VESC.min_speed or float(u[0]) == 0.0:
        assert float(model.snap_speed(u[0])) == want[0]
    assert float(u[1]) == want[1]
    assert want[0] == 0.0 or abs(want[0]) >= VESC.min_speed


def test_minimum_speed_raises_and_zero_stays_zero_in_numpy_and_torch() -> None:
    v = [0.0, 0.01, -0.2, 0.26, 0.5, -0.7]
    want = [0.0, 0.26, -0.26, 0.26, 0.5, -0.7]
    assert raise_to_min_speed(np.array(v), 0.26).tolist() == want
    assert raise_to_min_speed(torch.tensor(v, dtype=torch.float64), 0.26).tolist() == want
    assert raise_to_min_speed(np.array(v), 0.0).tolist() == v


def test_the_stale_command_timeout_is_one_constant() -> None:
    assert OnboardParams().command_timeout == STALE_COMMAND_TIMEOUT == 0.2
    from carpush_common.onboard.standin import MUX_TIMEOUT

    assert MUX_TIMEOUT == STALE_COMMAND_TIMEOUT


@pytest.mark.parametrize("planar", [True, False], ids=["planar", "wheeled"])
def test_simulator_mppi_prediction_and_loopback_car_agree(planar: bool) -> None:
    """The commands a controller would send (its raw outputs as the MPPI model predicts them:
    creep below half the minimum speed sent as 0, the rest raised by the drive) driven in MuJoCo,
    predicted by the MPPI rollout, and stepped by the loopback car's ``drive_step``."""
    model = BicycleModel(VESC, 0.05, dtype=torch.float64)
    raw = torch.tensor(COMMANDS[None], dtype=torch.float64)
    predicted = model.rollout(torch.tensor([*START, 0.0, 0.0], dtype=torch.float64), raw)[0]
    sent = COMMANDS.copy()
    sent[:, 0] = model.snap_speed(raw[0, :, 0]).numpy()
    assert np.all((sent[:, 0] == 0.0) | (np.abs(sent[:, 0]) >= VESC.min_speed))

    sim = Simulator(_scenario(), SimParams(planar_cars=planar))
    sim.reset(0, START[None])
    simulated = []
    for c in sent:
        sim.step(c[None])
        simulated.append(sim.car_poses()[0].copy())
    driven = np.array(simulated)

    pose, v, s = (float(START[0]), float(START[1]), float(START[2])), 0.0, 0.0
    looped = []
    for c in sent:
        pose, v, s = drive_step(pose, v, s, (float(c[0]), float(c[1])), VESC, 0.05)
        looped.append(pose)
    loop = np.array(looped)

    pred = predicted.numpy()
    np.testing.assert_allclose(loop, pred[:, :3], atol=1e-6)  # the same model, stepped alike
    # MuJoCo ramps the set-points over its 5 ms physics steps (the model: once per 0.05 s step)
    # and the wheeled car's tyres slip a little: over this 4 s manoeuvre of about 1.4 m,
    # 1.2 cm (planar) and 2.2 cm (wheeled) were measured
    tol = 0.02 if planar else 0.035
    assert np.max(np.hypot(*(driven[:, :2] - pred[:, :2]).T)) < tol
    assert np.max(np.abs(driven[:, 2] - pred[:, 2])) < tol
    travelled = float(np.sum(np.hypot(*np.diff(driven[:, :2], axis=0).T)))
    assert travelled > 1.0  # the manoeuvre went somewhere (a model that stands still would pass)
    assert abs(sim.car_speeds()[0]) < 0.05  # and the zero command stopped it


def test_drive_step_is_an_exact_arc_with_rate_limits() -> None:
    pose, v, s = (0.0, 0.0, 0.0), 0.0, 0.0
    pose, v, s = drive_step(pose, v, s, (0.9, 0.3), VESC, 0.05)
    assert v == pytest.approx(VESC.max_accel * 0.05)
    assert s == pytest.approx(VESC.max_steer_rate * 0.05)
    kappa = math.tan(s) / VESC.wheelbase
    assert pose[2] == pytest.approx(kappa * v * 0.05)
    # a creep command from rest: the drive raises it, the car accelerates towards 0.26
    _, v, _ = drive_step((0.0, 0.0, 0.0), 0.0, 0.0, (0.05, 0.0), VESC, 0.05)
    assert v == pytest.approx(VESC.max_accel * 0.05)
