"""Batched rear-axle kinematic bicycle (paper eq. 1) in torch, with actuator limits.

State ``(x, y, theta, speed, steer)``: rear-axle middle in the world (m, m, rad), the car's actual
speed (m/s) and steering angle (rad). Control ``(speed, steer)``: the commanded values, clamped to
the car's limits; the actual values follow them at most ``max_accel`` (m/s^2) and
``max_steer_rate`` (rad/s), as the simulator and the real drive do. Within one step of ``dt``
seconds speed and steering are held, so the car drives an exact arc.

The drive is ``carpush_common.kinematics``'s actuation model (the one the simulator, the onboard
adapter and the loopback car use): the clamp to the limits, the VESC driver's minimum speed
(a nonzero |speed| below ``car.min_speed`` is raised to it) and the rate limits. The controller
itself never sends a speed below half of ``min_speed`` (it sends 0 instead: a creep the drive would
turn into a lurch); :meth:`BicycleModel.snap_speed` predicts both.

Shapes: states ``(K, 5)``, controls ``(K, 2)``, control sequences ``(K, T, 2)``, trajectories
``(K, T, 5)`` (the state after each of the T steps). Tensors are float32 unless the caller says.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from carpush_common.config import CarModel
from carpush_common.errors import ControlError
from carpush_common.kinematics import raise_to_min_speed

# the controller sends 0 for |speed| below this fraction of car.min_speed (the drive would raise
# anything nonzero to min_speed)
STOP_FRACTION = 0.5

STATE_DIM = 5
CONTROL_DIM = 2
X, Y, THETA, SPEED, STEER = range(STATE_DIM)


class BicycleModel:
    """Kinematic bicycle of ``car`` stepped at ``dt`` seconds.

    ``rate_limits``: model the acceleration and steering-rate limits (else the commands act at once).
    ``allow_reverse``: the lowest speed command is ``-max_speed`` (else 0).
    """

    def __init__(
        self,
        car: CarModel,
        dt: float,
        rate_limits: bool = True,
        allow_reverse: bool = True,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if not (math.isfinite(dt) and dt > 0.0):
            raise ControlError(f"dt must be a positive number of seconds, got {dt}")
        self.car = car
        self.dt = float(dt)
        self.rate_limits = rate_limits
        self.dtype = dtype
        self.inv_wheelbase = 1.0 / car.wheelbase
        lo_speed = -car.max_speed if allow_reverse else 0.0
        self.u_min = torch.tensor([lo_speed, -car.max_steer], dtype=dtype)
        self.u_max = torch.tensor([car.max_speed, car.max_steer], dtype=dtype)
        self.rate = torch.tensor([car.max_accel * dt, car.max_steer_rate * dt], dtype=dtype)
        self._inv_rate = (1.0 / self.rate).view(1, 2, 1)
        # rad, the largest |half heading change| of one step: at full speed and full steering
        self.max_half_turn = 0.5 * car.max_speed * self.dt * math.tan(car.max_steer) / car.wheelbase
        self._sums: dict[int, HorizonSums] = {}

    def horizon_sums(self, steps: int) -> HorizonSums:
        """The cumulative-sum matrices of :func:`rollout_planar` for ``steps`` steps (cached)."""
        sums = self._sums.get(steps)
        if sums is None:
            lower = torch.tril(torch.ones(steps, steps, dtype=self.dtype))
            one = torch.ones(1, dtype=self.dtype)
            sums = self._sums[steps] = HorizonSums(lower * self.dt, lower * 2.0, one)
        return sums

    def clamp_controls(self, u: Tensor) -> Tensor:
        """Controls (..., 2) clamped to the speed and steering limits."""
        return torch.clamp(u, self.u_min, self.u_max)

    def snap_speed(self, v: Tensor) -> Tensor:
        """Speeds the car drives for the controller's speed commands ``v`` (any shape) with a
        minimum speed ``car.min_speed``: the controller sends 0 below ``STOP_FRACTION`` of it,
        and the drive raises the rest below it to +/-min_speed
        (:func:`~carpush_common.kinematics.raise_to_min_speed`). Identity when ``min_speed`` is
        0."""
        m = self.car.min_speed
        if m <= 0.0:
            return v
        return raise_to_min_speed(torch.where(v.abs() < STOP_FRACTION * m, 0.0, v), m)

    def step(self, state: Tensor, u: Tensor) -> Tensor:
        """One step: states (K, 5) and commands (K, 2) to the next states (K, 5)."""
        u = self.clamp_controls(u)
        if self.car.min_speed > 0.0:
            u = torch.stack([self.snap_speed(u[:, 0]), u[:, 1]], dim=1)
        actual = state[:, SPEED : STEER + 1]
        actual = actual + torch.clamp(u - actual, -self.rate, self.rate) if self.rate_limits else u
        v, phi = actual[:, 0], actual[:, 1]
        ds = v * self.dt
        dth = ds * torch.tan(phi) * self.inv_wheelbase
        half = 0.5 * dth
        chord = ds * torch.sinc(half / math.pi)
        heading = state[:, THETA] + half
        return torch.stack(
            [
                state[:, X] + chord * torch.cos(heading),
                state[:, Y] + chord * torch.sin(heading),
                state[:, THETA] + dth,
                v,
                phi,
            ],
            dim=1,
        )

    def actual_controls(self, state: Tensor, u: Tensor, clamped: bool = False) -> Tensor:
        """The speed and steering (K, T, 2) the car actually has in each step of command
        sequences ``u`` (K, T, 2), starting from ``state`` (5,) or (K, 5). ``clamped``: ``u`` is
        already within the limits (skips the clamp)."""
        return torch.stack(self._actual(state, u, clamped), dim=-1)

    def _actual(self, state: Tensor, u: Tensor, clamped: bool) -> tuple[Tensor, Tensor]:
        """Actual speed and steering, each (K, T) (views of a (T, K) buffer)."""
        if not clamped:
            u = self.clamp_controls(u)
        if self.car.min_speed > 0.0:
            u = torch.stack([self.snap_speed(u[..., 0]), u[..., 1]], dim=-1)
        if not self.rate_limits:
            return u[..., 0], u[..., 1]
        k, steps, _ = u.shape
        # The limiter is a recursion over time, the rollout's only loop. It runs in units of the
        # per-step limit (scalar clamp bounds) on a (T, 2, K) buffer, so each step is three
        # in-place ops on contiguous rows.
        scaled = torch.empty(steps, 2, k, dtype=u.dtype)
        torch.mul(u.permute(1, 2, 0), self._inv_rate, out=scaled)
        out = torch.empty_like(scaled)
        prev = (state[..., SPEED : STEER + 1] / self.rate).reshape(-1, 2).T.expand(2, k)
        for i in range(steps):
            row = out[i]
            torch.sub(scaled[i], prev, out=row)
            row.clamp_(-1.0, 1.0)
            row.add_(prev)
            prev = row
        v = out[:, 0].mul(self.rate[0]).T
        phi = out[:, 1].mul(self.rate[1]).T
        return v, phi

    def rollout_components(
        self, state: Tensor, u: Tensor, clamped: bool = False
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Trajectories of command sequences ``u`` (K, T, 2) from ``state`` (5,) or (K, 5), as
        the five state components x, y, theta, speed, steer, each (K, T), without a Python loop
        over the horizon for the kinematics (cumulative sums of exact arcs). ``clamped``: ``u``
        is already within the limits."""
        v, phi = self._actual(state, u, clamped)
        ds = v * self.dt
        dth = torch.tan(phi).mul_(ds).mul_(self.inv_wheelbase)
        theta = torch.cumsum(dth, dim=1).add_(state[..., THETA : THETA + 1])
        half = dth * 0.5
        chord = torch.sinc(half * (1.0 / math.pi)).mul_(ds)
        mid = theta - half
        x = torch.cumsum(torch.cos(mid).mul_(chord), dim=1).add_(state[..., X : X + 1])
        y = torch.cumsum(torch.sin(mid).mul_(chord), dim=1).add_(state[..., Y : Y + 1])
        return x, y, theta, v, phi

    def rollout(self, state: Tensor, u: Tensor) -> Tensor:
        """Trajectories (K, T, 5) of command sequences ``u`` (K, T, 2) from ``state`` (5,) or (K, 5)."""
        return torch.stack(self.rollout_components(state, u), dim=-1)


