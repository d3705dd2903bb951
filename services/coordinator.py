"""``carpush coordinator SCENARIO.toml``: plans and runs missions for the fleet.

Accepts a mission by a Zenoh query on ``carpush/<fleet>/mission`` (a MissionRequest; the reply
is a MissionStatus, "accepted" or "failed" with the reason), plans it from the object's measured
pose (planner and allocation), and runs it with :class:`carpush_common.mission.legs.Mission`: position
the cars, push, reposition with CL-CBS when the contacts change, done or failed. It streams the
references to the cars, publishes the mission status, and in lockstep acknowledges every tick
(the simulator only steps after the ack).

Safety (docs/safety.md, pure rules in :mod:`carpush_common.fleet.safety`): while a mission runs a
second thread sends its heartbeat (20 Hz, naming the mission's lease; every car, adapter and the
simulator stops within 0.3 s of the last one), re-asserts the fleet's emergency stop every 0.2 s
once it is engaged, and re-publishes a finished mission's status every 0.5 s (also the reply to
a query on ``mission/status``). It refuses a mission unless the simulator and every car (and on
a real fleet every adapter) hold their liveliness tokens and every car controller (adapter) is
heard; a member whose token disappears or whose heartbeat (a car's status, an adapter's state)
stops for 0.25 s stops the whole fleet at once (emergency stop) and fails the mission, with
"link_lost" when every member went at once. Only the fleet's declared members count: anything
else, and anything malformed, is logged with its key, counted and dropped.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from carpush_common.config import Scenario, load_scenario
from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.following import FollowCheck
from carpush_common.fleet.freshness import (
    CLOCK_SKEW_WARN,
    LeaderParams,
    Leadership,
    MemberRecord,
    Standing,
    describe_offsets,
    describe_twins,
)
from carpush_common.fleet.intake import Intake, IntakeParams, TokenBucket
from carpush_common.fleet.membership import Members, Verdict
from carpush_common.fleet.safety import Due, Loss, MemberMonitor, MissionBeacon, SafetyParams
from carpush_common.mission.acceptance import MissionPlanner, make_repositioner
from carpush_common.mission.estimation import EstimatorParams
from carpush_common.mission.legs import Mission
from carpush_common.mission.params import MissionParams, Observation
from carpush_common.mission.record import Transition, aborted_by_restart, utc_text
from carpush_common.planning.plan import Plan
from carpush_common.sim.lockstep import states_are_current
from services import flags, transport
from services.flags import add_membership_args, add_sensing_args
from services.fleet_link import FleetLink, Received, member_settings
from services.mission_store import MissionStore, StoreError, default_path
from services.service_main import serve
from services.sim_service import sensing_from_args

STATUS_EVERY = 0.5  # s of sim time between periodic status messages
SAFETY_PERIOD = 0.01  # s between two rounds of the safety thread
MEMBER_WAIT = 2.0  # s a mission request waits for every member to be heard before refusing
URGENT = zenoh.Priority.INTERACTIVE_HIGH  # heartbeats and stops overtake references
STRANGER_REPLIES = (20.0, 20)  # refusals/s and burst answered to strangers; the rest unanswered
MAX_REQUEST_BYTES = 4096  # a MissionRequest is about 100 B


def _make_plan(scenario: Scenario) -> Plan:
    from carpush_common.planning.pipeline import make_plan  # imported by the warm-up: a fast start

    return make_plan(scenario)


@dataclass(frozen=True, kw_only=True)
class CoordinatorOptions:
    """How one coordinator runs (``carpush coordinator``'s flags): its mission parameters,
    ``feedback`` by default, CL-CBS's time limit (s), ``real_world`` (a real fleet: adapters are
    members), the fleet's secret, safety margins, leadership timing and durable mission record."""

    fleet: str
    scenario: Scenario
    params: MissionParams
    feedback: bool
    clcbs_time_limit: float = 10.0
    real_world: bool = False
    secret: bytes | None = None
    safety: SafetyParams | None = None
    leader: LeaderParams | None = None
    store: MissionStore | None = None


