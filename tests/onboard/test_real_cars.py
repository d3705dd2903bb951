"""Real cars are not what the model says (issues 18 and 20): the departures in the one motion model
(kinematics.RealDrive, the scenario's [actuation]) and the controller's learned drive that copes
with them (carpush_common/control/drive_adapt.py)."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from carpush_common.config import REAL_MUSHR, CarActuation, CarModel, scenario_from_dict
from carpush_common.control.drive_adapt import (
    DriveAdapter,
    DriveAdaptParams,
    DriveEstimator,
    StartAssist,
)
from carpush_common.errors import ScenarioError
from carpush_common.kinematics import (
    DriveState,
    RealDrive,
    breakaway,
    breakaway_many,
    drive_step,
    real_drive_step,
)
from carpush_common.onboard.standin import KinematicCar
from services.world_args import parse_actuation, with_actuation

CAR = CarModel()
MUSHR = dataclasses.replace(REAL_MUSHR.for_car(0))  # breakaway 0.30, holding 0.17, ramp 5.1
SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def _drive(real: RealDrive, commands: list[tuple[float, float]], dt: float = 0.01):
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    state = DriveState()
    out = []
    for cmd in commands:
        pose, state = real_drive_step(pose, state, cmd, CAR, real, dt)
        out.append((pose, state))
    return out


# ------------------------------------------------------------------------------------------------
# the motion model


def test_the_ideal_real_drive_is_the_model_drive() -> None:
    commands = [(0.4, 0.3)] * 50 + [(0.05, -0.2)] * 30 + [(-0.3, 0.1)] * 40 + [(0.0, 0.0)] * 20
    pose, v, s = (0.0, 0.0, 0.0), 0.0, 0.0
    for (p_real, st), cmd in zip(_drive(RealDrive(), commands), commands, strict=True):
        pose, v, s = drive_step(pose, v, s, cmd, CAR, 0.01)
        assert p_real == pytest.approx(pose, abs=1e-12)
        assert (st.speed, st.steer, st.odometry) == pytest.approx((v, s, v))


def test_breakaway_from_rest_and_holding_once_moving() -> None:
    assert breakaway(0.25, False, 0.30, 0.17) == (0.0, False)  # too slow to break free
    assert breakaway(0.30, False, 0.30, 0.17) == (0.30, True)
    assert breakaway(0.20, True, 0.30, 0.17) == (0.20, True)  # moving: holds
    assert breakaway(0.15, True, 0.30, 0.17) == (0.0, False)  # below holding: stops
    assert breakaway(-0.35, False, 0.30, 0.17) == (-0.35, True)  # either direction
    assert breakaway(0.01, False, 0.0, 0.0) == (0.01, True)  # off: identity
    speeds, moving = breakaway_many([0.25, 0.2, 0.15, 0.3], [False, True, True, False], 0.3, 0.17)
    assert speeds.tolist() == [0.0, 0.2, 0.0, 0.3]
    assert moving.tolist() == [False, True, False, True]


def test_a_car_that_cannot_creep_stays_put_then_holds_down_to_its_holding_speed() -> None:
    steps = _drive(MUSHR, [(0.25, 0.0)] * 100)
    assert steps[-1][0][0] == 0.0 and steps[-1][1].odometry == 0.0  # 1 s at 0.25: no motion
    steps = _drive(MUSHR, [(0.35, 0.0)] * 50 + [(0.2, 0.0)] * 100 + [(0.1, 0.0)] * 100)
    assert steps[49][1].moving and steps[149][1].speed == pytest.approx(0.2)
    assert not steps[-1][1].moving and steps[-1][1].speed == 0.0
    x_stop = steps[-1][0][0]
    assert steps[160][0][0] == pytest.approx(x_stop, abs=0.01)  # it stopped soon after 0.1


def test_gain_offset_and_throttle_ramp() -> None:
    real = RealDrive(speed_gain=0.85, steer_offset=0.05, max_accel=5.1)
    steps = _drive(real, [(0.4, 0.0)] * 100)
    (x, y, th), st = steps[-1]
    assert st.speed == pytest.approx(0.34) and st.odometry == pytest.approx(0.4)  # VESC units
    assert st.steer == 0.0 and th > 0.0 and y > 0.0  # the wheels steer left of the set-point
    assert th == pytest.approx(math.tan(0.05) / CAR.wheelbase * x, rel=0.02)
    ramp = _drive(real, [(0.51, 0.0)] * 10)
    assert ramp[9][1].set_speed == pytest.approx(0.51)  # 0.1 s at 5.1 m/s^2 (the model: 2.5)


def test_the_standin_car_and_the_simulator_drive_the_same_departures() -> None:
    from carpush_common.config import RobotsSpec, Scenario
    from carpush_common.sim import Simulator
    from carpush_common.sim.params import SimParams

    act = CarActuation(
        breakaway_speed=0.3, holding_speed=0.17, speed_gain=(0.85,), steer_offset=(0.04,)
    )
    scenario = Scenario(name="real", robots=RobotsSpec(count=1), actuation=act)
    sim = Simulator(scenario, SimParams(planar_cars=True, settle_time=0.0))
    sim.reset(0, [[-0.5, -1.5, 0.0]], object_pose=(4.0, 1.5, 0.0))
    car = KinematicCar(CAR, (-0.5, -1.5, 0.0), real=act.for_car(0))
    commands = [(0.3, 0.0)] * 20 + [(0.4, 0.1)] * 30 + [(0.25, 0.0)] * 20
    for cmd in commands:
        sim.step([cmd])
        for _ in range(5):
            car.step(*cmd, 0.01)
        assert sim.odometry()[0] == pytest.approx(car.odometry, abs=0.02)
    assert sim.car_poses()[0] == pytest.approx(car.pose, abs=0.02)
    assert car.pose[0] > -0.2 and car.odometry == pytest.approx(0.25)  # moving, holds at 0.25
    assert sim.car_speeds()[0] == pytest.approx(0.85 * 0.25, abs=0.01)


def test_the_actuation_section_and_flags() -> None:
    data = tomllib.loads((SCENARIOS / "case1.toml").read_text())
    assert scenario_from_dict(data).actuation == CarActuation()  # off by default
    assert not CarActuation().enabled
    data["actuation"] = {"breakaway_speed": 0.3, "holding_speed": 0.17, "speed_gain": [1.0, 1.18]}
    act = scenario_from_dict(data).actuation
    assert act.enabled and act.for_car(1).speed_gain == 1.18 and act.for_car(5).speed_gain == 1.0
    assert act.for_car(1, speed_scale=0.5).speed_gain == pytest.approx(0.59)
    data["actuation"] = {"breakaway_speed": 0.1, "holding_speed": 0.2}
    with pytest.raises(ScenarioError, match="holding_speed"):
        scenario_from_dict(data)
    data["actuation"] = {"steer_offset": [0.5]}
    with pytest.raises(ScenarioError, match=r"actuation.steer_offset\[0\]"):
        scenario_from_dict(data)
    flags = parse_actuation("mushr", 5.1, "0,0.02")
    assert with_actuation(act, flags) == dataclasses.replace(
        act, breakaway_speed=0.3, holding_speed=0.17, throttle_accel=5.1, steer_offset=(0.0, 0.02)
    )
    assert parse_actuation("0.25", None, "") == {"breakaway_speed": 0.25, "holding_speed": 0.25}
    with pytest.raises(ScenarioError, match="--breakaway"):
        parse_actuation("0.3,0.2,0.1", None, "")
    with pytest.raises(ScenarioError, match="--steer-offset"):
        parse_actuation("", None, "left")


# ------------------------------------------------------------------------------------------------
# the learned drive


def _estimate(
    real: RealDrive,
    speed: float = 0.3,
    steer: float = 0.15,
    seconds: float = 8.0,
    noise: float = 0.0005,
    hold_every: int = 0,
) -> DriveEstimator:
    """An estimator fed a kinematic car driving (speed, steer) commands that weave, measured
    with Gaussian pose noise (m, and rad / 2); every ``hold_every``-th tick the sensor holds."""
    rng = np.random.default_rng(1)
    car = KinematicCar(CAR, real=real)
    est = DriveEstimator(DriveAdaptParams(), CAR.wheelbase)
    last = None
    for k in range(round(seconds / 0.05)):
        cmd = (speed, steer * math.sin(k * 0.05))
        for _ in range(5):
            car.step(*cmd, 0.01)
        z = np.array(car.pose) + rng.normal(0.0, 1.0, 3) * (noise, noise, noise / 2)
        if hold_every and k % hold_every == 0 and last is not None:
            z = last
        last = z
        est.update(k * 0.05, tuple(z), car.odometry, car.steer)
    return est


@pytest.mark.parametrize("gain", [0.7, 0.85, 1.0, 1.18])
def test_the_speed_gain_is_learned_from_poses_against_odometry(gain: float) -> None:
    est = _estimate(RealDrive(speed_gain=gain))
    assert est.gain == pytest.approx(gain, abs=0.01)
    assert abs(est.offset) < 0.005 and est.windows > 100


@pytest.mark.parametrize("offset", [-0.04, 0.03])
def test_the_steering_offset_is_learned(offset: float) -> None:
    est = _estimate(RealDrive(speed_gain=1.15, steer_offset=offset))
    assert est.offset == pytest.approx(offset, abs=0.005)
    assert est.gain == pytest.approx(1.15, abs=0.01)


def test_held_poses_and_a_jump_do_not_spoil_the_estimate() -> None:
    assert _estimate(RealDrive(speed_gain=0.85), hold_every=3).gain == pytest.approx(0.85, abs=0.01)
    est = DriveEstimator(DriveAdaptParams(), CAR.wheelbase)
    for k in range(40):  # 0.3 m/s along x, then the pose jumps 1 m
        t = k * 0.05
        est.update(t, (0.3 * t + (1.0 if k >= 30 else 0.0), 0.0, 0.0), 0.3, 0.0)
    assert est.gain == pytest.approx(1.0, abs=0.01) and est.dropped > 0


def test_at_rest_or_off_the_model_is_kept() -> None:
    est = DriveEstimator(DriveAdaptParams(), CAR.wheelbase)
    for k in range(100):
        est.update(k * 0.05, (0.0, 0.0, 0.0), 0.0, 0.1)
    assert (est.gain, est.offset, est.windows) == (1.0, 0.0, 0)
    off = DriveEstimator(DriveAdaptParams(estimate=False), CAR.wheelbase)
    for k in range(100):
        off.update(k * 0.05, (0.2 * k * 0.05, 0.0, 0.0), 0.3, 0.0)
    assert (off.gain, off.offset) == (1.0, 0.0)


def test_the_start_kicks_from_rest_raises_a_kick_that_stalls_and_leaves_creeping_alone() -> None:
    start = StartAssist(DriveAdaptParams())
    assert start.command(0.3, 0.0, 1.0, 0.0) == pytest.approx(0.4)  # from rest: the kick
    assert start.command(-0.3, 0.0, 0.8, 0.05) == pytest.approx(-0.5)  # actual 0.4 at gain 0.8
    assert start.command(0.3, 0.25, 1.0, 0.1) == 0.3  # moving: as asked
    assert start.command(0.05, 0.0, 1.0, 0.15) == 0.05  # creeping from rest: not kicked
    for k in range(6):  # a kick that moves nothing for 0.2 s is raised
        v = start.command(0.3, 0.0, 1.0, 1.0 + 0.05 * k)
    assert start.stalls == 1 and v == pytest.approx(0.45) and start.kick == pytest.approx(0.45)
    off = StartAssist(DriveAdaptParams(start_speed=0.0))
    assert off.command(0.3, 0.0, 1.0, 0.0) == 0.3


def test_a_car_that_cannot_creep_keeps_up_with_a_slow_reference_with_the_learned_drive() -> None:
    """A proportional speed loop on a reference at 0.2 m/s: the car with breakaway 0.30 and a
    gain 15 % slow stalls on the model's commands until it has fallen far enough behind for the
    loop to command a breakaway, then lurches; with the learned drive it starts at once."""
    real = dataclasses.replace(MUSHR, speed_gain=0.85)

    def worst_lag(adapter: DriveAdapter | None) -> tuple[float, float]:
        car = KinematicCar(CAR, real=real)
        worst = 0.0
        for k in range(200):  # 10 s
            t = k * 0.05
            lag = 0.2 * t - car.pose[0]
            worst = max(worst, lag)
            want = min(max(0.2 + 2.0 * lag, 0.0), 0.9)
            if adapter is not None:
                adapter.observe(t, car.pose, car.odometry, car.steer)
                want = adapter.command(want, 0.0, car.odometry, t)[0]
            for _ in range(5):
                car.step(want, 0.0, 0.01)
        return worst, 2.0 - car.pose[0]

    worst, final = worst_lag(None)
    assert worst > 0.07  # stalled until 0.2 + 2 lag reached 0.30 / 0.85
    adapter = DriveAdapter(DriveAdaptParams(), CAR)
    worst, final = worst_lag(adapter)
    assert worst < 0.03 and abs(final) < 0.01
    assert adapter.estimator.gain == pytest.approx(0.85, abs=0.02) and adapter.start.kicks > 0


@pytest.mark.e2e
def test_paper_case_2_with_real_mushrs_reaches_the_goal_with_feedback() -> None:
    """In one process (the simulator, the coordinator's mission, the car agents; exact poses):
    case 2 with breakaway, the throttle ramp and car 0 15 % slow. The learned drive finds the
    gain and the mission ends within 2 cm of the goal on both axes."""
    import torch

    from benchmarks import inprocess
    from carpush_common.mission.metrics import goal_error

    torch.set_num_threads(1)
    act = dataclasses.replace(REAL_MUSHR, speed_gain=(0.85,))
    r = inprocess.run_trial(SCENARIOS / "case2.toml", 0, feedback=True, actuation=act)
    e = goal_error(
        r.final_object_pose,
        scenario_from_dict(tomllib.loads((SCENARIOS / "case2.toml").read_text())).object.goal,
    )
    assert r.mission.state == "done"
    assert abs(e.along_m) < 0.02 and abs(e.lateral_m) < 0.02
    gains = [a.drive.estimator.gain for a in r.agents]
    assert gains == pytest.approx([0.85, 1.0], abs=0.02)


def test_the_real_car_flags_reach_the_simulator_and_the_cars_and_the_records(
    tmp_path: Path,
) -> None:
    from carpush_common.errors import CarpushError
    from services.launcher import FleetOptions, service_command
    from services.sim_service import actuation_from_args, main

    fo = FleetOptions(
        breakaway="mushr",
        throttle_accel=5.1,
        steer_offset="0,0.02",
        speed_scale="0.85",
        drive_adapt=False,
    )
    scen = SCENARIOS / "case1.toml"
    sim = service_command("sim", "f", "tcp/127.0.0.1:1", scen, fo)
    i = sim.index("--breakaway")
    assert sim[i : i + 2] == ["--breakaway", "mushr"] and "--throttle-accel" in sim
    assert sim[sim.index("--steer-offset") + 1] == "0,0.02"
    car = service_command("car/0", "f", "tcp/127.0.0.1:1", scen, fo)
    assert "--no-drive-adapt" in car and "--breakaway" not in car
    assert "--no-drive-adapt" not in service_command("car/0", "f", "h", scen, FleetOptions())
    record = fo.mismatch_record()
    assert record["speed_scale"] == [0.85]
    assert record["actuation"] == {
        "breakaway_speed": 0.3,
        "holding_speed": 0.17,
        "throttle_accel": 5.1,
        "steer_offset": [0.0, 0.02],
    }
    assert FleetOptions().mismatch_record()["actuation"] == {}
    with pytest.raises(ScenarioError, match="holding_speed"):
        FleetOptions(breakaway="0.2,0.3")
    with pytest.raises(CarpushError, match="--breakaway"):
        FleetOptions(breakaway="fast")

    import argparse

    from services.flags import add_mismatch_args

    parser = argparse.ArgumentParser()
    add_mismatch_args(parser)
    scenario = scenario_from_dict(tomllib.loads(scen.read_text()))
    args = parser.parse_args(["--breakaway", "0.3,0.17"])
    assert actuation_from_args(args, scenario).breakaway_speed == 0.3
    assert actuation_from_args(parser.parse_args([]), scenario) is scenario.actuation
    assert main([str(scen), "--breakaway", "0.1,0.2", "--connect", "tcp/127.0.0.1:1"]) == 2


def test_the_loopback_car_drives_its_departures_and_reports_a_vescs_odometry() -> None:
    from carpush_common.onboard.driver import DriveOutput
    from services.mushr_loopback import LoopbackCar
    from tests.support import wait_until

    car = LoopbackCar(CAR, real=dataclasses.replace(MUSHR, speed_gain=0.8))
    speeds: list[float] = []
    car.start(lambda p, q: None, speeds.append)
    try:

        def stalled() -> bool:
            car.drive(DriveOutput(0.3, 0.0, "command"))  # 0.24 actual: below the breakaway
            return len(speeds) > 50  # 0.5 s of odometry

        wait_until(stalled, 5.0, "0.5 s of odometry")
        assert car.pose()[0] == 0.0 and speeds[-1] == 0.0

        def moving() -> bool:
            car.drive(DriveOutput(0.5, 0.0, "command"))  # 0.4 actual: breaks free
            return car.speed() > 0.39

        wait_until(moving, 3.0, "the car breaking free")
        assert speeds[-1] == pytest.approx(car.speed() / 0.8, abs=0.02)  # the VESC's units
    finally:
        car.close()
