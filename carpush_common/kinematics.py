"""Planar car kinematics and actuation: the one motion model of a car-like pusher.

Arc motion. The one definition of "drive ``s`` metres along curvature ``kappa``" that Dubins and
Reeds-Shepp paths, CL-CBS primitives and swept checks, the cars' models and the loopback car
share. Poses are ``(x, y, theta)`` (m, m, rad, counter-clockwise); ``kappa`` is signed curvature
(1/m, positive turns left); ``s`` is the signed arc length (m, negative drives backwards).
The chord form ``p1 = p0 + s * sinc(kappa s / 2) * (cos, sin)(theta + kappa s / 2)`` is exact and
numerically stable for every curvature, zero and tiny ones included.

Actuation (the MuSHR drive, ../shared/reference/mushr.md). A drive command is
``(speed m/s, steer rad)``: the rear-axle speed along the heading and the bicycle steering angle
(positive turns left). What the car does with it, in this order:

1. :func:`clamp_command`: |speed| <= ``max_speed``, |steer| <= ``max_steer``; then the current
   VESC driver's minimum speed: a *nonzero* |speed| below ``min_speed`` is raised to
   ``min_speed`` (sign kept), zero stays zero (``min_speed = 0``: no minimum, the older driver).
2. :func:`rate_limit`: the actual speed and steering follow the clamped command at most
   ``max_accel`` (m/s^2) and ``max_steer_rate`` (rad/s).
3. :func:`drive_step`: within one step the actual values are held, so the rear axle drives the
   exact arc of curvature ``tan(steer) / wheelbase`` (paper eq. 1).

A real car departs from that model (issue 18, from the MuSHR lab's later measurements of its
cars): :class:`RealDrive` describes one car's departures and
:func:`real_drive_step` drives it, every one off by default. In the order they act: the throttle
ramps the set-point at the car's own rate (``max_accel``: MuSHR's throttle interpolator, measured
5.1 m/s^2 where 2.5 is configured); the wheels turn at ``speed_gain`` times the set-point (the
VESC's speed-to-ERPM gain is off by that factor; the odometry, derived from the ERPM through the
configured gain, reports the set-point's units, so it carries the same error); static friction
(:func:`breakaway`): from rest nothing moves below ``breakaway_speed`` (actual m/s), once moving
the car holds down to ``holding_speed``; the wheels steer ``steer_offset`` rad beyond the servo
set-point (a mistrimmed servo; the odometry reports the set-point).

A command older than :data:`STALE_COMMAND_TIMEOUT` means zero speed (the MuSHR command mux drops
an input after 0.2 s; the simulator's real-time watchdog and the onboard adapter use the same).
The simulator's driver model, the MPPI prediction (torch, through :func:`raise_to_min_speed`),
the onboard adapter's clamp and the loopback car all call these functions.

The onboard adapter imports this module on a car's ROS Python: it stays Python 3.8 compatible and
imports numpy only inside the functions that take arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

from carpush_common.se2 import Pose, wrap_angle

if TYPE_CHECKING:  # numpy is imported where arrays are: the onboard path runs without it
    import numpy as np
    from numpy.typing import ArrayLike, NDArray

    FloatArray = NDArray[np.float64]

TWO_PI = 2.0 * math.pi
STALE_COMMAND_TIMEOUT = 0.2  # s: an older drive command means zero speed (the MuSHR mux timeout)

ArrayT = TypeVar("ArrayT")


def mod2pi(angle: float) -> float:
    """Angle wrapped to [0, 2 pi); values within 1e-12 below 2 pi are 0 (a turn of nothing).

    ``fmod`` of a tiny negative angle is ``2 pi - eps``: counting that as a full turn would make a
    path word with a zero-length arc look like a loop.
    """
    r = math.fmod(angle, TWO_PI)
    if r < 0.0:
        r += TWO_PI
    return 0.0 if r > TWO_PI - 1e-12 else r


def advance(pose: Sequence[float], kappa: float, s: float, wrap: bool = True) -> Pose:
    """Pose after driving signed arc length ``s`` (m) at signed curvature ``kappa`` (1/m).

    ``wrap`` wraps the heading to [-pi, pi); without it the heading changes by ``kappa * s``
    exactly (for sampling a motion whose heading is compared continuously).
    """
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    half = 0.5 * kappa * s
    chord = s * (math.sin(half) / half if abs(half) > 1e-12 else 1.0)
    th1 = th + 2.0 * half
    return (
        x + chord * math.cos(th + half),
        y + chord * math.sin(th + half),
        wrap_angle(th1) if wrap else th1,
    )


def advance_many(poses: ArrayLike, kappa: ArrayLike, s: ArrayLike, wrap: bool = True) -> FloatArray:
    """Vectorised :func:`advance`: ``poses (..., 3)``, ``kappa`` and ``s`` broadcast against
    ``poses[..., 0]``; returns ``(..., 3)`` in the broadcast shape."""
    import numpy as np

    p = np.asarray(poses, dtype=float)
    k = np.asarray(kappa, dtype=float)
    d = np.asarray(s, dtype=float)
    half = 0.5 * k * d
    chord = d * np.sinc(half / math.pi)
    heading = p[..., 2] + half
    x = p[..., 0] + chord * np.cos(heading)
    y = p[..., 1] + chord * np.sin(heading)
    th = p[..., 2] + 2.0 * half
    if wrap:
        th = (th + math.pi) % TWO_PI - math.pi
    return np.stack(np.broadcast_arrays(x, y, th), axis=-1)


def advance_samples(
    starts: ArrayLike, kappa: ArrayLike, s: ArrayLike, fractions: ArrayLike, wrap: bool = False
) -> FloatArray:
    """Poses ``(n, m, 3)`` of ``n`` arcs (starts ``(n, 3)`` or one ``(3,)``, curvatures and
    signed lengths ``(n,)``) at ``m`` fractions of their lengths: :func:`advance_many` of
    ``fractions * s``. Headings are not wrapped by default (a motion's heading is continuous)."""
    import numpy as np

    p = np.asarray(starts, dtype=float)
    k = np.asarray(kappa, dtype=float).reshape(-1)
    d = np.asarray(s, dtype=float).reshape(-1)
    f = np.asarray(fractions, dtype=float).reshape(-1)
    if p.ndim == 1:
        p = np.broadcast_to(p, (k.shape[0], 3))
    return advance_many(p[:, None, :], k[:, None], d[:, None] * f[None, :], wrap=wrap)


# --------------------------------------------------------------------------------------------
# actuation


class DriveLimits(Protocol):
    """The limits a drive command meets (``carpush_common.config.CarModel`` has them all)."""

    @property
    def wheelbase(self) -> float: ...  # m

    @property
    def max_speed(self) -> float: ...  # m/s

    @property
    def min_speed(self) -> float: ...  # m/s, smallest nonzero |speed| (0: none)

    @property
    def max_accel(self) -> float: ...  # m/s^2

    @property
    def max_steer(self) -> float: ...  # rad

    @property
    def max_steer_rate(self) -> float: ...  # rad/s


def raise_to_min_speed(speed: ArrayT, min_speed: float) -> ArrayT:
    """The VESC driver's minimum speed on an array of speed commands (numpy or torch, any
    shape): nonzero |speed| below ``min_speed`` becomes ``+/-min_speed``, zero and faster speeds
    are unchanged; identity when ``min_speed`` is 0. Exact (no rounding) in every branch."""
    if min_speed <= 0.0:
        return speed
    v: Any = speed
    unit = abs(v) * 0.0 + 1.0  # ones in v's dtype (a bool times a float would be float32 in torch)
    pos = (v > 0.0) * unit
    neg = (v < 0.0) * unit
    slow = (abs(v) < min_speed) * (pos + neg)
    out: ArrayT = v * (unit - slow) + slow * (pos - neg) * min_speed
    return out


def clamp_command(speed: float, steer: float, car: DriveLimits) -> tuple[float, float]:
    """``(speed, steer)`` as the car's drive runs it: clipped to +/-``max_speed`` and
    +/-``max_steer``, then a nonzero |speed| below ``min_speed`` raised to it. Inputs must be
    finite."""
    v = min(max(float(speed), -car.max_speed), car.max_speed)
    m = car.min_speed
    if m > 0.0 and v != 0.0 and abs(v) < m:
        v = math.copysign(m, v)
    return v, min(max(float(steer), -car.max_steer), car.max_steer)


def clamp_commands(commands: ArrayLike, car: DriveLimits) -> FloatArray:
    """Vectorised :func:`clamp_command` of commands ``(..., 2)`` (speed, steer); a new array."""
    import numpy as np

    c = np.array(commands, dtype=float)
    c[..., 0] = raise_to_min_speed(np.clip(c[..., 0], -car.max_speed, car.max_speed), car.min_speed)
    c[..., 1] = np.clip(c[..., 1], -car.max_steer, car.max_steer)
    return c


def rate_limit(actual: ArrayLike, target: ArrayLike, max_step: ArrayLike) -> FloatArray:
    """``actual`` moved towards ``target`` by at most ``max_step`` (a slew-rate limiter), for
    floats or arrays (broadcast)."""
    import numpy as np

    a = np.asarray(actual, dtype=float)
    step = np.asarray(max_step, dtype=float)
    out: FloatArray = a + np.clip(np.asarray(target, dtype=float) - a, -step, step)
    return out


def drive_step(
    pose: Sequence[float],
    speed: float,
    steer: float,
    command: tuple[float, float],
    car: DriveLimits,
    dt: float,
) -> tuple[Pose, float, float]:
    """One step of ``dt`` s of the car's actuation and kinematics: the drive's clamp of
    ``command`` (speed, steer), the rate limits from the actual ``speed`` (m/s) and ``steer``
    (rad), then the exact arc at the new actual values. Returns ``(pose, speed, steer)``."""
    v_cmd, s_cmd = clamp_command(command[0], command[1], car)
    dv, ds = car.max_accel * dt, car.max_steer_rate * dt
    v = speed + min(max(v_cmd - speed, -dv), dv)  # rate_limit in pure Python (the onboard path)
    phi = steer + min(max(s_cmd - steer, -ds), ds)
    return advance(pose, math.tan(phi) / car.wheelbase, v * dt), v, phi


# --------------------------------------------------------------------------------------------
# a real car's departures from the model


@dataclass(frozen=True)
class RealDrive:
    """How one car's drive departs from :class:`DriveLimits` (see the module); the defaults are
    the ideal car. ``speed_gain``: actual over set-point speed; ``steer_offset`` (rad): added to
    the servo set-point; ``breakaway_speed`` and ``holding_speed`` (actual m/s, 0: none);
    ``max_accel`` (m/s^2): the throttle ramp's rate (0: the model's ``max_accel``)."""

    speed_gain: float = 1.0
    steer_offset: float = 0.0
    breakaway_speed: float = 0.0
    holding_speed: float = 0.0
    max_accel: float = 0.0


@dataclass(frozen=True)
class DriveState:
    """A real car's actuator state: ``set_speed`` (m/s, the throttle's ramped set-point, in
    command units: what the odometry reports while the wheels turn), ``steer`` (rad, the servo's
    set-point, what the odometry reports), ``moving`` (the wheels broke free) and ``speed`` (m/s,
    the rear axle's actual speed)."""

    set_speed: float = 0.0
    steer: float = 0.0
    moving: bool = False
    speed: float = 0.0

    @property
    def odometry(self) -> float:
        """The VESC's speed (m/s): the actual speed through the configured gain, i.e. the
        set-point while moving and 0 at rest."""
        return self.set_speed if self.moving else 0.0


def breakaway(
    target: float, moving: bool, breakaway_speed: float, holding_speed: float
) -> tuple[float, bool]:
    """Static friction on an actual speed ``target`` (m/s): returns ``(speed, moving)``. From rest
    (``moving`` False) |target| below ``breakaway_speed`` gives 0; once moving, the car keeps
    ``target`` down to ``holding_speed`` and stops below it. Identity when both are 0."""
    if breakaway_speed <= 0.0 and holding_speed <= 0.0:
        return target, True
    a = abs(target)
    now = a > 0.0 and a >= (holding_speed if moving else breakaway_speed)
    return (target if now else 0.0), now


def breakaway_many(
    target: ArrayLike, moving: ArrayLike, breakaway_speed: ArrayLike, holding_speed: ArrayLike
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Vectorised :func:`breakaway` (arrays broadcast): ``(speeds, moving)``."""
    import numpy as np

    t = np.asarray(target, dtype=float)
    a = np.abs(t)
    was = np.asarray(moving, dtype=bool)
    b = np.asarray(breakaway_speed, dtype=float)
    h = np.asarray(holding_speed, dtype=float)
    now = np.where(was, a >= h, a >= b) & (a > 0.0)
    now = now | ((b <= 0.0) & (h <= 0.0))
    return np.where(now, t, 0.0), now


def real_drive_step(
    pose: Sequence[float],
    state: DriveState,
    command: tuple[float, float],
    car: DriveLimits,
    real: RealDrive,
    dt: float,
) -> tuple[Pose, DriveState]:
    """One step of ``dt`` s of a real car (see the module): the drive's clamp of ``command``
    (speed, steer), the rate limits (the throttle at ``real.max_accel``), the gain, static
    friction, the steering offset, then the exact arc. ``RealDrive()`` gives
    :func:`drive_step`'s motion."""
    v_cmd, s_cmd = clamp_command(command[0], command[1], car)
    accel = real.max_accel if real.max_accel > 0.0 else car.max_accel
    dv, ds = accel * dt, car.max_steer_rate * dt
    v_set = state.set_speed + min(max(v_cmd - state.set_speed, -dv), dv)
    phi = state.steer + min(max(s_cmd - state.steer, -ds), ds)
    v, moving = breakaway(
        v_set * real.speed_gain, state.moving, real.breakaway_speed, real.holding_speed
    )
    kappa = math.tan(phi + real.steer_offset) / car.wheelbase
    return advance(pose, kappa, v * dt), DriveState(v_set, phi, moving, v)