@dataclass(frozen=True)
class PlanarRollout:
    """Trajectories of K command sequences over T steps, laid out for the cost's reductions.

    ``xy`` (T, 2, K): world rear-axle position (m) after each step; ``theta`` (T, K): heading
    (rad) after each step; ``speed`` (T, K) (m/s) and ``steer`` (T, K) (rad): the actual values
    during each step; ``changes`` (2, T, K): their changes at each step (speed, steering; the
    first from the starting state), the differences the smoothness cost penalises.
    """

    xy: Tensor
    theta: Tensor
    speed: Tensor
    steer: Tensor
    changes: Tensor


# Below this bound on |half a step's heading change| h (rad), sinc(h) is 1 - h^2 / 6: the dropped
# h^4 / 120 is under 6e-8, float32's resolution.
SINC_SERIES_BOUND = 0.05


def rollout_planar(
    model: BicycleModel, state: Tensor, u: Tensor, clamped: bool = False
) -> PlanarRollout:
    """Trajectories of command sequences ``u`` (2, T, K) (speed plane, steering plane) from one
    ``state`` (5,): the kinematics of :meth:`BicycleModel.rollout_components` in few ops on
    contiguous planes, for speed on one core. The cumulative sums over the horizon are (T, T)
    lower-triangular products with the step's constants folded in (torch's cumsum over a leading
    dim is five times slower). ``clamped``: ``u`` is already within the limits."""
    if not clamped:
        u = torch.clamp(u, model.u_min.view(2, 1, 1), model.u_max.view(2, 1, 1))
    if model.car.min_speed > 0.0:
        u = torch.stack([model.snap_speed(u[0]), u[1]])
    _, steps, k = u.shape
    start = state[SPEED : STEER + 1].reshape(2, 1)
    if model.rate_limits:
        actual, changes = _rate_limited(model, start, u)
    else:
        actual = u
        changes = torch.diff(u, dim=1, prepend=start.view(2, 1, 1).expand(2, 1, k))
    v, phi = actual[0], actual[1]
    sums = model.horizon_sums(steps)
    # half the heading change of each step, dt v tan(phi) / (2 L); theta sums twice that
    half = torch.tan(phi).mul_(v).mul_(0.5 * model.dt * model.inv_wheelbase)
    theta = (sums.heading @ half).add_(state[THETA])
    if model.max_half_turn <= SINC_SERIES_BOUND:
        chord = torch.addcmul(sums.one, half, half, value=-1.0 / 6.0).mul_(v)  # per dt
    else:
        chord = torch.sinc(half * (1.0 / math.pi)).mul_(v)
    mid = torch.sub(theta, half, out=half)
    arcs = torch.empty(steps, 2, k, dtype=theta.dtype)
    torch.cos(mid, out=arcs[:, 0])
    torch.sin(mid, out=arcs[:, 1])
    arcs.mul_(chord.unsqueeze(1))
    xy = (sums.position @ arcs.view(steps, 2 * k)).view(steps, 2, k)
    xy.add_(state[X : Y + 1].view(1, 2, 1))
    return PlanarRollout(xy, theta, v, phi, changes)


