"""Simulator API: readers, command limits, latency, errors, noise and determinism (real MuJoCo)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from carpush_common.config import RobotsSpec, Scenario
from carpush_common.errors import ScenarioError, SimulationError
from carpush_common.geometry import relative
from carpush_common.sim import Simulator, car_poses_for_contacts, rear_face_contacts
from carpush_common.sim.mjcf import build_mjcf, support_grid
from carpush_common.sim.params import SimParams, TrialNoise
from carpush_common.sim.world import physical_scenario


def _scenario(count: int = 2, **car: float) -> Scenario:
    base = RobotsSpec(count=count)
    return Scenario(
        name="sim-test",
        robots=dataclasses.replace(base, car=dataclasses.replace(base.car, **car)),
    )


def _formation(sim: Simulator, offsets: tuple[float, ...] = (-0.2, 0.2)) -> np.ndarray:
    sc = sim.scenario
    return car_poses_for_contacts(rear_face_contacts(sc, offsets), sc.object.start, sc.robots.car)


def _apart(n: int) -> np.ndarray:
    """Cars well away from the object and from each other, heading +x."""
    return np.array([[-0.5, -1.5 + 0.6 * i, 0.0] for i in range(n)])


def test_readers_have_documented_shapes_and_time_advances_by_the_control_period() -> None:
    sim = Simulator(_scenario(3))
    sim.reset(0, _apart(3))
    assert sim.time == 0.0
    assert sim.car_poses().shape == (3, 3)
    assert sim.car_speeds().shape == (3,)
    assert sim.car_steering().shape == (3,)
    assert sim.object_pose().shape == (3,)
    assert sim.object_twist().shape == (3,)
    assert sim.bumper_forces().shape == (3,)
    np.testing.assert_allclose(sim.car_poses(), _apart(3), atol=2e-3)
    np.testing.assert_allclose(sim.object_pose(), sim.scenario.object.start, atol=1e-6)
    for k in range(1, 4):
        sim.step(np.zeros((3, 2)))
        assert sim.time == pytest.approx(k * sim.params.control_period)


def test_cars_start_with_the_bumper_touching_the_contact() -> None:
    sim = Simulator(_scenario())
    sim.reset(0, _formation(sim))
    car = sim.car
    half_x = sim.scenario.object.size[0] / 2
    for pose, y in zip(sim.car_poses(), (-0.2, 0.2), strict=True):
        x_rel, y_rel, th_rel = relative(sim.object_pose(), pose)
        assert x_rel + car.bumper_front == pytest.approx(-half_x, abs=1e-3)
        assert y_rel == pytest.approx(y, abs=1e-3)
        assert th_rel == pytest.approx(0.0, abs=1e-3)
    # Settled contact: the bumpers press with (almost) no force while the cars stand still.
    assert np.all(sim.bumper_forces() < 1.0)


def test_speed_slews_at_max_accel_and_steering_at_max_steer_rate() -> None:
    sim = Simulator(_scenario(1))
    car = sim.car
    sim.reset(0, _apart(1))
    sim.step([[car.max_speed, car.max_steer]])
    dt = sim.params.control_period
    assert sim.car_steering()[0] == pytest.approx(car.max_steer_rate * dt, rel=1e-6)
    assert sim.car_speeds()[0] <= car.max_accel * dt + 0.01
    assert sim.car_speeds()[0] >= 0.5 * car.max_accel * dt
    for _ in range(20):
        sim.step([[car.max_speed, car.max_steer]])
    assert sim.car_steering()[0] == pytest.approx(car.max_steer)
    assert sim.car_speeds()[0] == pytest.approx(car.max_speed, rel=0.02)


@pytest.mark.parametrize(
    "command",
    [
        [[float("nan"), 0.0]],
        [[0.0, float("inf")]],
        [[1.5, 0.0]],  # beyond max_speed 0.93
        [[-1.0, 0.0]],
        [[0.2, 0.5]],  # beyond max_steer 0.38
        [[0.2, 0.0], [0.1, 0.0]],  # one car, two rows
        [0.2, 0.0],
    ],
)
def test_bad_commands_raise_simulation_error(command: list) -> None:
    sim = Simulator(_scenario(1))
    sim.reset(0, _apart(1))
    with pytest.raises(SimulationError, match=r"car 0|shape"):
        sim.step(command)


def test_float32_commands_at_the_limits_are_accepted() -> None:
    sim = Simulator(_scenario(1))
    sim.reset(0, _apart(1))
    car = sim.car
    sim.step(np.array([[car.max_speed, -car.max_steer]], dtype=np.float32))
    assert float(np.float32(car.max_speed)) > car.max_speed  # the rounding this test is about


def test_step_before_reset_and_bad_reset_poses_raise() -> None:
    sim = Simulator(_scenario(2))
    with pytest.raises(SimulationError, match="reset"):
        sim.step(np.zeros((2, 2)))
    with pytest.raises(SimulationError, match=r"\(2, 3\)"):
        sim.reset(0, np.zeros((3, 3)))
    with pytest.raises(SimulationError, match="finite"):
        sim.reset(0, [[0.0, 0.0, float("nan")], [1.0, 1.0, 0.0]])


def test_latency_delays_commands_by_whole_control_periods() -> None:
    sim = Simulator(_scenario(1), SimParams(latency_steps=2))
    sim.reset(0, _apart(1))
    speeds = []
    for _ in range(4):
        sim.step([[0.5, 0.2]])
        speeds.append(sim.car_speeds()[0])
    assert abs(speeds[0]) < 1e-3 and abs(speeds[1]) < 1e-3
    assert speeds[2] > 0.05
    assert sim.car_steering()[0] > 0.1


def test_min_speed_of_the_car_raises_small_nonzero_commands() -> None:
    """The simulator's drive is the car's: with robots.min_speed = 0.26 (the current VESC driver)
    a nonzero command below it drives at 0.26; with 0 (the older driver) at what was asked."""
    vesc = Simulator(_scenario(1, min_speed=0.26))
    free = Simulator(_scenario(1))
    for sim in (vesc, free):
        sim.reset(0, _apart(1))
        for _ in range(20):
            sim.step([[0.1, 0.0]])
    assert vesc.car_speeds()[0] == pytest.approx(0.26, rel=0.03)
    assert free.car_speeds()[0] == pytest.approx(0.1, rel=0.03)
    for _ in range(10):
        vesc.step([[0.0, 0.0]])  # zero stays zero: the clamp only touches nonzero commands
    assert abs(vesc.car_speeds()[0]) < 0.01


def test_a_car_slower_than_modelled_drives_its_fraction_of_the_command() -> None:
    sim = Simulator(_scenario(2), SimParams(speed_scale=(0.8,)))
    sim.reset(0, _apart(2))
    for _ in range(20):
        sim.step([[0.3, 0.0], [0.3, 0.0]])
    assert sim.car_speeds() == pytest.approx([0.24, 0.3], rel=0.03)


def test_model_mismatch_scales_the_simulated_object_only() -> None:
    sc = _scenario(1)
    sim = Simulator(sc, SimParams(mu_ground_scale=1.3, mu_contact_scale=0.7))
    assert sim.mu_ground == pytest.approx(1.3 * sc.object.mu_ground)
    assert sim.mu_contact == pytest.approx([0.7 * sc.robots.mu_contact])
    assert sim.scenario is sc  # what the planner sees is unchanged
    heavy = physical_scenario(sc, SimParams(object_mass_scale=1.3))
    assert heavy.object.mass == pytest.approx(1.3 * sc.object.mass)
    with pytest.raises(ScenarioError, match="speed_scale"):
        SimParams(speed_scale=(0.0,))


def test_sim_params_validation_names_the_field() -> None:
    with pytest.raises(ScenarioError, match="control_period"):
        SimParams(timestep=0.005, control_period=0.012)
    with pytest.raises(ScenarioError, match="drive"):
        SimParams(drive="awd")
    with pytest.raises(ScenarioError, match="latency_steps"):
        SimParams(latency_steps=-1)
    with pytest.raises(ScenarioError, match="mu_ground_rel"):
        TrialNoise(mu_ground_rel=1.5)


def test_per_pair_friction_is_set_from_the_scenario() -> None:
    sc = dataclasses.replace(
        _scenario(2),
        object=dataclasses.replace(_scenario().object, mu_ground=0.35),
        robots=dataclasses.replace(_scenario().robots, mu_contact=0.7),
    )
    sim = Simulator(sc)
    xml, names = build_mjcf(sc, sim.params)
    assert sim.mu_ground == pytest.approx(0.35)
    np.testing.assert_allclose(sim.mu_contact, [0.7, 0.7])
    assert len(names.support_pairs) == len(support_grid(0.1, 0.8, sim.params)) == 2 * 8
    assert 'friction="0.7 0.7' in xml and 'friction="0.35 0.35' in xml


def test_same_seed_gives_identical_states_and_noise_changes_them() -> None:
    noise = TrialNoise(
        object_pose_std=(0.02, 0.02, 0.02),
        car_pose_std=(0.01, 0.01, 0.01),
        mu_ground_rel=0.2,
        mu_contact_rel=0.2,
    )
    params = SimParams(noise=noise)

    def run(seed: int) -> tuple[np.ndarray, ...]:
        sim = Simulator(_scenario(), params)
        sim.reset(seed, _formation(sim))
        start = (sim.object_pose(), sim.car_poses(), np.array([sim.mu_ground]), sim.mu_contact)
        for _ in range(20):
            sim.step([[0.3, 0.05], [0.3, 0.05]])
        return (*start, sim.object_pose(), sim.car_poses(), sim.object_twist(), sim.car_speeds())

    a, b, c = run(7), run(7), run(8)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[0], c[0])
    assert not np.allclose(a[2], c[2])
    assert 0.4 * 0.8 <= a[2][0] <= 0.4 * 1.2
    assert np.all((a[3] >= 0.5 * 0.8) & (a[3] <= 0.5 * 1.2))


def test_car_noise_never_starts_a_bumper_inside_the_object() -> None:
    params = SimParams(noise=TrialNoise(car_pose_std=(0.02, 0.02, 0.0)))
    sim = Simulator(_scenario(), params)
    nominal_x = -sim.scenario.object.size[0] / 2 - sim.car.bumper_front
    for seed in range(5):
        sim.reset(seed, _formation(sim))
        for pose in sim.car_poses():
            assert relative(sim.object_pose(), pose)[0] <= nominal_x + 1e-3


def test_object_pushed_into_an_obstacle_stops_there() -> None:
    from carpush_common.config import Obstacle

    sc = dataclasses.replace(
        _scenario(1), obstacles=(Obstacle(kind="box", center=(0.6, 0.0), size=(0.2, 1.2)),)
    )
    sim = Simulator(sc)
    sim.reset(0, [[-0.5, -1.7, 0.0]])
    sim.set_object_wrench([8.0, 0.0, 0.0])  # beyond f_max = 5.9 N: slides toward the obstacle
    for _ in range(60):
        sim.step([[0.0, 0.0]])
    # The obstacle's face is at x = 0.5; the object's front face at x + 0.05.
    assert sim.object_pose()[0] + 0.05 == pytest.approx(0.5, abs=0.01)
    assert abs(sim.object_twist()[0]) < 0.01


def test_contacts_helper_orders_cars_and_rejects_gaps_in_robot_ids() -> None:
    sc = _scenario()
    contacts = rear_face_contacts(sc, (0.25, -0.25))
    poses = car_poses_for_contacts(
        tuple(reversed(contacts)), (1.0, 2.0, math.pi / 2), sc.robots.car
    )
    np.testing.assert_allclose(
        poses[0], contacts[0].car_pose((1.0, 2.0, math.pi / 2), sc.robots.car), atol=1e-12
    )
    gap = car_poses_for_contacts(contacts, (0.0, 0.0, 0.0), sc.robots.car, gap=0.01)
    assert gap[0, 0] == pytest.approx(-0.05 - 0.378 - 0.01)
    with pytest.raises(SimulationError, match="robots"):
        car_poses_for_contacts(contacts[:1] + contacts[:1], (0.0, 0.0, 0.0), sc.robots.car)


def test_quaternion_yaw_is_wrapped_to_the_documented_range() -> None:
    from carpush_common.sim.world import _yaw_from_quat

    # (w, x, y, z) = (0, 0, 0, 1) is a half turn: arctan2 gives +pi, the readers promise [-pi, pi)
    q = np.array([[0.0, 0.0, 0.0, 1.0], [math.cos(0.4), 0.0, 0.0, math.sin(0.4)]])
    np.testing.assert_allclose(_yaw_from_quat(q), [-math.pi, 0.8])
