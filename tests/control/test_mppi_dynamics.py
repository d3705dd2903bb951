"""Batched bicycle dynamics and the MPPI cost."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from carpush_common.config import CarModel
from carpush_common.control.cost import build_targets, smoothness_cost, tracking_cost
from carpush_common.control.dynamics import BicycleModel, rollout_planar
from carpush_common.control.mppi import CarController, interpolation_basis
from carpush_common.control.params import MppiParams
from carpush_common.control.reference import circle_reference
from carpush_common.errors import ControlError, ScenarioError
from carpush_common.geometry import compose, compose_many, integrate_twist, inverse_many

torch.set_num_threads(1)
CAR = CarModel()


def random_controls(k: int, t: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(k, t, 2, generator=g) * 2.0 - 1.0
    return u * torch.tensor([CAR.max_speed, CAR.max_steer])


def test_rollout_matches_the_analytic_circle() -> None:
    model = BicycleModel(CAR, 0.05, rate_limits=False)
    speed, steer = 0.4, 0.3
    u = torch.tensor([speed, steer]).expand(3, 60, 2)
    start = torch.tensor([0.5, -0.2, 0.7, 0.0, 0.0])
    states = model.rollout(start, u)
    radius = CAR.wheelbase / math.tan(steer)
    for i in (0, 29, 59):
        t = 0.05 * (i + 1)
        exact = integrate_twist((0.5, -0.2, 0.7), (speed, 0.0, speed / radius), t)
        got = states[0, i].double().numpy()
        assert math.hypot(got[0] - exact[0], got[1] - exact[1]) < 1e-5
        assert abs(math.remainder(got[2] - exact[2], 2 * math.pi)) < 1e-5
    # The circle's centre is at distance R to the left of the start pose.
    centre = compose((0.5, -0.2, 0.7), (0.0, radius, 0.0))
    d = torch.hypot(states[0, :, 0] - centre[0], states[0, :, 1] - centre[1])
    np.testing.assert_allclose(d.numpy(), radius, atol=2e-5)


def test_horizon_rollout_equals_stepping() -> None:
    model = BicycleModel(CAR, 0.05)
    u = random_controls(64, 30, seed=1)
    start = torch.tensor([1.0, 2.0, -0.4, 0.2, -0.1])
    states = model.rollout(start, u)
    s = start.expand(64, 5)
    for i in range(30):
        s = model.step(s, u[:, i])
        torch.testing.assert_close(states[:, i], s, atol=2e-5, rtol=1e-5)


def test_rate_and_range_limits() -> None:
    model = BicycleModel(CAR, 0.05, allow_reverse=False)
    u = random_controls(128, 30, seed=2) * 3.0  # far outside the limits
    states = model.rollout(torch.zeros(5), u)
    v, phi = states[..., 3], states[..., 4]
    assert float(v.min()) >= 0.0 and float(v.max()) <= CAR.max_speed + 1e-6
    assert float(phi.abs().max()) <= CAR.max_steer + 1e-6
    dv = torch.diff(v, dim=1, prepend=torch.zeros(128, 1)).abs().max()
    dphi = torch.diff(phi, dim=1, prepend=torch.zeros(128, 1)).abs().max()
    assert float(dv) <= CAR.max_accel * 0.05 + 1e-6
    assert float(dphi) <= CAR.max_steer_rate * 0.05 + 1e-6
    # From rest, full speed needs max_speed / max_accel seconds.
    full = model.rollout(torch.zeros(5), torch.tensor([1.0, 0.0]).expand(1, 30, 2))
    steps = math.ceil(CAR.max_speed / (CAR.max_accel * 0.05))
    assert float(full[0, steps - 2, 3]) < CAR.max_speed
    assert float(full[0, steps - 1, 3]) == pytest.approx(CAR.max_speed)


def test_folded_targets_equal_the_sum_of_reference_and_formation_costs() -> None:
    """Reference + formation costs fold into one target: cost differences between samples agree."""
    params = MppiParams(horizon=20)
    ref = circle_reference((0.0, 0.0), 1.5, 0.3, 30.0)
    formation = {1: (0.0, -0.4, 0.0), 2: (0.0, 0.4, 0.0)}
    others = {1: (0.1, 1.2, 0.2), 2: (1.3, -0.1, 1.7)}
    t = 2.0
    targets = build_targets(params, ref, t, formation, others)
    model = BicycleModel(CAR, params.dt)
    start = torch.tensor([1.45, 0.9, 2.2, 0.3, 0.2])
    x, y, th, v, _phi = (
        c.double() for c in model.rollout_components(start, random_controls(16, 20, 4))
    )
    fields = ("pos_weight", "cx", "cy", "hcos", "hsin", "speed_weight", "speed")
    as_double = {f: getattr(targets, f).double() for f in fields}
    folded = tracking_cost(x, y, th, v, dataclasses.replace(targets, **as_double))

    times = np.asarray(t + params.dt * np.arange(21), dtype=float)
    sample = ref.sample(times)
    r0 = sample.poses[0]
    scale = np.ones(20)
    scale[-1] += params.terminal_factor
    explicit = torch.zeros(16, dtype=torch.float64)

    def pose_cost(poses: np.ndarray, wp: float, wh: float) -> torch.Tensor:
        p = torch.from_numpy(poses)
        d2 = (x - p[:, 0]) ** 2 + (y - p[:, 1]) ** 2
        dh = 2.0 * (1.0 - torch.cos(th - p[:, 2]))
        return (d2 * wp + dh * wh) @ torch.from_numpy(scale)

    explicit += pose_cost(sample.poses[1:], params.weight_position, params.weight_heading)
    for j, off in formation.items():
        shift = compose(others[j], off)
        # Where car j puts this car, moved on as the reference moves from now on.
        tgt = compose_many(compose_many(np.asarray(shift), inverse_many(r0)), sample.poses[1:])
        explicit += pose_cost(
            tgt, params.weight_formation_position, params.weight_formation_heading
        )
    explicit += params.weight_speed * ((v - torch.from_numpy(sample.speeds[1:])) ** 2).sum(dim=1)
    diff_folded = folded - folded[0]
    diff_explicit = explicit - explicit[0]
    torch.testing.assert_close(diff_folded, diff_explicit, atol=1e-3, rtol=1e-4)
    assert float(diff_explicit.abs().max()) > 1.0  # the samples do differ


def test_smoothness_cost_counts_steering_rate_from_the_current_steering() -> None:
    params = MppiParams(horizon=3, noise_knots=3, weight_steer_rate=1.0, weight_accel=0.0)
    phi = torch.tensor([[0.1, 0.1, 0.1], [0.0, 0.1, 0.0]])
    v = torch.zeros(2, 3)
    c = smoothness_cost(v, phi, torch.tensor(0.0), torch.tensor(0.1), params)
    rate = 0.1 / params.dt
    torch.testing.assert_close(c, torch.tensor([0.0, 3 * rate**2]))


def test_stock_rollout_computes_the_same_cost() -> None:
    params = MppiParams(num_samples=32, horizon=15)
    ref = circle_reference((0.0, 0.0), 1.0, 0.3, 20.0)
    pose = tuple(ref.sample(np.array([0.0])).poses[0])
    vec = CarController(CAR, params)
    stock = CarController(CAR, params, stock_rollout=True)
    for c in (vec, stock):
        c.set_reference(ref, {1: (0.0, -0.3, 0.0)})
        c.command((*pose, 0.2, 0.1), 0.0, {1: (1.0, -0.3, 1.6)})
    u = random_controls(32, 15, seed=5)
    u = vec.model.clamp_controls(u)
    cost_vec, _, _ = vec._mppi._compute_rollout_costs(u)
    cost_stock, states_stock, _ = stock._mppi._compute_rollout_costs(u)
    assert states_stock is not None
    torch.testing.assert_close(
        vec.model.rollout(vec._state0, u), states_stock[0], atol=2e-5, rtol=1e-5
    )
    torch.testing.assert_close(cost_vec, cost_stock, rtol=1e-4, atol=1e-3)


def test_interpolated_noise_is_piecewise_linear() -> None:
    basis = interpolation_basis(30, 6)
    assert basis is not None and basis.shape == (30, 6)
    torch.testing.assert_close(basis.sum(dim=1), torch.ones(30))
    assert float(basis[0, 0]) == 1.0 and float(basis[-1, -1]) == 1.0
    assert interpolation_basis(30, 0) is None
    with pytest.raises(ControlError, match="noise_knots"):
        interpolation_basis(30, 1)


def test_params_validation_names_the_field() -> None:
    with pytest.raises(ScenarioError, match="temperature"):
        MppiParams(temperature=0.0)
    with pytest.raises(ScenarioError, match="noise_knots"):
        MppiParams(noise_knots=31)
    with pytest.raises(ScenarioError, match="weight_speed"):
        MppiParams(weight_speed=-1.0)
    assert MppiParams().horizon_time == pytest.approx(1.5)


def test_minimum_speed_is_modelled_like_the_drive() -> None:
    vesc = dataclasses.replace(CAR, min_speed=0.26)
    model = BicycleModel(vesc, 0.05, rate_limits=False)
    v = torch.tensor([0.0, 0.1, -0.12, 0.14, -0.2, 0.3, -0.5])
    torch.testing.assert_close(
        model.snap_speed(v), torch.tensor([0.0, 0.0, 0.0, 0.26, -0.26, 0.3, -0.5])
    )
    # A small command leaves the car where it is; the stock model without the limit moves.
    creep = torch.tensor([0.1, 0.0]).expand(1, 10, 2)
    assert float(model.rollout(torch.zeros(5), creep)[0, -1, 0]) == 0.0
    plain = BicycleModel(CAR, 0.05, rate_limits=False)
    assert float(plain.rollout(torch.zeros(5), creep)[0, -1, 0]) == pytest.approx(0.05)


@pytest.mark.parametrize(
    "car, dt, rate_limits",
    [
        (CAR, 0.05, True),
        (dataclasses.replace(CAR, min_speed=0.2), 0.05, True),
        (CAR, 0.05, False),
        (CAR, 0.4, True),  # half a step's turn past the sinc series: the exact sinc
    ],
)
def test_planar_rollout_and_cost_match_the_horizon_ones(
    car: CarModel, dt: float, rate_limits: bool
) -> None:
    params = MppiParams(num_samples=64, horizon=20, dt=dt, model_rate_limits=rate_limits)
    ctl = CarController(car, params)
    ref = circle_reference((0.0, 0.0), 1.0, 0.3, 60.0)
    ctl.set_reference(ref, {1: (0.0, -0.3, 0.0)})
    ctl.command((1.0, 0.2, 1.5, 0.2, 0.1), 0.0, {1: (1.0, -0.3, 1.6)})
    wild = ctl.model.clamp_controls(random_controls(32, 20, seed=7))
    # smooth sequences near the current speed and steering: the limiter's skipped steps
    drift = torch.cumsum(torch.randn(32, 20, 2, generator=torch.Generator().manual_seed(8)), 1)
    smooth = ctl.model.clamp_controls(torch.tensor([0.2, 0.1]) + 0.01 * drift)
    u = torch.cat([wild, smooth])
    planar = u.permute(2, 1, 0).contiguous()
    rollout = rollout_planar(ctl.model, ctl._state0, planar, clamped=True)
    x, y, theta, v, phi = ctl.model.rollout_components(ctl._state0, u, clamped=True)
    torch.testing.assert_close(rollout.xy[:, 0].T, x, atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(rollout.xy[:, 1].T, y, atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(rollout.theta.T, theta, atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(rollout.speed.T, v)
    torch.testing.assert_close(rollout.steer.T, phi)
    cost_planar = ctl._planar_cost(ctl._state0, planar)
    cost_horizon, _, _ = ctl._mppi._compute_rollout_costs(u)
    torch.testing.assert_close(cost_planar, cost_horizon, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("control_cost, steps", [(0.0, 40), (0.5, 5)])
def test_planar_update_commands_what_the_previous_update_did(
    control_cost: float, steps: int
) -> None:
    """Same seed, same noise draws, same weighting: the planar update and pytorch_mppi's own
    around the (K, T) rollout agree on every command, float noise apart (a control cost sharpens
    the weights, and over tens of steps the nominal sequences carry that noise apart)."""
    params = MppiParams(num_samples=256, control_cost=control_cost)
    ref = circle_reference((0.0, 0.0), 1.0, 0.3, 60.0)
    controllers = [CarController(CAR, params, seed=3, planar=p) for p in (True, False)]
    poses = [tuple(ref.sample(np.array([0.0])).poses[0])] * 2
    for k in range(steps):
        t = k * params.dt
        partner = tuple(ref.sample(np.array([t])).poses[0])
        commands = []
        for i, ctl in enumerate(controllers):
            if k == 0:
                ctl.set_reference(ref, {1: (0.0, -0.4, 0.0)})
            commands.append(ctl.command(poses[i], t, {1: partner}))
        np.testing.assert_allclose(commands[0], commands[1], atol=2e-4)
        for i, (v, phi) in enumerate(commands):
            poses[i] = integrate_twist(poses[i], (v, 0.0, v * math.tan(phi) / CAR.wheelbase), 0.05)
    assert abs(commands[0][0]) > 0.05  # the car drives