@dataclass(frozen=True)
class HorizonSums:
    """(T, T) lower-triangular matrices: ``position @ a`` is dt times the cumulative sum of
    ``a`` (T, n) over its rows, ``heading @ a`` twice it; ``one`` a (1,) one."""

    position: Tensor
    heading: Tensor
    one: Tensor


def _rate_limited(model: BicycleModel, start: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """Actual speed and steering (2, T, K) under commands ``u`` (2, T, K) from ``start`` (2, 1),
    and their per-step changes (2, T, K).

    The limiter is a recursion over time, but while the actual values are on the commands, a
    step whose commands all lie within one step's limit of the previous ones keeps them there.
    So the actual values start as the commands, and only the steps where some sample leaves its
    commands and those after until every sample is back on them are stepped (with smooth noise a
    few at the start, not the whole horizon). It runs in units of the per-step limit, in place,
    so a stepped step is a few ops on one (2, K) slice.
    """
    _, steps, k = u.shape
    rate = model.rate.tolist()
    actual = torch.empty_like(u)
    for n in range(2):
        torch.mul(u[n], 1.0 / rate[n], out=actual[n])
    first = start.view(2) / model.rate
    delta = torch.empty_like(u)
    torch.sub(actual[:, 1:], actual[:, :-1], out=delta[:, 1:])
    torch.sub(actual[:, 0], first.view(2, 1), out=delta[:, 0])
    exceeds = delta.abs().amax(dim=(0, 2)).gt_(1.0).tolist()
    prev = first.view(2, 1).expand(2, k)
    on_commands = True
    for i in range(steps):
        if on_commands:
            if not exceeds[i]:
                continue
            if i > 0:
                prev = actual[:, i - 1]
        d = delta[:, i]
        torch.sub(actual[:, i], prev, out=d)
        lo, hi = torch.aminmax(d)
        if float(lo) >= -1.0 and float(hi) <= 1.0:
            on_commands = True  # every sample within the limit: actual[:, i] is the command
            continue
        d.clamp_(-1.0, 1.0)
        prev = torch.add(prev, d, out=actual[:, i])
        on_commands = False
    for n in range(2):
        actual[n].mul_(rate[n])
        delta[n].mul_(rate[n])
    return actual, delta
