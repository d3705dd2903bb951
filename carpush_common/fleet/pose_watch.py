"""Stale and contradicted poses: when the fleet must hold, and when it must stop.

Every measured pose carries its stamp (``CarState.pose_t``, ``ObjectState.pose_t``: the fleet time
it was measured), so a consumer tells a pose stream that paused or froze (motion capture lost
while car and adapter stay alive) from a silent member, by the pose's own age, not by who is
still talking:

- :func:`stale_poses`: the poses older than ``stale_after`` (the object, car i). A car holds
  (zero speed) while any pose it drives by is stale; the coordinator holds the mission (its
  status says ``holding: object pose stale``) and fails it after ``stale_limit`` s of staleness,
  long enough to ride out the 3.4-6.4 s pauses measured with real MuSHR cars (issue 18).
- :class:`PoseGate`: an innovation gate on consecutive measurements of each body. A body cannot
  move farther than ``max_speed`` times the time between its stamps; a measurement that does
  (by more than ``jump_gate`` m or ``heading_gate`` rad) jumped, and two cars each measured where
  the other was swapped identities. Either stops the fleet, naming the car.

Times in s (fleet time: sim time in simulation), poses ``(x m, y m, theta rad)``. Pure: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from carpush_common.params import ParamSet, param
from carpush_common.se2 import wrap_angle

OBJECT = "object"  # the name of the object's pose (cars are "car <i>")


@dataclass(frozen=True)
class PoseWatchParams(ParamSet):
    """How the fleet reacts to stale and contradicted poses (``carpush_common.fleet.pose_watch``)."""

    # s: a pose this old is stale and every car holds. Above the oldest a healthy stream
    # delivers (vision: 0.05 s latency + a 30 Hz period + a lost sample is about 0.12 s) and
    # small enough that a car is told to stop within 0.3 s of its pose going stale
    stale_after: float = param(0.15, gt=0.0, le=60.0)
    # s of stale poses after which the mission fails (the lab's pauses lasted up to 6.4 s)
    stale_limit: float = param(10.0, gt=0.0, le=3600.0)
    # m: when poses return, the mission continues as planned if the object is within this of
    # where it was when they went stale; farther, the push is re-planned from its measured pose
    resume_tolerance: float = param(0.05, gt=0.0)
    # s: a car that held this long for a stale pose waits for the coordinator's new reference
    # before it drives again (the old one ran on in time meanwhile)
    resume_hold: float = param(0.5, ge=0.0)
    # m/s and rad/s: the fastest a body can move between two of its measurements
    max_speed: float = param(1.0, gt=0.0)
    max_turn: float = param(3.0, gt=0.0)
    # m and rad beyond that: the measurement jumped
    jump_gate: float = param(0.15, gt=0.0)
    heading_gate: float = param(0.6, gt=0.0)


def car_name(car: int) -> str:
    return f"car {car}"


def pose_age(t: float, pose_t: float | None) -> float:
    """Age (s) at fleet time ``t`` of a pose stamped ``pose_t`` (None: measured at ``t``)."""
    return 0.0 if pose_t is None else max(0.0, t - pose_t)


def stale_poses(
    car_ages: Sequence[float], object_age: float | None, params: PoseWatchParams
) -> tuple[str, ...]:
    """The names of the stale poses: ``"object"`` first, then ``"car <i>"`` in id order.
    ``car_ages[i]``: car i's pose age (s); ``object_age`` None when the object is not watched."""
    out = [OBJECT] if object_age is not None and object_age > params.stale_after else []
    out += [car_name(i) for i, a in enumerate(car_ages) if a > params.stale_after]
    return tuple(out)


def describe_stale(names: Sequence[str]) -> str:
    """``("object",)`` -> "object pose stale"; two or more -> "object and car 1 poses stale"."""
    if len(names) == 1:
        return f"{names[0]} pose stale"
    return f"{', '.join(names[:-1])} and {names[-1]} poses stale"


@dataclass(frozen=True)
class GateFault:
    """A contradicted pose: ``kind`` "jump" or "swap", the ``bodies`` it names and why."""

    kind: str
    bodies: tuple[str, ...]
    detail: str

    def describe(self) -> str:
        """The mission's failure reason, e.g. "pose_jump: car 1 pose jumped 0.42 m ..."."""
        return f"pose_{self.kind}: {self.detail}"


class PoseGate:
    """The innovation gate over every body's consecutive measurements (module docstring). Call
    :meth:`check` with each instant's poses and stamps; a body whose stamp did not advance is not
    judged (a held sample). After a fault it judges afresh from the next measurements."""

    def __init__(self, params: PoseWatchParams | None = None) -> None:
        self.params = params or PoseWatchParams()
        self._last: dict[str, tuple[float, tuple[float, float, float]]] = {}

    def reset(self) -> None:
        self._last.clear()

    def check(
        self,
        car_poses: Sequence[Sequence[float]],
        car_stamps: Sequence[float],
        object_pose: Sequence[float] | None = None,
        object_stamp: float | None = None,
    ) -> GateFault | None:
        """The first contradiction among these measurements (cars ``(N, 3)`` with stamps
        ``(N,)`` s; the object's when given), None when every new one is plausible."""
        if len(car_poses) != len(car_stamps):
            raise ValueError(f"{len(car_poses)} car poses but {len(car_stamps)} stamps")
        bodies = [(car_name(i), tuple(car_poses[i]), car_stamps[i]) for i in range(len(car_poses))]
        if object_pose is not None and object_stamp is not None:
            bodies.append((OBJECT, tuple(object_pose), object_stamp))
        jumped: dict[str, tuple[float, float, float]] = {}
        previous = dict(self._last)
        detail: dict[str, str] = {}
        for name, pose, stamp in bodies:
            last = self._last.get(name)
            if last is not None and stamp <= last[0]:
                continue
            p3 = (float(pose[0]), float(pose[1]), float(pose[2]))
            self._last[name] = (float(stamp), p3)
            if last is None:
                continue
            why = self._implausible(last, (float(stamp), p3))
            if why:
                jumped[name] = p3
                detail[name] = why
        if not jumped:
            return None
        self._last.clear()
        cars = [n for n in jumped if n != OBJECT]
        for a_i, a in enumerate(cars):
            for b in cars[a_i + 1 :]:
                pa, pb = previous[a], previous[b]
                if not self._implausible(pb, (pb[0], jumped[a])) and not self._implausible(
                    pa, (pa[0], jumped[b])
                ):
                    return GateFault(
                        "swap",
                        (a, b),
                        f"{a} and {b} swapped identities (each measured where the other was)",
                    )
        name = next(iter(jumped))
        return GateFault("jump", (name,), f"{name} pose {detail[name]}")

    def _implausible(
        self, last: tuple[float, tuple[float, float, float]], new: tuple[float, tuple[float, ...]]
    ) -> str:
        """Why ``new`` (stamp, pose) cannot follow ``last``; "" when it can."""
        p = self.params
        dt = max(new[0] - last[0], 0.0)
        moved = math.dist(last[1][:2], new[1][:2])
        allowed = p.jump_gate + p.max_speed * dt
        if moved > allowed:
            return f"jumped {moved:.3f} m in {dt:.3f} s (at most {allowed:.3f} m)"
        turned = abs(wrap_angle(new[1][2] - last[1][2]))
        allowed_turn = p.heading_gate + p.max_turn * dt
        if turned > allowed_turn:
            return f"turned {turned:.3f} rad in {dt:.3f} s (at most {allowed_turn:.3f} rad)"
        return ""
