"""Does each car follow its commands? Commanded against measured speed, over a window.

On a real car something outside carpush can hold the car while its controller keeps commanding
motion: the operator lets go of the joystick's deadman (MuSHR's joy_teleop then sends zeros on the
mux's teleop input, which outranks navigation), a safety node, a dead motor, a wheel off the
ground the other way round. The adapter cannot see it (its commands are sent, only not obeyed);
the other cars would push alone. The rule here is fed the commands each car's controller sent
and the speeds each car reported, both stamped on the receiver's monotonic clock, and names the
first car that did not follow for :attr:`FollowParams.hold` seconds.

A car *disagrees* at a measured sample when the latest command (at most ``command_age`` s old)
asks for ``|speed| >= min_command`` and the measured speed along the commanded direction is below
``ratio * |commanded|`` (standing still, far too slow, or the wrong way). Any agreeing sample, a
command below ``min_command`` or no fresh command ends the disagreement. A car not following is
one whose disagreement has lasted ``hold`` seconds: long enough for a car at rest to reach a
quarter of a commanded 0.3 m/s (2.5 m/s^2: 0.03 s) plus the state's latency (one 0.05 s tick
and the link), short enough that the team stops within 0.5 s of the car that stopped. Until a car
has first followed a command since the last reset its disagreement may last ``start_hold``
instead: a start from rest waits on the breakaway, on the first commands through the link, and on
a loaded machine's scheduling, which once stretched a start past 0.15 s of the coordinator's clock.
Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from carpush_common.params import ParamSet, param


@dataclass(frozen=True)
class FollowParams(ParamSet):
    """Thresholds of the rule (speeds in m/s, times in s of the receiver's monotonic clock)."""

    min_command: float = param(0.15, gt=0.0)  # commands slower than this are not judged
    ratio: float = param(0.25, gt=0.0, le=1.0)  # measured below ratio x commanded: disagrees
    hold: float = param(0.15, gt=0.0)  # disagreement this long: the car does not follow
    start_hold: float = param(0.5, gt=0.0)  # the same before the car first followed a command
    command_age: float = param(0.3, gt=0.0)  # an older command counts as none (watchdog: 0.2 s)


@dataclass
class _Car:
    command: float = 0.0
    command_at: float = -math.inf
    measured: float = 0.0
    since: float | None = None  # start of the current disagreement
    started: bool = False  # followed a command (at least min_command) since the reset
    longest: float = 0.0  # the longest disagreement seen (s): the margin to ``hold``


class FollowCheck:
    """The rule for ``n`` cars (ids ``0..n-1``); see the module docstring."""

    def __init__(self, n: int, params: FollowParams | None = None) -> None:
        self.params = params if params is not None else FollowParams()
        self._cars = [_Car() for _ in range(n)]

    def reset(self) -> None:
        """Forget everything (a new mission)."""
        self._cars = [_Car() for _ in self._cars]

    def commanded(self, car: int, speed: float, at: float) -> None:
        """Car ``car``'s controller commanded ``speed`` (m/s, signed) at ``at`` (s)."""
        if 0 <= car < len(self._cars) and math.isfinite(speed):
            c = self._cars[car]
            c.command, c.command_at = speed, at

    def measured(self, car: int, speed: float, at: float) -> None:
        """Car ``car`` reported ``speed`` (m/s, signed, rear axle) at ``at`` (s)."""
        if not (0 <= car < len(self._cars) and math.isfinite(speed)):
            return
        p, c = self.params, self._cars[car]
        c.measured = speed
        cmd = c.command if at - c.command_at <= p.command_age else 0.0
        along = speed if cmd >= 0.0 else -speed
        if abs(cmd) >= p.min_command and along < p.ratio * abs(cmd):
            if c.since is None:
                c.since = at
            c.longest = max(c.longest, at - c.since)
        else:
            c.since = None
            c.started = c.started or abs(cmd) >= p.min_command

    def longest(self) -> list[float]:
        """Per car, the longest disagreement (s) since the last :meth:`reset`, measured between
        samples (how close a following car came to ``hold``)."""
        return [c.longest for c in self._cars]

    def verdict(self, now: float) -> str | None:
        """``car_not_following: car/I ...`` for the first car not following at ``now``, or
        None when every car follows."""
        for i, c in enumerate(self._cars):
            hold = self.params.hold if c.started else self.params.start_hold
            if c.since is not None and now - c.since >= hold:
                return (
                    f"car_not_following: car/{i} commanded {c.command:.2f} m/s for "
                    f"{now - c.since:.2f} s but measured {c.measured:.2f} m/s (held by something "
                    f"outside carpush: the joystick's deadman, a safety input, the motor)"
                )
        return None
