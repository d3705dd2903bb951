"""A stand-in MuSHR car and pushed object for tests and bench runs without hardware (pure, no I/O).

:class:`AckermannMux` is the MuSHR command mux (../shared/reference/mushr.md): inputs safety
(priority 10), teleop (5), navigation (1) and default (0), each timing out 0.2 s after its last
command; the highest-priority live input drives the car, none means zero speed with the steering
held. :class:`KinematicCar` is the car behind it: the VESC's speed limits (top speed, and with
``vesc_min_speed`` > 0 the current driver's raise of any nonzero command below it), the
throttle's acceleration limit, the servo's steering clamp and rate, and arc motion by
:func:`carpush_common.kinematics.advance` at curvature ``tan(steer) / wheelbase``.
:class:`StickyObject` is a pushed box for a world without physics: a car whose bumper touches it
while driving forward carries it rigidly (a stable push holds the object fixed to its pushers),
several pushers carry it by the mean of the poses they imply; it never slides on its own.

The ROS node around them is ``services/mushr_standin.py``; the loopback backend of
``carpush mushr`` (``services/mushr_loopback.py``) runs the same mux and car in process.
Poses are ``(x, y, theta)`` (m, m, rad) in the world frame; a car's pose is its rear-axle middle.
Times ``now`` are seconds on any monotonic clock, supplied by the caller.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

from carpush_common.config import CarModel
from carpush_common.errors import CarpushError
from carpush_common.kinematics import (
    STALE_COMMAND_TIMEOUT,
    DriveState,
    RealDrive,
    clamp_command,
    real_drive_step,
)
from carpush_common.se2 import Pose, compose, relative

MUX_INPUTS = (("safety", 10), ("teleop", 5), ("navigation", 1), ("default", 0))
MUX_TIMEOUT = STALE_COMMAND_TIMEOUT  # s, every MuSHR mux input times out after this (0.2)


@dataclass(frozen=True)
class MuxOutput:
    """What the mux passes to the car: ``speed`` m/s, ``steer`` rad, from ``source`` (an input
    name, or "none" when every input has timed out)."""

    speed: float
    steer: float
    source: str


class AckermannMux:
    """MuSHR's Ackermann command mux: priorities and per-input timeouts (see the module)."""

    def __init__(self, timeout: float = MUX_TIMEOUT) -> None:
        if not (math.isfinite(timeout) and timeout > 0.0):
            raise CarpushError(f"mux timeout must be > 0 s, got {timeout}")
        self.timeout = timeout
        self._priority = dict(MUX_INPUTS)
        self._last: dict[str, tuple[float, float, float]] = {}  # input -> (now, speed, steer)
        self._steer = 0.0

    def command(self, name: str, speed: float, steer: float, now: float) -> bool:
        """A command on input ``name`` at ``now``; False (ignored) if it is not finite."""
        if name not in self._priority:
            raise CarpushError(f"mux input must be one of {', '.join(self._priority)}: {name!r}")
        if not (math.isfinite(speed) and math.isfinite(steer)):
            return False
        self._last[name] = (now, speed, steer)
        return True

    def select(self, now: float) -> MuxOutput:
        """The command passed on at ``now``."""
        live = [
            (self._priority[name], name, cmd)
            for name, cmd in self._last.items()
            if now - cmd[0] <= self.timeout
        ]
        if not live:
            return MuxOutput(0.0, self._steer, "none")
        _, name, (_, speed, steer) = max(live)
        self._steer = steer
        return MuxOutput(speed, steer, name)


