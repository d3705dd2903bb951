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
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from carpush_common.config import Scenario, load_scenario
from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.following import FollowCheck
from carpush_common.fleet.freshness import (
    CLOCK_SKEW_WARN,
    LeaderParams,
    MemberRecord,
    describe_offsets,
    describe_twins,
)
from carpush_common.fleet.membership import Members
from carpush_common.fleet.safety import SafetyParams
from carpush_common.mission.acceptance import MissionPlanner, make_repositioner
from carpush_common.mission.estimation import EstimatorParams
from carpush_common.mission.legs import Mission
from carpush_common.mission.params import MissionParams
from carpush_common.planning.plan import Plan
from services import flags, transport
from services.coordinator_heard import FleetHeard
from services.coordinator_leader import LeaderSeat
from services.coordinator_queries import MissionDesk
from services.coordinator_safety import FleetGuard, GuardHooks
from services.coordinator_status import StatusBoard
from services.flags import add_membership_args, add_sensing_args
from services.fleet_link import FleetLink, member_settings
from services.mission_store import MissionStore, default_path
from services.service_main import serve
from services.sim_service import sensing_from_args

STATUS_EVERY = 0.5  # s of sim time between periodic status messages
MEMBER_WAIT = 2.0  # s a mission request waits for every member to be heard before refusing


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
    """One coordinator of ``options.fleet`` on ``session`` (module docstring). Its main loop
    (:meth:`run`) starts the missions requested and runs the one in hand tick by tick; its
    collaborators hear the fleet (:class:`FleetHeard`), guard it on the safety thread
    (:class:`FleetGuard`), publish and record the statuses (:class:`StatusBoard`), answer the
    queries (:class:`MissionDesk`) and hold the fleet's leadership (:class:`LeaderSeat`)."""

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
        self.mission: Mission | None = None
        self.reposition = make_repositioner(o.scenario, o.clcbs_time_limit)
        self.planner = MissionPlanner(o.scenario, _make_plan)
        # held by the planner's warm-up, then by each mission's planning
        self._plan_lock = threading.Lock()
        self.warm_s: float | None = None  # how long the warm-up took (s), once done
        self.members = Members(self.n, drivers=o.real_world)
        self.record = MemberRecord(self.members)
        self.link = link = FleetLink(
            session, o.fleet, "coordinator", o.secret, self.members, log, self.drops
        )
        block = zenoh.CongestionControl.BLOCK
        self._pub_ref = [
            link.publisher(keys.car_reference(o.fleet, i), congestion_control=block)
            for i in range(self.n)
        ]
        self._pub_ack = link.publisher(keys.clock_ack(o.fleet), congestion_control=block)
        # real cars can be held by something outside carpush (the joystick's deadman):
        # commanded against measured speed (carpush_common/fleet/following.py)
        self.following = FollowCheck(self.n) if o.real_world else None
        self.heard = FleetHeard(link, self.n, o.real_world, self.record, self.following)
        self.board = StatusBoard(self.heard, o.store)
        hooks = GuardHooks(
            lead=lambda now: self.seat.lead(now),
            mission_in_hand=lambda: self.mission is not None,
            republish_status=self.board.republish,
        )
        # heartbeats are withheld once the main loop made no progress for this long (longer
        # than any planning it does mid-mission): a wedged coordinator lets the leases lapse
        self.guard = FleetGuard(
            self.heard, self.members, self.safety, hooks, o.clcbs_time_limit + 5.0
        )
        self.watch = transport.LivelinessWatch(
            session, o.fleet, self.guard.on_liveliness, self.members, link.strangers
        )
        self.heard.subscribe()
        self.desk = MissionDesk(self.board, lambda: self.mission)
        self.intake = self.desk.intake
        self.seat = LeaderSeat(self.guard, self.desk, o.leader, self._running)
        self.epoch = self.seat.epoch
        link.start()
        self.board.recover()
        self.member_wait = MEMBER_WAIT
        self._last_tick = -1
        self._reset_reports()

    @property
    def leading(self) -> bool:
        return self.seat.leading

    def _reset_reports(self) -> None:
        """Nothing of a new mission reported yet: its state, holding, re-grasps and status."""
        self._last_state = ""
        self._regrasps_logged = 0  # of the mission's re-grasps, those logged
        self._last_holding = ""
        self._last_status_t = -1e9

    def _running(self) -> bool:
        return self.mission is not None and not self.mission.finished

    # ---------------------------------------------------------------------------------------
    # missions

    def _status_msg(
        self, state: msg.MissionState | None = None, reason: str | None = None
    ) -> msg.MissionStatus:
        return self.board.compose(self.mission, state, reason)

    def _missing(self, need: list[str], heard: list[str]) -> str:
        """Why a mission cannot start now ("" when it can)."""
        with self.heard.cv:
            return self.guard.monitor.refusal(need, time.monotonic(), heard)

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

    def _refusal(self, req: msg.MissionRequest) -> tuple[str, msg.ObjectState | None]:
        """Why ``req`` cannot be planned now ("" when it can), and the object's state of the
        request's world epoch to plan it from."""
        if not self.leading:
            return "standby: another coordinator leads this fleet", None
        if self.mission is not None and not self.mission.finished:
            return f"busy with mission {self.mission.mission_id}", None
        need, heard = self.members.mission_needs()
        # a fleet that just came up: its members' first heartbeats may still be on their way
        deadline = time.monotonic() + self.member_wait
        cv = self.heard.cv
        while (missing := self._missing(need, heard)) and time.monotonic() < deadline:
            with cv:  # woken by what arrives (monotonic, not a sleep on the wall clock)
                cv.wait(self.safety.member_period)
        if missing:
            return missing, None
        with cv:
            twins = self.record.twins(time.monotonic())
        if twins:
            return f"duplicate_member: {describe_twins(twins)}", None
        with cv:
            got = cv.wait_for(lambda: self.heard.states_of_epoch(req.epoch), timeout=2.0)
            obj = self.heard.object
        if not got or obj is None:
            return f"no state from the simulator (epoch {req.epoch}) yet", None
        return "", obj

    def _start_mission(self, q: zenoh.Query, req: msg.MissionRequest) -> None:
        refusal, obj = self._refusal(req)
        if obj is None:
            self.desk.refuse(q, req.mission, refusal)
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
            self.desk.refuse(q, req.mission, f"planning_failed: {err}")
            return
        # a member lost while planning: look again (later losses are the monitor's)
        need, heard = self.members.mission_needs()
        missing = self._missing(need, heard)
        if missing:
            self.mission = None
            self.desk.refuse(q, req.mission, missing)
            return
        self.log.info(
            "mission %s accepted: %d segments, %.2f m, planned in %.3f s, feedback %s",
            req.mission,
            len(plan.segments),
            plan.path_length,
            time.perf_counter() - t0,
            feedback,
        )
        holders = self.members.gate_holders()
        with self.heard.cv:
            epochs = self.record.epochs(holders)
            above = self.record.above()
            offsets = self.record.offsets()
        unheard = [r for r in holders if r not in dict(epochs)]
        if self.link.sealed and unheard:
            # a heartbeat that does not name a member's incarnation moves nothing there
            self.mission = None
            self.desk.refuse(q, req.mission, f"no sealed sample yet from: {', '.join(unheard)}")
            return
        self._log_clocks(offsets)
        # the new mission's lease: the release of any earlier stop and the first heartbeat go
        # out before the reply, its first reference and its first tick ack
        lease = self.guard.begin(req.mission, need, heard, above, epochs)
        self.log.info("mission %s has lease %d", req.mission, lease)
        self.board.planned_sent = False
        st = self._status_msg("accepted")
        self.link.reply(q, keys.mission(self.fleet), st.encode())
        self.board.publish(st)
        self.board.planned_sent = True
        self._reset_reports()
        with self.heard.cv:
            clock = self.heard.clock
            self._last_tick = (clock.tick - 1) if clock is not None else -1

    # ---------------------------------------------------------------------------------------
    # ticks

    def _handle_lost(self) -> None:
        """Fail the mission on a lost member or someone else's emergency stop."""
        loss, stop = self.guard.take_stop()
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
        with self.heard.cv:
            reason = self.following.verdict(time.monotonic())
        if reason is not None:
            m.fail(reason)

    def _finish_if_needed(self) -> None:
        m = self.mission
        if m is None or not m.finished:
            return
        now = time.monotonic()
        if m.estop_reason is not None:
            self.guard.engage(m.estop_reason, now)
            self.log.warning("emergency stop: %s", m.estop_reason)
        st = self._status_msg()
        silences = self.guard.finish(now)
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
        self.board.publish(st)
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
        self.guard.start()
        threading.Thread(target=self.warm_planner, name="plan-warm-up", daemon=True).start()
        print("READY", flush=True)
        while not stop:
            self.guard.progress = time.monotonic()
            while (got := self.desk.next_request()) is not None:
                self._start_mission(*got)
            m = self.mission
            if m is None:
                with self.heard.cv:
                    self.heard.cv.wait_for(lambda: False, 0.02)
                continue
            self._handle_lost()
            if m.finished:
                self._finish_if_needed()
                continue
            t0 = time.perf_counter()
            clock = self.heard.next_tick(self._last_tick, 0.05, self.guard.interrupting)
            if clock is not None:
                self.link.profile.add("wait tick", time.perf_counter() - t0)
            self._handle_lost()
            self._check_following()
            if m.finished:
                self._finish_if_needed()
                continue
            if clock is None:
                continue
            self._tick(m, clock)

    def _tick(self, m: Mission, clock: msg.ClockTick) -> None:
        """Run ``m`` one tick on: its update, the new references, the tick's ack (lockstep)
        and, when it changed or every STATUS_EVERY s of sim time, its status."""
        t0 = time.perf_counter()
        try:
            refs = m.update(self.heard.observation(clock))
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
            return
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
            self.board.publish(self._status_msg())

    def close(self) -> None:
        self.guard.stop()
        self.link.close()
        self.seat.withdraw_queries()
        self.desk.drain()  # their final replies go as the queries are dropped
        self.seat.withdraw_token()
        self.watch.close()
        self.board.close()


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
