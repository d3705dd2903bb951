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
