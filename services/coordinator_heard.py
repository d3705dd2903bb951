"""What the coordinator has heard of the fleet's world: the lockstep tick intake.

The cars' and the object's latest measured states (world frame poses ``(x, y, theta)`` in m and
rad, sim time in s) and the simulator's clock, kept by the fleet link's worker thread under one
condition that the coordinator's collaborators share (:attr:`FleetHeard.cv`: notified whenever
anything arrives, or something must interrupt the main loop's wait for a tick); the main loop
takes the next tick and its :class:`Observation` from here.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.following import FollowCheck
from carpush_common.fleet.freshness import MemberRecord
from carpush_common.mission.params import Observation
from carpush_common.sim.lockstep import states_are_current
from services import transport
from services.fleet_link import FleetLink, Received

STRAGGLER_WAIT = 0.2  # s a tick waits for the states of its tick that precede it on the link


class FleetHeard:
    """The latest :class:`msg.CarState` of each of the ``n`` cars, :class:`msg.ObjectState` and
    :class:`msg.ClockTick` received through ``link``; the commands the real cars were sent
    (``following``, real cars only) and each state's sender in the member ``record``.
    ``real_world``: a car's state comes from its onboard adapter (``driver/<i>``), else from the
    simulator."""

    def __init__(
        self,
        link: FleetLink,
        n: int,
        real_world: bool,
        record: MemberRecord,
        following: FollowCheck | None,
    ) -> None:
        self.link = link
        self.fleet = link.fleet
        self.n = n
        self.real_world = real_world
        self.record = record
        self.following = following
        self.drops: transport.DropCounter = link.drops
        self.log: logging.Logger = link.log
        self.cv = threading.Condition()
        self.cars: dict[int, msg.CarState] = {}
        self.object: msg.ObjectState | None = None
        self.clock: msg.ClockTick | None = None

    def subscribe(self) -> None:
        """Hand every state, command (real cars) and clock tick of the fleet to this."""
        link = self.link
        link.subscribe(keys.car_state_all(self.fleet), self.on_car, capacity=32 * self.n)
        link.subscribe(keys.object_state(self.fleet), self.on_object, capacity=32)
        if self.following is not None:
            link.subscribe(keys.car_cmd_all(self.fleet), self.on_command, capacity=32 * self.n)
        link.subscribe(keys.clock(self.fleet), self.on_clock, capacity=32)

    # the fleet link's worker thread

    def on_car(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.CarState, rx.key, rx.payload)
        if m is None:
            return
        if keys.car_id_of(self.fleet, rx.key) != m.car or m.car >= self.n:
            self.drops.drop(rx.key, f"car id {m.car} does not match the key")
            return
        role = rx.role or (f"driver/{m.car}" if self.real_world else "sim")
        with self.cv:
            self.cars[m.car] = m
            if self.following is not None:
                self.following.measured(m.car, m.speed, rx.at)
            self.record.heard(role, rx.nonce, rx.at, m.lease_floor, m.wall, time.time())
            self.cv.notify_all()

    def on_command(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.CarCommand, rx.key, rx.payload)
        if m is None or self.following is None:
            return
        if keys.car_id_of(self.fleet, rx.key) != m.car or m.car >= self.n:
            self.drops.drop(rx.key, f"car id {m.car} does not match the key")
            return
        with self.cv:
            self.following.commanded(m.car, m.speed, rx.at)

    def on_object(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.ObjectState, rx.key, rx.payload)
        if m is not None:
            with self.cv:
                self.object = m
                self.cv.notify_all()

    def on_clock(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.ClockTick, rx.key, rx.payload)
        if m is not None:
            with self.cv:
                self.clock = m
                self.record.heard(rx.role or "sim", rx.nonce, rx.at)
                self.cv.notify_all()

    # the main loop

    def states_of_epoch(self, epoch: int) -> bool:
        """Whether the clock and every state are of the simulator's world ``epoch`` (hold
        :attr:`cv`)."""
        clock, obj = self.clock, self.object
        if clock is None or obj is None:
            return False
        ticks = [obj.tick] + [c.tick for c in self.cars.values()]
        return states_are_current(clock.epoch, clock.tick, epoch, ticks, self.n + 1)

    def next_tick(
        self, last_tick: int, timeout: float, interrupted: Callable[[], bool]
    ) -> msg.ClockTick | None:
        """The next clock tick after ``last_tick`` to handle (lockstep: every one; real time:
        the newest), waiting at most ``timeout`` s, less once ``interrupted()`` (called holding
        :attr:`cv`); None when there is none yet."""
        with self.cv:
            self.cv.wait_for(
                lambda: (self.clock is not None and self.clock.tick != last_tick) or interrupted(),
                timeout,
            )
            clock = self.clock
            if clock is None or clock.tick == last_tick:
                return None
            # states for this tick precede its clock tick on the same link; allow a straggler
            fresh = self.cv.wait_for(
                lambda: (
                    all(
                        (c := self.cars.get(i)) is not None and c.tick >= clock.tick
                        for i in range(self.n)
                    )
                    and self.object is not None
                    and self.object.tick >= clock.tick
                ),
                STRAGGLER_WAIT,
            )
            if not fresh and clock.mode == "lockstep":
                # a lockstep run is then no longer reproducible: say so
                self.log.warning("tick %d: not every state of this tick arrived", clock.tick)
            return clock

    def observation(self, clock: msg.ClockTick) -> Observation:
        """What the mission sees at ``clock``'s tick: every car's pose (n, 3) and speed (n,),
        the object's pose, and when each pose was measured (sim time, s)."""
        with self.cv:
            cars = [self.cars[i] for i in range(self.n)]
            obj = self.object
        if obj is None:
            raise CarpushError("no object state")
        return Observation(
            tick=clock.tick,
            t=clock.t,
            car_poses=np.array([c.pose for c in cars]),
            car_speeds=np.array([c.speed for c in cars]),
            object_pose=obj.pose,
            # stamps (a sender without them: the state's time, so a stream that stopped ages)
            car_pose_t=[c.t if c.pose_t is None else c.pose_t for c in cars],
            object_pose_t=obj.t if obj.pose_t is None else obj.pose_t,
        )
