"""The coordinator's safety thread: heartbeats, member losses, the e-stop and status re-publication.

Every ``SAFETY_PERIOD`` s (docs/safety.md; the rules in :mod:`carpush_common.fleet.safety`) a
round claims the fleet (leadership), takes the members' heartbeats that arrived, judges them
(:class:`MemberMonitor`: a member lost, two processes answering as one), and publishes what the
:class:`MissionBeacon` says is due: the mission's heartbeat (20 Hz), the release of an earlier
stop, the re-asserted emergency stop (every 0.2 s) and the last mission status (every 0.5 s).
A main loop that made no progress for ``main_loop_limit`` s gets no more heartbeats: a wedged
coordinator lets the leases lapse.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.freshness import describe_twins
from carpush_common.fleet.membership import Members
from carpush_common.fleet.safety import Due, Loss, MemberMonitor, MissionBeacon, SafetyParams
from services.coordinator_heard import FleetHeard
from services.fleet_link import Received

SAFETY_PERIOD = 0.01  # s between two rounds of the safety thread
URGENT = zenoh.Priority.INTERACTIVE_HIGH  # heartbeats and stops overtake references


@dataclass(frozen=True)
class GuardHooks:
    """What a round asks of its coordinator: ``lead(now)`` claims the fleet at ``now``
    (``time.monotonic()``, s) and says whether this coordinator leads; ``mission_in_hand()``
    whether it holds a mission (finished or not); ``republish_status()`` publishes the latest mission status again (none
    before the first)."""

    lead: Callable[[float], bool]
    mission_in_hand: Callable[[], bool]
    republish_status: Callable[[], None]


class FleetGuard:
    """The mission lease and the watch on the fleet's members, kept under ``heard.cv``.

    ``loss``: why the watched members failed the mission (None while none did);
    ``external_stop``: someone else's emergency stop for the live lease, and whether it was
    unverified (a stranger's). Both are taken by the main loop (:meth:`take_stop`)."""

    def __init__(
        self,
        heard: FleetHeard,
        members: Members,
        params: SafetyParams,
        hooks: GuardHooks,
        main_loop_limit: float,
    ) -> None:
        link = heard.link
        self.heard = heard
        self.cv = heard.cv
        self.fleet = link.fleet
        self.log = link.log
        self.drops = link.drops
        self.params = params
        self.hooks = hooks
        self.monitor = MemberMonitor(members.token_holders(), params)
        # each lease above every member's lease floor (record.above): ids grow whatever the
        # clock says; wall-clock milliseconds only spread them out
        self.beacon = MissionBeacon(int(time.time() * 1000) * 1000, params)
        self.loss: str | None = None
        self._losses: list[Loss] = []  # the members lost since the first loss of this mission
        self._losses_since: float | None = None
        self.external_stop: tuple[msg.EmergencyStop, bool] | None = None
        block = zenoh.CongestionControl.BLOCK
        self._pub_estop = link.publisher(
            keys.estop(self.fleet), congestion_control=block, priority=URGENT
        )
        self._pub_release = link.publisher(
            keys.estop_release(self.fleet), congestion_control=block, priority=URGENT
        )
        self._pub_heartbeat = link.publisher(keys.mission_heartbeat(self.fleet), priority=URGENT)
        n = heard.n
        # the members' heartbeats, judged by the safety thread (fleet_link: Polled)
        self._hb_status = link.channel(keys.car_status_all(self.fleet), capacity=32 * n)
        self._hb_state = (
            link.channel(keys.car_state_all(self.fleet), capacity=32 * n)
            if heard.real_world
            else None
        )
        link.subscribe(keys.estop(self.fleet), self.on_estop, capacity=32, open_to_strangers=True)
        # heartbeats are withheld once the main loop made no progress for this long (longer
        # than any planning it does mid-mission)
        self.main_loop_limit = main_loop_limit
        self.progress = time.monotonic()  # when the main loop last went round
        self._withheld = False
        self.late_rounds = 0
        self.stopping = threading.Event()  # set: the thread ends
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------------------------------
    # handlers (the fleet link's worker thread; liveliness on zenoh's)

    def on_liveliness(self, service: str, alive: bool) -> None:
        if service == "coordinator":
            return
        with self.cv:
            self.monitor.token(service, alive, time.monotonic())
            self.cv.notify_all()

    def on_estop(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.EmergencyStop, rx.key, rx.payload)
        if m is None or not m.engaged:
            return
        if rx.role == "coordinator" or (
            rx.role is None and not rx.stranger and m.source == "coordinator"
        ):
            return  # our own
        with self.cv:
            live = self.beacon.lease
            if m.lease and m.lease != live:
                stale = True
            else:
                stale = False
                self.external_stop = (m, rx.stranger)
                if not live:
                    # no mission to fail: hold the fleet stopped until the next one
                    self.beacon.engage(m.source, f"by {m.source}: {m.reason}", time.monotonic())
                self.cv.notify_all()
        if stale:
            self.log.info(
                "ignored an emergency stop from %s about lease %d, which is over: %s",
                m.source,
                m.lease,
                m.reason,
            )

    def _hear(self, now: float) -> None:
        """The members' heartbeats that arrived (taken from zenoh's buffers just before the
        monitor judges): a controller's status, an adapter's state. Without a secret the key
        stands for the sender. (The simulator or world bridge is watched by its token only: its
        stall moves nothing, the world or the clock stops with it.)"""
        record = self.heard.record
        for rx in self._hb_status.take(now):
            car = keys.car_id_of(self.fleet, rx.key)
            if car is not None:
                role = rx.role or f"car/{car}"
                self.monitor.heard(role, rx.at)
                st = self.drops.decode_payload(msg.CarStatus, rx.key, rx.payload)
                if st is not None:
                    record.heard(role, rx.nonce, rx.at, st.lease_floor, st.wall, time.time())
        if self._hb_state is not None:
            for rx in self._hb_state.take(now):
                car = keys.car_id_of(self.fleet, rx.key)
                if car is not None:
                    self.monitor.heard(rx.role or f"driver/{car}", rx.at)

    # ---------------------------------------------------------------------------------------
    # publishing

    def publish_due(self, due: Due) -> None:
        if due.kind == "beat" and due.beat is not None:
            b = due.beat
            self._pub_heartbeat.put(
                msg.MissionHeartbeat(
                    mission=b.mission, lease=b.lease, seq=b.seq, live=b.live, epochs=b.epochs
                ).encode()
            )
        elif due.kind == "release":
            self._pub_release.put(self._release_msg(due.lease).encode())
        elif due.kind == "estop":
            self._publish_estop(due.reason, due.lease)
        elif due.kind == "status":
            self.hooks.republish_status()

    def _publish_estop(self, reason: str, lease: int) -> None:
        clock = self.heard.clock
        self._pub_estop.put(
            msg.EmergencyStop(
                source="coordinator",
                reason=msg.clean_text(reason),
                t=clock.t if clock is not None else 0.0,
                lease=lease,
            ).encode()
        )

    def _release_msg(self, lease: int) -> msg.EmergencyStop:
        return msg.EmergencyStop(
            source="coordinator",
            reason=msg.clean_text(f"mission {self.beacon.mission} starts"),
            t=0.0,
            engaged=False,
            lease=lease,
            epochs=self.beacon.epochs,
        )

    # ---------------------------------------------------------------------------------------
    # the thread

    def round(self) -> None:
        """One round of the safety thread (every SAFETY_PERIOD s)."""
        now = time.monotonic()
        leading = self.hooks.lead(now)
        first = ""
        with self.cv:
            self._hear(now)
            losses = self.monitor.check(now) if self.monitor.watching else []
            twins = self.heard.record.twins(now) if self.monitor.watching else {}
            if twins and self.loss is None and self._losses_since is None:
                # two processes answer as one member (a second `carpush car --id 0`): the
                # commands of both reach the car; stop it now and name them
                first = self.loss = f"duplicate_member: {describe_twins(twins)}"
                self.beacon.engage("coordinator", first, now)
                self.cv.notify_all()
            if losses and self.loss is None:
                if self._losses_since is None:
                    # stop every car now; name the failure once the losses of the next
                    # loss_window are in (members that go at once: the link, not a car)
                    self._losses_since = now
                    first = "; ".join(loss.describe() for loss in losses)
                    self.beacon.engage("coordinator", f"member lost: {first}", now)
                self._losses += losses
            reason = ""
            if (
                self._losses_since is not None
                and self.loss is None
                and now - self._losses_since >= self.params.loss_window
            ):
                reason = self.loss = self.monitor.reason(self._losses, now)
                self.cv.notify_all()
            dues = self.beacon.due(now)
        stalled = self.hooks.mission_in_hand() and now - self.progress > self.main_loop_limit
        if stalled != self._withheld:
            self._withheld = stalled
            if stalled:
                self.log.error(
                    "main loop stalled for %.1f s: heartbeats withheld", self.main_loop_limit
                )
        if stalled:
            dues = [d for d in dues if d.kind != "beat"]
        if not leading:
            dues = []  # a standby sends nothing (a leader that stepped down: its stop went)
        if first:
            self.log.warning("stopping the fleet: %s", first)
        if reason:
            self.log.warning("the mission fails: %s", reason)
        for due in dues:
            self.publish_due(due)

    def _loop(self) -> None:
        last = time.monotonic()
        while not self.stopping.wait(SAFETY_PERIOD):
            now = time.monotonic()
            if now - last > self.params.coordinator_stall_margin / 2:
                # the heartbeats were late by as much: the process was starved (CPU, GIL)
                self.late_rounds += 1
                n = self.late_rounds
                if n <= 3 or (n & (n - 1)) == 0:
                    self.log.warning("safety thread ran %.3f s late (#%d)", now - last, n)
            last = now
            try:
                self.round()
            except zenoh.ZError as err:  # a closing session
                self.log.debug("safety round: %s", err)

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="safety", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self.stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    # ---------------------------------------------------------------------------------------
    # the main loop's part: a mission's lease from its start to its end

    def begin(
        self,
        mission: str,
        need: list[str],
        heard: list[str],
        above: int,
        epochs: tuple[tuple[str, bytes], ...],
    ) -> int:
        """Start ``mission``'s lease and watch the members it ``need``s (``heard``: those whose
        heartbeat it needs): the release of any earlier stop and the first heartbeat go out now.
        Returns the lease."""
        now = time.monotonic()
        with self.cv:
            lease, beat = self.beacon.start(mission, now, above, epochs)
            clock = self.heard.clock
            lockstep = clock is not None and clock.mode == "lockstep"
            p = self.params
            self.monitor.watch(
                need, heard, now, p.lost_after_lockstep if lockstep else p.lost_after
            )
            self.loss = None
            self._losses, self._losses_since = [], None
            self.external_stop = None
            if self.heard.following is not None:
                self.heard.following.reset()
        self._pub_release.put(self._release_msg(lease).encode())
        self.publish_due(Due("beat", beat))
        return lease

    def interrupting(self) -> bool:
        """Whether a loss or someone else's stop waits for the main loop (hold :attr:`cv`)."""
        return self.loss is not None or self.external_stop is not None

    def take_stop(self) -> tuple[str | None, tuple[msg.EmergencyStop, bool] | None]:
        """The members' loss and someone else's stop, if any; both are cleared."""
        with self.cv:
            loss, self.loss = self.loss, None
            stop, self.external_stop = self.external_stop, None
        return loss, stop

    def engage(self, reason: str, now: float) -> None:
        """Stop the fleet at ``now`` (``time.monotonic()``, s) for ``reason``: the beacon
        re-asserts it until the next mission's release."""
        with self.cv:
            lease = self.beacon.lease
            self.beacon.engage("coordinator", reason, now)
        self._publish_estop(reason, lease)

    def finish(self, now: float) -> dict[str, float]:
        """End the mission's lease; the longest silence (s) of each member it watched."""
        with self.cv:
            self.beacon.finish(now)
            silences = dict(self.monitor.longest_silence)
            self.monitor.unwatch()
        return silences

    def step_down(self, loss: str, running: Callable[[], bool]) -> None:
        """Another coordinator leads too: fail the mission in hand (``running()``, asked
        holding :attr:`cv`) with ``loss`` and stop the fleet under a live lease."""
        with self.cv:
            live = self.beacon.lease
            if self.loss is None and running():
                self.loss = loss
                self.cv.notify_all()
        if live:
            self.publish_due(Due("estop", reason="coordinator stepped down", lease=live))