class KinematicCar:
    """A MuSHR car's motion (see the module). ``pose``: rear-axle start pose; ``real``: how this
    car departs from the model (``kinematics.RealDrive``: speed gain, steering offset, breakaway
    and holding speed, throttle ramp; the ideal car by default)."""

    def __init__(
        self,
        car: CarModel,
        pose: Sequence[float] = (0.0, 0.0, 0.0),
        vesc_min_speed: float = 0.0,
        real: RealDrive | None = None,
    ) -> None:
        if not (math.isfinite(vesc_min_speed) and 0.0 <= vesc_min_speed <= car.max_speed):
            raise CarpushError(f"vesc_min_speed must be in [0, {car.max_speed}] m/s")
        self.car = car
        self.vesc_min_speed = vesc_min_speed
        # the one actuation model (carpush_common.kinematics) with this VESC's minimum speed
        self._drive = dataclasses.replace(car, min_speed=vesc_min_speed)
        self.real = real if real is not None else RealDrive()
        self.pose: Pose = (float(pose[0]), float(pose[1]), float(pose[2]))
        self.state = DriveState()

    @property
    def speed(self) -> float:
        """The rear axle's actual speed (m/s, signed)."""
        return self.state.speed

    @property
    def steer(self) -> float:
        """The servo's steering set-point (rad; the wheels add ``real.steer_offset``)."""
        return self.state.steer

    @property
    def odometry(self) -> float:
        """The speed the VESC reports (m/s): the actual speed through the configured gain."""
        return self.state.odometry

    def drive_target(self, speed: float) -> float:
        """The speed the VESC runs for a commanded ``speed``: within +/-max_speed, and a nonzero
        command below ``vesc_min_speed`` raised to it."""
        return clamp_command(speed, 0.0, self._drive)[0]

    def step(self, speed: float, steer: float, dt: float) -> None:
        """Drive ``dt`` s toward the commanded ``speed`` (m/s) and ``steer`` (rad)
        (``kinematics.real_drive_step``: clamp, rate limits, the car's departures, the exact
        arc)."""
        self.pose, self.state = real_drive_step(
            self.pose, self.state, (speed, steer), self._drive, self.real, dt
        )

    def base_link(self, rear_axle_offset: float = -0.158) -> Pose:
        """The ``base_link`` pose the car's pose topic reports: ``-rear_axle_offset`` m ahead of
        the rear axle."""
        return compose(self.pose, (-rear_axle_offset, 0.0, 0.0))


class StickyObject:
    """A box of ``size`` (length along its x, width) at ``pose`` (its centre), carried by the
    cars that push it (see the module). ``contact_tolerance``: m outside a face within which a
    bumper counts as touching it."""

    def __init__(
        self, size: Sequence[float], pose: Sequence[float], contact_tolerance: float = 0.01
    ) -> None:
        self.half = (0.5 * float(size[0]), 0.5 * float(size[1]))
        self.pose: Pose = (float(pose[0]), float(pose[1]), float(pose[2]))
        self.tolerance = contact_tolerance
        self._grips: dict[int, Pose] = {}  # car -> object pose in that car's rear-axle frame

    def touches(self, car_pose: Sequence[float], bumper_front: float) -> bool:
        """Whether the bumper (its middle, ``bumper_front`` m ahead of the rear axle) is on or
        within ``contact_tolerance`` of the box."""
        p = relative(self.pose, compose(car_pose, (bumper_front, 0.0, 0.0)))
        tol = self.tolerance
        return abs(p[0]) <= self.half[0] + tol and abs(p[1]) <= self.half[1] + tol

    @property
    def pushers(self) -> tuple[int, ...]:
        return tuple(sorted(self._grips))

    def update(self, cars: Sequence[tuple[int, Pose, float]], bumper_front: float) -> Pose:
        """Move the box for the cars' ``(id, rear-axle pose, speed m/s)`` now; returns its pose.

        A car grips the box when its bumper touches it while it drives forward and lets go when
        it stops or reverses; the box takes the mean of the poses its grips imply."""
        implied: list[Pose] = []
        for car, pose, speed in cars:
            if speed <= 1e-3:
                self._grips.pop(car, None)
                continue
            if car not in self._grips:
                if not self.touches(pose, bumper_front):
                    continue
                self._grips[car] = relative(pose, self.pose)
            implied.append(compose(pose, self._grips[car]))
        if implied:
            n = len(implied)
            x = sum(p[0] for p in implied) / n
            y = sum(p[1] for p in implied) / n
            th = math.atan2(
                sum(math.sin(p[2]) for p in implied), sum(math.cos(p[2]) for p in implied)
            )
            self.pose = (x, y, th)
        return self.pose
