"""The simulator's command gate as pure objects: which command each car drives at a step
(``services/sim_service.py`` is the shell; ``now`` is ``time.monotonic()`` s).

- :class:`CommandGate`: the latest command of each car. In lockstep a command counts only for
  the tick it answers; in real time while it is younger than the watchdog. Commands are clipped
  to the car's limits; every car drives zero while the drive gate (mission lease, e-stop) says no.
- :class:`SettleRule`: after a stop (e-stop or no live lease), a lockstep simulator keeps stepping
  with zero commands until every car is at rest, for at most ``limit`` s of sim time, then idles
  (its cars could otherwise freeze mid-motion, or, never settling, step at full speed for ever).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

from carpush_common.config import CarModel
from carpush_common.errors import SimulationError

STOPPED_SPEED = 0.02  # m/s: below this every car counts as at rest after a stop
SETTLE_LIMIT_S = 10.0  # s of sim time a lockstep sim steps on its own after a stop, at most


@dataclass(frozen=True)
class Latest:
    """A car's latest command: the tick it answers, speed (m/s), steering (rad), and when it
    arrived (monotonic s)."""

    tick: int
    speed: float
    steer: float
    received: float


@dataclass(frozen=True)
class StepCount:
    """What one step's command collection saw: live cars that answered this tick in time
    (``on_time``) or not (``missed``), and cars driven at zero for want of a fresh command
    (``stale``)."""

    on_time: int = 0
    missed: int = 0
    stale: int = 0


class CommandGate:
    """Commands of ``n`` cars with limits ``car``; real time: ``watchdog`` s of freshness."""

    def __init__(self, n: int, car: CarModel, watchdog: float) -> None:
        if n < 1 or not watchdog > 0.0:
            raise SimulationError(f"a gate needs cars and a positive watchdog, got {n}, {watchdog}")
        self.n = n
        self.car = car
        self.watchdog = watchdog
        self._latest: dict[int, Latest] = {}

    def command(self, car: int, tick: int, speed: float, steer: float, now: float) -> None:
        if not 0 <= car < self.n:
            raise SimulationError(f"no car {car} in a fleet of {self.n}")
        self._latest[car] = Latest(tick, speed, steer, now)

    def clear(self) -> None:
        self._latest.clear()

    def latest(self, car: int) -> Latest | None:
        return self._latest.get(car)

    def late(self, tick: int, live: Iterable[int]) -> list[int]:
        """The live cars without a command for ``tick``."""
        return [i for i in live if (c := self._latest.get(i)) is None or c.tick != tick]

    def answered(self, tick: int, live: Iterable[int]) -> bool:
        return not self.late(tick, live)

    def commands(
        self, tick: int, now: float, live: Iterable[int], drive: bool, lockstep: bool
    ) -> tuple[NDArray[np.float64], StepCount]:
        """(N, 2) rows (speed, steer) to apply at the step from ``tick`` and what was seen.

        ``drive`` False (e-stop latched, no live mission lease): every row is zero and nothing
        is counted. Otherwise a car's command applies when fresh (lockstep: it answers ``tick``;
        real time: it is at most ``watchdog`` s old), clipped to the car's limits, else zero."""
        cmds = np.zeros((self.n, 2))
        if not drive:
            return cmds, StepCount()
        live_set = set(live)
        on_time = missed = stale = 0
        car = self.car
        for i in range(self.n):
            c = self._latest.get(i)
            fresh = c is not None and (
                c.tick == tick if lockstep else now - c.received <= self.watchdog
            )
            if c is not None and fresh:
                cmds[i] = (
                    np.clip(c.speed, -car.max_speed, car.max_speed),
                    np.clip(c.steer, -car.max_steer, car.max_steer),
                )
            else:
                stale += 1
            if i in live_set:
                if c is not None and c.tick == tick:
                    on_time += 1
                else:
                    missed += 1
        return cmds, StepCount(on_time, missed, stale)


SettleDecision = Literal["run", "settle", "idle"]
SETTLE_DECISIONS: tuple[SettleDecision, ...] = get_args(SettleDecision)


class SettleRule:
    """Whether a lockstep simulator steps on its own after a stop (module docstring)."""

    def __init__(self, limit: float = SETTLE_LIMIT_S, at_rest: float = STOPPED_SPEED) -> None:
        self.limit = limit
        self.at_rest = at_rest
        self._since: float | None = None  # sim time the current stop was first seen
        self.gave_up = False  # the cars did not come to rest within ``limit`` of the stop

    def decide(self, stopped: bool, sim_time: float, speeds: Iterable[float]) -> SettleDecision:
        """One of :data:`SETTLE_DECISIONS`: "run" (no stop: step on acknowledged ticks),
        "settle" (step once with zero commands) or "idle" (wait)."""
        if not stopped:
            self._since, self.gave_up = None, False
            return "run"
        if self._since is None:
            self._since = sim_time
        moving = any(abs(v) >= self.at_rest for v in speeds)
        if moving and sim_time - self._since < self.limit:
            return "settle"
        if moving:
            self.gave_up = True
        return "idle"


def states_are_current(
    clock_epoch: int, clock_tick: int, epoch: int, state_ticks: Iterable[int], n_states: int
) -> bool:
    """Are the latest states (their ticks ``state_ticks``, ``n_states`` expected: the object's
    and every car's) from the simulator's ``epoch`` (its resets so far) or later, given its clock
    at ``clock_epoch`` / ``clock_tick``? Ticks restart at a reset, so a state whose tick is past
    the clock's is from before it: a trial ended by a stop leaves its last states behind, and the
    next mission must not plan from them."""
    ticks = list(state_ticks)
    return clock_epoch >= epoch and len(ticks) == n_states and all(t <= clock_tick for t in ticks)
