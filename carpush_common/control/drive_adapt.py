"""A car controller's model of its own drive, learned online, and the start from rest.

Real cars are not what the model says (issue 20; ``kinematics.RealDrive`` has the departures):
the speed gain is off (measured 18 % on MuSHRs), the servo may be mistrimmed, and a car does not
move from rest below its breakaway speed. Nobody tells the controller how far off its car is.

:class:`DriveEstimator` estimates the car's speed gain ``k`` (actual over commanded speed) and
steering offset ``delta`` (rad, the wheels' angle minus the commanded one) from its measured
poses (motion capture: the truth, late and noisy) against its odometry. The odometry of a MuSHR
is the VESC's ERPM through the *configured* gain, so it reports the commanded units and carries
the same gain error: over a window of ``window`` s the distance the poses travelled along the
heading over the odometry's distance is ``k``; the turn the poses made beyond the odometry's
arc, over the turn's sensitivity to the steering angle, is ``delta``. Both are exponentially
forgetting least-squares fits held near the model (``k = 1``, ``delta = 0``) by a prior, and
a window whose ratio is implausible (a pose jump, a pause in the poses) is left out. A pose
repeated exactly (a sensor holding its last sample) is not a new measurement and is skipped.

:class:`StartAssist` is the start strategy: from rest, a command that asks to move at least
``start_threshold`` is raised to the kick speed (in actual m/s, through the estimated gain)
until the odometry shows motion; a kick that moves nothing for ``stall_time`` is raised by
``kick_step`` (up to ``kick_max``) and kept for the next start. Slower commands from rest pass
unchanged (a car that cannot creep then stays put instead of lurching).

:class:`DriveAdapter` puts them around a controller that plans in actual units: it calibrates the
measured speed and steering for the controller's state, and turns the controller's actual speed
and steering into commands. Times ``t`` are the fleet's clock (s), poses ``(x, y, theta)`` in m
and rad, speeds m/s, steering rad. Pure: no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from carpush_common.geometry import wrap_angle
from carpush_common.kinematics import DriveLimits
from carpush_common.params import ParamSet, param

_RESTART_GAP = 1.0  # s between updates (or time going backwards): the window starts afresh


@dataclass(frozen=True)
class DriveAdaptParams(ParamSet):
    """How a car's controller learns its own drive and starts from rest
    (``carpush_common.control.drive_adapt``).

    ``window`` (s): the span compared; ``min_distance`` (m): a window whose odometry travelled
    less says nothing about the gain; ``memory`` (s): the fits' forgetting time constant;
    ``prior_distance`` (m): the model's weight, as if it had been measured over that distance;
    ``gain_range``: estimates are kept within it, windows whose ratio lies outside are dropped;
    ``max_offset`` (rad): the largest steering offset believed. ``estimate``: False keeps the
    model (k = 1, delta = 0). Start: ``start_speed`` (actual m/s, the kick; real MuSHRs break
    away at about 0.30), ``start_threshold`` (m/s, the slowest command from rest that is kicked),
    ``moving_speed`` (m/s of odometry that counts as moving), ``stall_time`` (s), ``kick_step``
    and ``kick_max`` (m/s); ``start_speed = 0`` turns the start strategy off.
    """

    window: float = param(0.5, gt=0.0, le=10.0)
    min_distance: float = param(0.04, gt=0.0)
    memory: float = param(3.0, gt=0.0)
    prior_distance: float = param(0.1, gt=0.0)
    gain_range: tuple[float, float] = param((0.5, 2.0), gt=0.0)
    max_offset: float = param(0.1, ge=0.0, le=0.5)
    estimate: bool = True
    start_speed: float = param(0.4, ge=0.0)
    start_threshold: float = param(0.1, gt=0.0)
    moving_speed: float = param(0.02, gt=0.0)
    stall_time: float = param(0.2, gt=0.0)
    kick_step: float = param(0.05, ge=0.0)
    kick_max: float = param(0.6, ge=0.0)

    def validate(self) -> None:
        from carpush_common.errors import ScenarioError

        lo, hi = self.gain_range
        if not lo < 1.0 < hi:
            raise ScenarioError("gain_range", f"must hold 1.0 strictly inside, got {lo, hi}")


@dataclass(frozen=True)
class _Sample:
    t: float
    pose: tuple[float, float, float]
    s: float  # m, the odometry's distance since the start
    turn: float  # rad, the odometry's turn at the model's steering, per unit gain
    sens: float  # rad/rad, the turn's sensitivity to a steering offset, per unit gain


class DriveEstimator:
    """The speed gain and steering offset of one car (see the module); ``wheelbase`` in m."""

    def __init__(self, params: DriveAdaptParams, wheelbase: float) -> None:
        self.params = params
        self.wheelbase = wheelbase
        w = params.prior_distance
        self._kp, self._kq = w * w, w * w  # sum of ds^2 and of d * ds (the prior: k = 1)
        g = w / wheelbase
        self._dp, self._dq = g * g, 0.0  # the same for the offset (the prior: delta = 0)
        self._samples: deque[_Sample] = deque()
        self._last: tuple[float, float, float] | None = None  # (t, speed, steer) of the last update
        self._fit_t = 0.0
        self._s = self._turn = self._sens = 0.0
        self._pose: tuple[float, float, float] | None = None
        self.windows = 0  # windows fitted
        self.dropped = 0  # windows left out as implausible

    @property
    def gain(self) -> float:
        """The estimated actual over commanded speed (1: the model)."""
        if not self.params.estimate:
            return 1.0
        lo, hi = self.params.gain_range
        return min(max(self._kq / self._kp, lo), hi)

    @property
    def offset(self) -> float:
        """The estimated steering offset (rad; 0: the model)."""
        if not self.params.estimate:
            return 0.0
        m = self.params.max_offset
        return min(max(self._dq / self._dp, -m), m)

    def update(self, t: float, pose: Sequence[float], speed: float, steer: float) -> None:
        """Take the measured ``pose`` (not a filtered estimate: the filter runs on the odometry
        being judged) and the odometry ``speed`` (m/s) and ``steer`` (rad) at ``t``."""
        p = self.params
        z = (float(pose[0]), float(pose[1]), float(pose[2]))
        if not all(math.isfinite(v) for v in (*z, t, speed, steer)):
            return
        last = self._last
        if last is None or t < last[0] or t - last[0] > _RESTART_GAP:
            self._samples.clear()
        else:
            # the odometry of the interval since the last update (held at its start, as driven)
            dt = t - last[0]
            ds = last[1] * dt
            self._s += ds
            self._turn += ds * math.tan(last[2]) / self.wheelbase
            self._sens += ds / (math.cos(last[2]) ** 2 * self.wheelbase)
        self._last = (t, float(speed), float(steer))
        if z == self._pose:
            return  # the sensor held its last sample: nothing new measured
        self._pose = z
        self._samples.append(_Sample(t, z, self._s, self._turn, self._sens))
        while len(self._samples) > 2 and self._samples[1].t <= t - p.window:
            self._samples.popleft()
        first = self._samples[0]
        if t - first.t < p.window - 1e-9:
            return
        self._fit(first, self._samples[-1])

    def _fit(self, a: _Sample, b: _Sample) -> None:
        p = self.params
        ds = b.s - a.s
        if abs(ds) < p.min_distance:
            return
        mid = a.pose[2] + 0.5 * wrap_angle(b.pose[2] - a.pose[2])
        d = (b.pose[0] - a.pose[0]) * math.cos(mid) + (b.pose[1] - a.pose[1]) * math.sin(mid)
        lo, hi = p.gain_range
        if not lo <= d / ds <= hi:
            self.dropped += 1
            return
        since = b.t - self._fit_t if 0.0 <= b.t - self._fit_t <= _RESTART_GAP else 0.0
        keep = math.exp(-since / p.memory)
        self._fit_t = b.t
        self._kp = keep * self._kp + ds * ds
        self._kq = keep * self._kq + d * ds
        k = self.gain
        residual = wrap_angle(b.pose[2] - a.pose[2]) - k * (b.turn - a.turn)
        g = k * (b.sens - a.sens)
        if abs(residual) < 0.5:  # a turn the odometry cannot explain by any offset: a jump
            self._dp = keep * self._dp + g * g
            self._dq = keep * self._dq + residual * g
        self.windows += 1


class StartAssist:
    """The start from rest (see the module)."""

    def __init__(self, params: DriveAdaptParams) -> None:
        self.params = params
        self.kick = params.start_speed  # actual m/s; raised after a stall
        self._stalled_since: float | None = None
        self.kicks = 0  # commands raised to the kick
        self.stalls = 0  # kicks that did not move the car within stall_time

    def command(self, speed: float, odometry: float, gain: float, t: float) -> float:
        """The speed command (m/s) for the wanted ``speed`` command with the car's odometry
        ``odometry`` (m/s), its estimated ``gain``, at ``t``."""
        p = self.params
        at_rest = abs(odometry) < p.moving_speed
        if p.start_speed <= 0.0 or not at_rest or abs(speed) < p.start_threshold:
            self._stalled_since = None
            return speed
        if self._stalled_since is None or t < self._stalled_since:
            self._stalled_since = t
        elif t - self._stalled_since >= p.stall_time:
            self.kick = min(self.kick + p.kick_step, p.kick_max)
            self.stalls += 1
            self._stalled_since = t
        kick = self.kick / gain
        if abs(speed) >= kick:
            return speed
        self.kicks += 1
        return math.copysign(kick, speed)


class DriveAdapter:
    """A controller's view of its car through the learned drive (see the module)."""

    def __init__(self, params: DriveAdaptParams, car: DriveLimits) -> None:
        self.params = params
        self.estimator = DriveEstimator(params, car.wheelbase)
        self.start = StartAssist(params)
        self.max_speed = car.max_speed
        self.max_steer = car.max_steer

    def observe(self, t: float, pose: Sequence[float], speed: float, steer: float) -> None:
        """A measured pose and the odometry at ``t`` (:meth:`DriveEstimator.update`)."""
        self.estimator.update(t, pose, speed, steer)

    def actual(self, speed: float, steer: float) -> tuple[float, float]:
        """The car's actual (speed m/s, steer rad) for its odometry's."""
        e = self.estimator
        return speed * e.gain, steer + e.offset

    def command(self, speed: float, steer: float, odometry: float, t: float) -> tuple[float, float]:
        """The (speed, steer) command that drives the actual ``speed`` (m/s) and ``steer`` (rad)
        the controller wants; ``odometry``: the car's odometry speed now (m/s)."""
        e = self.estimator
        k = e.gain
        v = min(max(speed / k, -self.max_speed), self.max_speed)
        v = self.start.command(v, odometry, k, t)
        v = min(max(v, -self.max_speed), self.max_speed)
        s = min(max(steer - e.offset, -self.max_steer), self.max_steer)
        return v, s