class CoordinatorService:
    def __init__(
        self, session: zenoh.Session, options: CoordinatorOptions, log: logging.Logger
    ) -> None:
        self.options = o = options
        self.session = session
        self.fleet = o.fleet
        self.scenario = o.scenario
        self.n = o.scenario.robots.count
        self.params = o.params
        self.feedback_default = o.feedback
        self.real_world = o.real_world
        self.safety = o.safety if o.safety is not None else SafetyParams()
        self.log = log
        self.drops = transport.DropCounter(log)
        self._cv = threading.Condition()
        self._cars: dict[int, msg.CarState] = {}
        self._object: msg.ObjectState | None = None
        self._clock: msg.ClockTick | None = None
        self._loss: str | None = None  # why the watched members failed the mission
        self._losses: list[Loss] = []  # the members lost since the first loss of this mission
        self._losses_since: float | None = None
        self._external_stop: tuple[msg.EmergencyStop, bool] | None = None  # (stop, unverified)
        self.mission: Mission | None = None
        self._last_tick = -1
        self._last_status_t = -1e9
        self._last_state = ""
        self._regrasps_logged = 0  # of the mission's re-grasps, those logged
        self._last_holding = ""
        self._planned_sent = False
        self._last_status = b""  # the latest status published (the reply on mission/status)
        self.reposition = make_repositioner(o.scenario, o.clcbs_time_limit)
        self.planner = MissionPlanner(o.scenario, _make_plan)
        # held by the planner's warm-up, then by each mission's planning
        self._plan_lock = threading.Lock()
        self.warm_s: float | None = None  # how long the warm-up took (s), once done
        self.members = Members(self.n, drivers=o.real_world)
        self.monitor = MemberMonitor(self.members.token_holders(), self.safety)
        # real cars can be held by something outside carpush (the joystick's deadman):
        # commanded against measured speed (carpush_common/fleet/following.py)
        self.following = FollowCheck(self.n) if o.real_world else None
        # each lease above every member's lease floor (record.above): ids grow whatever the
        # clock says; wall-clock milliseconds only spread them out
        self.beacon = MissionBeacon(int(time.time() * 1000) * 1000, self.safety)
        self.record = MemberRecord(self.members)
        self.link = FleetLink(
            session, o.fleet, "coordinator", o.secret, self.members, log, self.drops
        )
        link = self.link
        self.watch = transport.LivelinessWatch(
            session, o.fleet, self._on_liveliness, self.members, link.strangers
        )
        block = zenoh.CongestionControl.BLOCK
        self._pub_ref = [
            link.publisher(keys.car_reference(o.fleet, i), congestion_control=block)
            for i in range(self.n)
        ]
        self._pub_ack = link.publisher(keys.clock_ack(o.fleet), congestion_control=block)
        self._pub_status = link.publisher(keys.mission_status(o.fleet))
        self._pub_estop = link.publisher(
            keys.estop(o.fleet), congestion_control=block, priority=URGENT
        )
        self._pub_release = link.publisher(
            keys.estop_release(o.fleet), congestion_control=block, priority=URGENT
        )
        self._pub_heartbeat = link.publisher(keys.mission_heartbeat(o.fleet), priority=URGENT)
        link.subscribe(keys.car_state_all(o.fleet), self._on_car, capacity=32 * self.n)
        link.subscribe(keys.object_state(o.fleet), self._on_object, capacity=32)
        if self.following is not None:
            link.subscribe(keys.car_cmd_all(o.fleet), self._on_command, capacity=32 * self.n)
        link.subscribe(keys.clock(o.fleet), self._on_clock, capacity=32)
        # the members' heartbeats, judged by the safety thread (fleet_link: Polled)
        self._hb_status = link.channel(keys.car_status_all(o.fleet), capacity=32 * self.n)
        self._hb_state = (
            link.channel(keys.car_state_all(o.fleet), capacity=32 * self.n)
            if o.real_world
            else None
        )
        link.subscribe(keys.estop(o.fleet), self._on_estop, capacity=32, open_to_strangers=True)
        # one coordinator per fleet: it answers missions, holds the coordinator's token and
        # sends anything only while it leads; until then it stands by (and says so)
        self.epoch = link.epoch or os.urandom(8)
        self.leadership = Leadership(self.epoch, time.monotonic(), o.leader or LeaderParams())
        self._standing = Standing(False)
        self._claimed_at = -1e9
        self._pub_claim = link.publisher(keys.coordinator_leader(o.fleet), priority=URGENT)
        link.subscribe(keys.coordinator_leader(o.fleet), self._on_claim, capacity=32)
        link.start()
        self._mission_q: Any = None
        self._status_q: Any = None
        self._token: Any = None
        self.log.info(
            "coordinator %s: listening %.1f s for another coordinator of fleet %s",
            self.epoch.hex()[:8],
            self.leadership.params.wait,
            o.fleet,
        )
        # queries are judged on zenoh's thread and never block it (a full channel would hold
        # back every sample behind it, the members' heartbeats too): refused at once, or queued
        # per sender (carpush_common.fleet.intake) for the main loop
        now = time.monotonic()
        self.intake: Intake[tuple[zenoh.Query, msg.MissionRequest]] = Intake(IntakeParams())
        self._intake_lock = threading.Lock()
        self._stranger_replies = TokenBucket(*STRANGER_REPLIES, now)
        self._status_replies = Intake[None](IntakeParams(rate=20.0, burst=20, queue=1))
        self.unanswered = 0  # queries left without a reply (a stranger's flood)
        self.refusals = transport.DropCounter(log, "mission request refused on arrival")
        self._safety_stop = threading.Event()
        self._safety_thread: threading.Thread | None = None
        # heartbeats are withheld once the main loop made no progress for this long (longer
        # than any planning it does mid-mission): a wedged coordinator lets the leases lapse
        self.main_loop_limit = o.clcbs_time_limit + 5.0
        self.member_wait = MEMBER_WAIT
        # the durable mission record: a mission the previous coordinator left unfinished
        # failed with it (carpush_common.mission.record)
        self.store = o.store
        self.incarnation = f"pid {os.getpid()} started {utc_text(time.time())}"
        self.store_errors = 0
        self._recorded: tuple[str, str] = ("", "")
        self._prior: Transition | None = None
        if o.store is not None:
            last = o.store.last()
            aborted = aborted_by_restart(last, time.time(), self.incarnation)
            if aborted is not None:
                log.warning("mission %s: %s", aborted.mission, aborted.reason)
                self._record(aborted)
            self._prior = aborted or last
        self._progress = time.monotonic()
        self._withheld = False
        self.late_rounds = 0

    # ---------------------------------------------------------------------------------------
    # handlers (the fleet link's worker thread; liveliness on zenoh's)

    def _on_claim(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.LeaderClaim, rx.key, rx.payload)
        if m is None:
            return
        if rx.nonce and m.epoch != rx.nonce:
            self.drops.drop(rx.key, "a claim naming another incarnation than its seal's")
            return
        with self._cv:
            self.leadership.heard(m.epoch, m.leading, rx.at)

    def _lead(self, now: float) -> None:
        """Claim the fleet, say whether this coordinator leads; declare or withdraw what only
        the leader has (the mission queryables, the coordinator's token)."""
        with self._cv:
            standing = self.leadership.standing(now)
            lease = self.beacon.last_lease
        if now - self._claimed_at >= self.leadership.params.period:
            self._claimed_at = now
            claim = msg.LeaderClaim(epoch=self.epoch, leading=standing.leading, lease=lease)
            self._pub_claim.put(claim.encode())
        if standing == self._standing:
            return
        was = self._standing
        if standing.leading:
            # `leading` turns true only once the leader's queryables and token are declared
            self.log.info("coordinator %s leads fleet %s", self.epoch.hex()[:8], self.fleet)
            # queries are judged on zenoh's thread, never blocking it (carpush_common.fleet.intake)
            self._status_q = self.session.declare_queryable(
                keys.mission_status(self.fleet), self._on_status_query
            )
            self._mission_q = self.session.declare_queryable(
                keys.mission(self.fleet), self._on_mission_query
            )
            self._token = self.session.liveliness().declare_token(
                keys.alive_coordinator(self.fleet)
            )
            self._standing = standing
            return
        self._standing = standing
        self.log.warning(
            "coordinator %s stands by: %s%s; it answers no mission and sends nothing",
            self.epoch.hex()[:8],
            standing.why,
            f" ({standing.leader.hex()[:8]})" if standing.leader else "",
        )
        if was.leading:
            # two led at once (a partition healed): this one gives up; its mission stops
            with self._cv:
                live = self.beacon.lease
                if self._loss is None and self.mission is not None and not self.mission.finished:
                    self._loss = (
                        f"coordinator_conflict: coordinator {standing.leader.hex()[:8]} leads "
                        f"fleet {self.fleet} too; this one ({self.epoch.hex()[:8]}) stepped down"
                    )
                    self._cv.notify_all()
            if live:
                self._publish_due(Due("estop", reason="coordinator stepped down", lease=live))
            for q in (self._mission_q, self._status_q, self._token):
                if q is not None:
                    q.undeclare()
            self._mission_q = self._status_q = self._token = None

    @property
    def leading(self) -> bool:
        return self._standing.leading

    def _on_liveliness(self, service: str, alive: bool) -> None:
        if service == "coordinator":
            return
        with self._cv:
            self.monitor.token(service, alive, time.monotonic())
            self._cv.notify_all()

    def _on_car(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.CarState, rx.key, rx.payload)
        if m is None:
            return
        if keys.car_id_of(self.fleet, rx.key) != m.car or m.car >= self.n:
            self.drops.drop(rx.key, f"car id {m.car} does not match the key")
            return
        role = rx.role or (f"driver/{m.car}" if self.real_world else "sim")
        with self._cv:
            self._cars[m.car] = m
            if self.following is not None:
                self.following.measured(m.car, m.speed, rx.at)
            self.record.heard(role, rx.nonce, rx.at, m.lease_floor, m.wall, time.time())
            self._cv.notify_all()

    def _on_command(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.CarCommand, rx.key, rx.payload)
        if m is None or self.following is None:
            return
        if keys.car_id_of(self.fleet, rx.key) != m.car or m.car >= self.n:
            self.drops.drop(rx.key, f"car id {m.car} does not match the key")
            return
        with self._cv:
            self.following.commanded(m.car, m.speed, rx.at)

    def _on_object(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.ObjectState, rx.key, rx.payload)
        if m is not None:
            with self._cv:
                self._object = m
                self._cv.notify_all()

    def _states_of_epoch(self, epoch: int) -> bool:
        clock, obj = self._clock, self._object
        if clock is None or obj is None:
            return False
        ticks = [obj.tick] + [c.tick for c in self._cars.values()]
        return states_are_current(clock.epoch, clock.tick, epoch, ticks, self.n + 1)

    def _on_clock(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.ClockTick, rx.key, rx.payload)
        if m is not None:
            with self._cv:
                self._clock = m
                self.record.heard(rx.role or "sim", rx.nonce, rx.at)
                self._cv.notify_all()

    def _hear(self, now: float) -> None:
        """The members' heartbeats that arrived (taken from zenoh's buffers just before the
        monitor judges): a controller's status, an adapter's state. Without a secret the key
        stands for the sender. (The simulator or world bridge is watched by its token only: its
        stall moves nothing, the world or the clock stops with it.)"""
        for rx in self._hb_status.take(now):
            car = keys.car_id_of(self.fleet, rx.key)
            if car is not None:
                role = rx.role or f"car/{car}"
                self.monitor.heard(role, rx.at)
                st = self.drops.decode_payload(msg.CarStatus, rx.key, rx.payload)
                if st is not None:
                    self.record.heard(role, rx.nonce, rx.at, st.lease_floor, st.wall, time.time())
        if self._hb_state is not None:
            for rx in self._hb_state.take(now):
                car = keys.car_id_of(self.fleet, rx.key)
                if car is not None:
                    self.monitor.heard(rx.role or f"driver/{car}", rx.at)

    def _on_estop(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.EmergencyStop, rx.key, rx.payload)
        if m is None or not m.engaged:
            return
        if rx.role == "coordinator" or (
            rx.role is None and not rx.stranger and m.source == "coordinator"
        ):
            return  # our own
        with self._cv:
            live = self.beacon.lease
            if m.lease and m.lease != live:
                stale = True
            else:
                stale = False
                self._external_stop = (m, rx.stranger)
                if not live:
                    # no mission to fail: hold the fleet stopped until the next one
                    self.beacon.engage(m.source, f"by {m.source}: {m.reason}", time.monotonic())
                self._cv.notify_all()
        if stale:
            self.log.info(
                "ignored an emergency stop from %s about lease %d, which is over: %s",
                m.source,
                m.lease,
                m.reason,
            )

    # ---------------------------------------------------------------------------------------
    # the safety thread: heartbeats, member losses, e-stop and status re-publication

    def _publish_due(self, due: Due) -> None:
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
            self._pub_estop.put(
                msg.EmergencyStop(
                    source="coordinator",
                    reason=msg.clean_text(due.reason),
                    t=self._clock.t if self._clock is not None else 0.0,
                    lease=due.lease,
                ).encode()
            )
        elif due.kind == "status" and self._last_status:
            self._pub_status.put(self._last_status)

    def _release_msg(self, lease: int) -> msg.EmergencyStop:
        return msg.EmergencyStop(
            source="coordinator",
            reason=msg.clean_text(f"mission {self.beacon.mission} starts"),
            t=0.0,
            engaged=False,
            lease=lease,
            epochs=self.beacon.epochs,
        )

    def safety_round(self) -> None:
        """One round of the safety thread (every SAFETY_PERIOD s)."""
        now = time.monotonic()
        self._lead(now)
        first = ""
        with self._cv:
            self._hear(now)
            losses = self.monitor.check(now) if self.monitor.watching else []
            twins = self.record.twins(now) if self.monitor.watching else {}
            if twins and self._loss is None and self._losses_since is None:
                # two processes answer as one member (a second `carpush car --id 0`): the
                # commands of both reach the car; stop it now and name them
                first = self._loss = f"duplicate_member: {describe_twins(twins)}"
                self.beacon.engage("coordinator", first, now)
                self._cv.notify_all()
            if losses and self._loss is None:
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
                and self._loss is None
                and now - self._losses_since >= self.safety.loss_window
            ):
                reason = self._loss = self.monitor.reason(self._losses, now)
                self._cv.notify_all()
            dues = self.beacon.due(now)
        stalled = self.mission is not None and now - self._progress > self.main_loop_limit
        if stalled != self._withheld:
            self._withheld = stalled
            if stalled:
                self.log.error(
                    "main loop stalled for %.1f s: heartbeats withheld", self.main_loop_limit
                )
        if stalled:
            dues = [d for d in dues if d.kind != "beat"]
        if not self.leading:
            dues = []  # a standby sends nothing (a leader that stepped down: its stop went)
        if first:
            self.log.warning("stopping the fleet: %s", first)
        if reason:
            self.log.warning("the mission fails: %s", reason)
        for due in dues:
            self._publish_due(due)

    def _safety_loop(self) -> None:
        last = time.monotonic()
        while not self._safety_stop.wait(SAFETY_PERIOD):
            now = time.monotonic()
            if now - last > self.safety.coordinator_stall_margin / 2:
                # the heartbeats were late by as much: the process was starved (CPU, GIL)
                self.late_rounds += 1
                n = self.late_rounds
                if n <= 3 or (n & (n - 1)) == 0:
                    self.log.warning("safety thread ran %.3f s late (#%d)", now - last, n)
            last = now
            try:
                self.safety_round()
            except zenoh.ZError as err:  # a closing session
                self.log.debug("safety round: %s", err)

    def start_safety(self) -> None:
        if self._safety_thread is None:
            self._safety_thread = threading.Thread(
                target=self._safety_loop, name="safety", daemon=True
            )
            self._safety_thread.start()

    # ---------------------------------------------------------------------------------------
    # missions

    def _status_msg(
        self, state: msg.MissionState | None = None, reason: str | None = None
    ) -> msg.MissionStatus:
        m = self.mission
        with self._cv:
            clock = self._clock
            obj = self._object
        tick = clock.tick if clock is not None else 0
        t = clock.t if clock is not None else 0.0
        pose = obj.pose if obj is not None else (0.0, 0.0, 0.0)
        if m is None:
            return msg.MissionStatus(
                mission="none",
                state=state or "failed",
                reason=msg.clean_text(reason or ""),
                segment=-1,
                n_segments=0,
                tick=tick,
                t=t,
                object_pose=pose,
                decode_errors=self.drops.total,
                strangers=self.link.strangers.total,
            )
        path = m.planned_path if not self._planned_sent else np.zeros((0, 3))
        return msg.MissionStatus(
            mission=m.mission_id,
            state=state or m.state,
            reason=msg.clean_text(reason if reason is not None else m.reason),
            segment=m.segment,
            n_segments=m.n_segments,
            tick=tick,
            t=t,
            object_pose=pose,
            planned_path=path,
            decode_errors=self.drops.total,
            replans=m.replans,
            strangers=self.link.strangers.total,
        )

    def _refuse(self, q: zenoh.Query, mission_id: str, reason: str) -> None:
        self.log.warning("mission %s refused: %s", mission_id, reason)
        st = msg.replace(self._status_msg("failed", reason), mission=mission_id)
        self.link.reply(q, keys.mission(self.fleet), st.encode())

    def _sender(self, verdict: Verdict) -> str:
        """Who sent a verified query: its role and incarnation ("unverified" without a secret:
        then every sender shares one queue)."""
        if verdict.role is None:
            return "unverified"
        return f"{verdict.role}#{verdict.nonce.hex()[:8]}"

    def _answer_stranger(self, q: zenoh.Query, key: str, reason: str) -> None:
        """A stranger's query: counted; answered while the strangers' reply budget lasts."""
        self.link.refused(key, f"query: {reason}")
        with self._intake_lock:
            answer = self._stranger_replies.take(time.monotonic())
            if not answer:
                self.unanswered += 1
        if answer and key == keys.mission(self.fleet):
            self._reply_refusal(q, "invalid", f"refused: {reason}")

    def _reply_refusal(self, q: zenoh.Query, mission_id: str, reason: str) -> None:
        st = msg.MissionStatus(
            mission=mission_id,
            state="failed",
            reason=msg.clean_text(reason),
            segment=-1,
            n_segments=0,
            tick=0,
            t=0.0,
            object_pose=(0.0, 0.0, 0.0),
            decode_errors=self.drops.total,
            strangers=self.link.strangers.total,
        )
        self.link.reply(q, keys.mission(self.fleet), st.encode())

    def _on_mission_query(self, q: zenoh.Query) -> None:
        """zenoh's thread: a mission request refused at once or queued for the main loop."""
        key = keys.mission(self.fleet)
        try:
            if q.payload is not None and len(q.payload) > MAX_REQUEST_BYTES:
                self._answer_stranger(q, key, f"request above {MAX_REQUEST_BYTES} B")
                return
            payload, verdict = self.link.verify_query(q, key)
            if not verdict.ok:
                self._answer_stranger(q, key, f"mission request: {verdict.reason}")
                return
            try:
                req = msg.MissionRequest.decode(payload)
            except CarpushError as err:
                self.drops.drop(key, str(err))
                self._reply_refusal(q, "invalid", f"malformed mission request: {err}")
                return
            who = self._sender(verdict)
            with self._intake_lock:
                admission = self.intake.offer(who, (q, req), time.monotonic())
            if not admission.ok:
                self.refusals.drop(who, f"mission {req.mission}: {admission.reason}")
                self._reply_refusal(q, req.mission, admission.reason)
        except zenoh.ZError as err:  # a closing session
            self.log.debug("mission query: %s", err)

    def _on_status_query(self, q: zenoh.Query) -> None:
        """zenoh's thread: the latest status (rate-limited per sender)."""
        key = keys.mission_status(self.fleet)
        try:
            _, verdict = self.link.verify_query(q, key)
            if not verdict.ok:
                self._answer_stranger(q, key, verdict.reason)
                return
            with self._intake_lock:
                now = time.monotonic()
                who = self._sender(verdict)
                ok = self._status_replies.offer(who, None, now).ok
                self._status_replies.take()
            if not ok:
                self.unanswered += 1
                return
            self.link.reply(q, key, self._last_status or self._idle_status())
        except zenoh.ZError as err:
            self.log.debug("status query: %s", err)

    def _idle_status(self) -> bytes:
        """The reply to a status query before this coordinator ran a mission: the recorded
        fate of the fleet's last mission, if any."""
        prior = self._prior
        if prior is None or not prior.final:
            return self._status_msg("failed", "no mission yet").encode()
        st = self._status_msg(prior.state, prior.reason)  # type: ignore[arg-type]
        return msg.replace(st, mission=prior.mission).encode()

    def _record(self, t: Transition) -> None:
        """Append ``t`` to the durable record; a failing write is logged and counted."""
        if self.store is None:
            return
        try:
            self.store.append(t)
            self._recorded = (t.mission, t.state)
        except StoreError as err:
            self.store_errors += 1
            n = self.store_errors
            if n <= 3 or (n & (n - 1)) == 0:
                self.log.error("mission record not written (#%d): %s", n, err)

    def _serve_mission_queries(self) -> None:
        while True:
            with self._intake_lock:
                got = self.intake.take()
            if got is None:
                return
            q, req = got[1]
            self._start_mission(q, req)

    def _missing(self, need: list[str], heard: list[str]) -> str:
        """Why a mission cannot start now ("" when it can)."""
        with self._cv:
            return self.monitor.refusal(need, time.monotonic(), heard)

    def _gate_holders(self) -> list[str]:
        """The members whose drive gate a mission's heartbeats and release must name."""
        out = ["sim"] + [f"car/{i}" for i in range(self.n)]
        if self.real_world:
            out += [f"driver/{i}" for i in range(self.n)]
        return out

    def _log_clocks(self, offsets: dict[str, float]) -> None:
        """Report the members' wall clocks against this one's (leases do not use them)."""
        if not offsets:
            return
        self.log.info("member clocks against this coordinator's: %s", describe_offsets(offsets))
        far = {r: o for r, o in offsets.items() if abs(o) > CLOCK_SKEW_WARN}
        if far:
            self.log.warning(
                "wall clocks differ by more than %.0f s: %s (nothing depends on it: leases use "
                "monotonic time and sequence numbers)",
                CLOCK_SKEW_WARN,
                describe_offsets(far),
            )

    def _publish_status(self, st: msg.MissionStatus) -> None:
        data = st.encode()
        self._last_status = data
        self._pub_status.put(data)
        if st.mission != "none" and (st.mission, st.state) != self._recorded:
            self._record(Transition(st.mission, st.state, st.reason, time.time(), self.incarnation))

    def _start_mission(self, q: zenoh.Query, req: msg.MissionRequest) -> None:
        if not self.leading:
            self._refuse(q, req.mission, "standby: another coordinator leads this fleet")
            return
        if self.mission is not None and not self.mission.finished:
            self._refuse(q, req.mission, f"busy with mission {self.mission.mission_id}")
            return
        need, heard = self.members.mission_needs()
        # a fleet that just came up: its members' first heartbeats may still be on their way
        deadline = time.monotonic() + self.member_wait
        while (missing := self._missing(need, heard)) and time.monotonic() < deadline:
            with self._cv:  # woken by what arrives (monotonic, not a sleep on the wall clock)
                self._cv.wait(self.safety.member_period)
        if missing:
            self._refuse(q, req.mission, missing)
            return
        with self._cv:
            twins = self.record.twins(time.monotonic())
        if twins:
            self._refuse(q, req.mission, f"duplicate_member: {describe_twins(twins)}")
            return
        with self._cv:
            got = self._cv.wait_for(lambda: self._states_of_epoch(req.epoch), timeout=2.0)
            obj = self._object
        if not got or obj is None:
            self._refuse(q, req.mission, f"no state from the simulator (epoch {req.epoch}) yet")
            return
        t0 = time.perf_counter()
        try:
            # the goal (or the measured start) may lie outside the arena: a ScenarioError here
            with self._plan_lock:
                scenario, plan = self.planner.plan(obj.pose, req.goal)
            feedback = self.feedback_default if req.feedback is None else req.feedback
            self.mission = Mission(
                req.mission, scenario, plan, self.reposition, self.params, feedback=feedback
            )
        except CarpushError as err:
            self._refuse(q, req.mission, f"planning_failed: {err}")
            return
        # a member lost while planning: look again (later losses are the monitor's)
        need, heard = self.members.mission_needs()
        missing = self._missing(need, heard)
        if missing:
            self.mission = None
            self._refuse(q, req.mission, missing)
            return
        self.log.info(
            "mission %s accepted: %d segments, %.2f m, planned in %.3f s, feedback %s",
            req.mission,
            len(plan.segments),
            plan.path_length,
            time.perf_counter() - t0,
            feedback,
        )
        holders = self._gate_holders()
        with self._cv:
            epochs = self.record.epochs(holders)
            above = self.record.above()
            offsets = self.record.offsets()
        unheard = [r for r in holders if r not in dict(epochs)]
        if self.link.sealed and unheard:
            # a heartbeat that does not name a member's incarnation moves nothing there
            self.mission = None
            self._refuse(q, req.mission, f"no sealed sample yet from: {', '.join(unheard)}")
            return
        self._log_clocks(offsets)
        # the new mission's lease: the release of any earlier stop and the first heartbeat go
        # out before the reply, its first reference and its first tick ack
        now = time.monotonic()
        with self._cv:
            lease, beat = self.beacon.start(req.mission, now, above, epochs)
            lockstep = self._clock is not None and self._clock.mode == "lockstep"
            lost_after = self.safety.lost_after_lockstep if lockstep else self.safety.lost_after
            self.monitor.watch(need, heard, now, lost_after)
            self._loss = None
            self._losses, self._losses_since = [], None
            self._external_stop = None
            if self.following is not None:
                self.following.reset()
        self._pub_release.put(self._release_msg(lease).encode())
        self._publish_due(Due("beat", beat))
        self.log.info("mission %s has lease %d", req.mission, lease)
        self._planned_sent = False
        st = self._status_msg("accepted")
        self.link.reply(q, keys.mission(self.fleet), st.encode())
        self._publish_status(st)
        self._planned_sent = True
        self._last_state = ""
        self._regrasps_logged = 0
        self._last_holding = ""
        self._last_status_t = -1e9
        with self._cv:
            self._last_tick = (self._clock.tick - 1) if self._clock is not None else -1

    # ---------------------------------------------------------------------------------------
    # ticks

    def _next_tick(self, timeout: float) -> msg.ClockTick | None:
        """The next clock tick to handle (lockstep: every one; real time: the newest)."""
        with self._cv:
            self._cv.wait_for(
                lambda: (
                    (self._clock is not None and self._clock.tick != self._last_tick)
                    or self._loss is not None
                    or self._external_stop is not None
                ),
                timeout,
            )
            clock = self._clock
            if clock is None or clock.tick == self._last_tick:
                return None
            # states for this tick precede its clock tick on the same link; allow a straggler
            fresh = self._cv.wait_for(
                lambda: (
                    all(
                        (c := self._cars.get(i)) is not None and c.tick >= clock.tick
                        for i in range(self.n)
                    )
                    and self._object is not None
                    and self._object.tick >= clock.tick
                ),
                0.2,
            )
            if not fresh and clock.mode == "lockstep":
                # a lockstep run is then no longer reproducible: say so
                self.log.warning("tick %d: not every state of this tick arrived", clock.tick)
            return clock

    def _observation(self, clock: msg.ClockTick) -> Observation:
        with self._cv:
            cars = [self._cars[i] for i in range(self.n)]
            obj = self._object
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

    def _handle_lost(self) -> None:
        """Fail the mission on a lost member or someone else's emergency stop."""
        with self._cv:
            loss, self._loss = self._loss, None
            stop, self._external_stop = self._external_stop, None
        m = self.mission
        if m is None or m.finished:
            return
        if loss:
            m.fail(loss)
        elif stop is not None:
            e, unverified = stop
            who = f"{e.source} (unverified)" if unverified else e.source
            m.fail(f"emergency_stop: by {who}: {e.reason}")

    def _check_following(self) -> None:
        """Fail the mission when a car does not follow its commands (real cars only)."""
        m = self.mission
        if self.following is None or m is None or m.finished:
            return
        with self._cv:
            reason = self.following.verdict(time.monotonic())
        if reason is not None:
            m.fail(reason)

    def _finish_if_needed(self) -> None:
        m = self.mission
        if m is None or not m.finished:
            return
        now = time.monotonic()
        if m.estop_reason is not None:
            with self._cv:
                lease = self.beacon.lease
                self.beacon.engage("coordinator", m.estop_reason, now)
            self._pub_estop.put(
                msg.EmergencyStop(
                    source="coordinator",
                    reason=msg.clean_text(m.estop_reason),
                    t=self._clock.t if self._clock is not None else 0.0,
                    lease=lease,
                ).encode()
            )
            self.log.warning("emergency stop: %s", m.estop_reason)
        st = self._status_msg()
        with self._cv:
            self.beacon.finish(now)
            silences = dict(self.monitor.longest_silence)
            self.monitor.unwatch()
        if self.following is not None:
            # how close the cars came to "not following" (the margin: docs/real-cars.md)
            self.log.info(
                "longest command disagreements: %s (limit %.2f s)",
                ", ".join(f"car/{i} {d:.3f} s" for i, d in enumerate(self.following.longest())),
                self.following.params.hold,
            )
        if silences:
            # how close the members came to being lost (the margin: docs/safety.md)
            self.log.info(
                "longest member silences: %s (lost after %.2f s)",
                ", ".join(f"{k} {v:.3f} s" for k, v in sorted(silences.items())),
                self.safety.lost_after,
            )
        self._publish_status(st)
        self.log.info(
            "mission %s %s%s (object at %.3f, %.3f, %.3f; %d malformed samples dropped, "
            "%d from strangers ignored)",
            m.mission_id,
            m.state,
            f": {m.reason}" if m.reason else "",
            *st.object_pose,
            self.drops.total,
            self.link.strangers.total,
        )
        self.mission = None

    def warm_planner(self) -> None:
        """Plan the scenario's own mission once and throw it away (not cached: a request still
        plans for real), so that the first request is not also the one that pays for the
        planner's imports and first run (2.3 s on a loaded machine, against 0.01-0.3 s after:
        its answer waits for its plan)."""
        t0 = time.perf_counter()
        with self._plan_lock:
            try:
                _make_plan(self.scenario)
            except CarpushError as err:  # the request will say so, with its own pose and goal
                self.log.warning("planner warm-up: the scenario's own mission: %s", err)
        self.warm_s = time.perf_counter() - t0
        self.log.info("planner warmed up in %.2f s", self.warm_s)

    def run(self, stop: transport.StopFlag) -> None:
        self.start_safety()
        threading.Thread(target=self.warm_planner, name="plan-warm-up", daemon=True).start()
        print("READY", flush=True)
        while not stop:
            self._progress = time.monotonic()
            self._serve_mission_queries()
            m = self.mission
            if m is None:
                with self._cv:
                    self._cv.wait_for(lambda: False, 0.02)
                continue
            self._handle_lost()
            if m.finished:
                self._finish_if_needed()
                continue
            t0 = time.perf_counter()
            clock = self._next_tick(0.05)
            if clock is not None:
                self.link.profile.add("wait tick", time.perf_counter() - t0)
            self._handle_lost()
            self._check_following()
            if m.finished:
                self._finish_if_needed()
                continue
            if clock is None:
                continue
            t0 = time.perf_counter()
            try:
                refs = m.update(self._observation(clock))
            except Exception as err:
                # a bug must still stop the fleet (in real time the cars would drive on): fail
                # the mission, which sends the emergency stop, and keep the traceback in the log
                self.log.exception("tick %d: the mission update raised", clock.tick)
                m.fail(f"internal_error: {type(err).__name__}: {err}")
                refs = []
            t1 = time.perf_counter()
            self.link.profile.add("mission update", t1 - t0)
            encoded = [(r.car, r.encode()) for r in refs]
            self.link.profile.add("encode", time.perf_counter() - t1)
            for car, payload in encoded:
                self._pub_ref[car].put(payload)
            self._last_tick = clock.tick
            if m.finished:
                self._finish_if_needed()
                continue
            if clock.mode == "lockstep":
                t1 = time.perf_counter()
                ack = msg.TickAck(tick=clock.tick, ref_ids=tuple(m.ref_ids), mission=m.mission_id)
                payload = ack.encode()
                self.link.profile.add("encode", time.perf_counter() - t1)
                self._pub_ack.put(payload)
            if m.holding != self._last_holding:
                if m.holding:
                    self.log.warning("tick %d: holding: %s", clock.tick, m.holding)
                else:
                    self.log.info("tick %d: poses fresh again, the mission goes on", clock.tick)
            changed = m.state != self._last_state or m.holding != self._last_holding
            self._last_holding = m.holding
            if changed or clock.t - self._last_status_t >= STATUS_EVERY:
                if m.state != self._last_state:
                    self.log.info("mission %s: %s at t = %.2f s", m.mission_id, m.state, clock.t)
                for k in range(self._regrasps_logged, len(m.regrasps)):
                    self.log.warning("re-grasp %d: %s", k + 1, m.regrasps[k])
                self._regrasps_logged = len(m.regrasps)
                self._last_state = m.state
                self._last_status_t = clock.t
                self._publish_status(self._status_msg())

    def close(self) -> None:
        self._safety_stop.set()
        if self._safety_thread is not None:
            self._safety_thread.join(timeout=2.0)
        self.link.close()
        for q in (self._mission_q, self._status_q):
            if q is not None:
                q.undeclare()
        with self._intake_lock:
            self.intake.drain()  # their final replies go as the queries are dropped
        if self._token is not None:
            self._token.undeclare()
        self.watch.close()
        if self.store is not None:
            self.store.close()


def main(argv: list[str] | None = None) -> int:
    parser = transport.cli_parser("carpush coordinator", __doc__)
    parser.add_argument("scenario", type=Path, help="scenario TOML file")
    parser.add_argument(
        "--feedback",
        action="store_true",
        help="close the loop on the object's measured pose (the paper is open loop)",
    )
    parser.add_argument(
        "--lead-time", type=float, default=None, help="s between a decision and its reference"
    )
    parser.add_argument(
        "--goal-tolerance",
        type=float,
        default=MissionParams().goal_tolerance,
        help="m: a mission is done only with the object's measured centre this close to the goal "
        "(else it fails, off_goal; carpush run passes its --success-tolerance)",
    )
    parser.add_argument(
        "--goal-heading-tolerance",
        type=float,
        default=MissionParams().goal_heading_tolerance,
        help="rad: ... and its heading this close (carpush run: --success-heading-tolerance)",
    )
    parser.add_argument(
        "--clcbs-time-limit",
        type=float,
        default=30.0,
        help="wall s per CL-CBS problem (a face change of 3-4 cars is 2 problems, 0.2-8 s each)",
    )
    parser.add_argument(
        "--world",
        choices=("sim", "real"),
        default="sim",
        help="real: also require every car's onboard adapter (carpush mushr) to be alive",
    )
    parser.add_argument(
        "--mission-db",
        default=None,
        metavar="PATH",
        help="the durable mission record (SQLite; default "
        "$CARPUSH_STATE_DIR/missions-FLEET.sqlite, the directory defaulting to "
        "$XDG_STATE_HOME/carpush); 'none' keeps no record",
    )
    add_sensing_args(parser)
    flags.add_transport_args(parser)
    add_membership_args(parser)
    flags.add_insecure_arg(parser)
    parser.add_argument("--verbose", action="store_true", help="log at debug level")
    args = parser.parse_args(argv)
    log = transport.setup_logging("coordinator", args.verbose)
    stop = transport.StopFlag().install()
    try:
        scenario = load_scenario(args.scenario)
        # the feedback compares the measured object with the formation as it was when measured
        sensing = sensing_from_args(args, scenario)
        params = MissionParams(
            object_latency=EstimatorParams.for_sensing(sensing).latency,
            goal_tolerance=args.goal_tolerance,
            goal_heading_tolerance=args.goal_heading_tolerance,
        )
        if args.lead_time is not None:
            params = dataclasses.replace(params, lead_time=args.lead_time)
        cfg, secret, safety = member_settings(args)
        if args.world == "real":  # real cars: mutual TLS and access control, or --insecure
            transport.require_secure(cfg, "carpush coordinator --world real", args.insecure, log)
        store = None
        if args.mission_db != "none":
            db = Path(args.mission_db) if args.mission_db else default_path(args.fleet)
            store = MissionStore(db)
            log.info("mission record: %s", db)
    except CarpushError as err:
        log.error("%s", err)
        return 2

    def finish(service: CoordinatorService) -> None:
        m = service.mission
        if m is not None and not m.finished:
            m.fail("coordinator_stopped: the coordinator was shut down mid-mission")
            service._finish_if_needed()

    options = CoordinatorOptions(
        fleet=args.fleet,
        scenario=scenario,
        params=params,
        feedback=args.feedback,
        clcbs_time_limit=args.clcbs_time_limit,
        real_world=args.world == "real",
        secret=secret,
        safety=safety,
        store=store,
    )
    return serve(
        cfg,
        stop,
        log,
        "the coordinator",
        lambda session: CoordinatorService(session, options, log),
        finish,
    )


if __name__ == "__main__":
    sys.exit(main())
