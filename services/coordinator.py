"""``carpush coordinator SCENARIO.toml``: plans and runs missions for the fleet.

Accepts a mission by a Zenoh query on ``carpush/<fleet>/mission`` (a MissionRequest; the reply
is a MissionStatus, "accepted" or "failed" with the reason), plans it from the object's measured
pose (planner and allocation), and runs it with :class:`carpush_common.mission.Mission`: position
the cars, push, reposition with CL-CBS when the contacts change, done or failed. It streams the
references to the cars, publishes the mission status, and in lockstep acknowledges every tick
(the simulator only steps after the ack).

Refuses a mission unless the simulator and every car hold their liveliness tokens; a token that
disappears mid-mission stops the whole fleet (emergency stop) and fails the mission. Malformed
samples on any subscribed key are logged with their key, counted and dropped.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from carpush_common import keys
from carpush_common import messages as msg
from carpush_common.config import EstimatorParams, Scenario, load_scenario
from carpush_common.errors import CarpushError
from carpush_common.geometry import FloatArray, Pose, wrap_angle
from carpush_common.mission import Mission, MissionParams, Observation, RepositionFn
from carpush_common.plan import Plan
from services import transport
from services.sim_service import add_sensing_args, sensing_from_args

STATUS_EVERY = 0.5  # s of sim time between periodic status messages
# the object's measured start within this of the scenario's start (m, rad): plan from the
# scenario's start (the same plan for every trial, as in the paper); farther: from the measurement
REPLAN_START_DISTANCE = 0.1
REPLAN_START_HEADING = 0.2


def clcbs_path_to_reference(
    times: FloatArray, poses: FloatArray, direction: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A CL-CBS timed path as (times, poses, signed speeds): the speed at sample k is that of
    the constant-curvature arc from pose k to pose k + 1 (zero at the end and while waiting)."""
    n = len(times)
    speeds = np.zeros(n)
    for k in range(n - 1):
        chord = float(np.hypot(*(poses[k + 1, :2] - poses[k, :2])))
        dth = abs(wrap_angle(float(poses[k + 1, 2] - poses[k, 2])))
        arc = chord if dth < 1e-9 else chord * (dth / 2) / math.sin(dth / 2)
        speeds[k] = float(direction[k + 1]) * arc / float(times[k + 1] - times[k])
    return times - times[0], poses, speeds


def make_repositioner(scenario: Scenario, time_limit: float) -> RepositionFn:
    """The CL-CBS repositioning call the mission uses (carpush_common.clcbs)."""
    from carpush_common.clcbs import plan_repositioning

    def reposition(
        object_pose: Pose, starts: FloatArray, goals: FloatArray
    ) -> list[tuple[FloatArray, FloatArray, FloatArray]]:
        plan = plan_repositioning(
            object_pose,
            scenario.object.size,
            scenario.obstacles,
            scenario.bounds,
            starts,
            goals,
            car=scenario.robots.car,
            time_limit=time_limit,
        )
        return [
            clcbs_path_to_reference(
                np.asarray(p.times, dtype=float),
                np.asarray(p.poses, dtype=float),
                np.asarray(p.direction, dtype=float),
            )
            for p in plan.paths
        ]

    return reposition


class CoordinatorService:
    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        scenario: Scenario,
        params: MissionParams,
        feedback: bool,
        log: logging.Logger,
        clcbs_time_limit: float = 10.0,
        real_world: bool = False,
    ) -> None:
        self.session = session
        self.fleet = fleet
        self.scenario = scenario
        self.n = scenario.robots.count
        self.params = params
        self.feedback_default = feedback
        self.real_world = real_world
        self.log = log
        self.drops = transport.DropCounter(log)
        self._cv = threading.Condition()
        self._cars: dict[int, msg.CarState] = {}
        self._object: msg.ObjectState | None = None
        self._clock: msg.ClockTick | None = None
        self._lost: list[str] = []
        self._external_stop: msg.EmergencyStop | None = None
        self.mission: Mission | None = None
        self._last_tick = -1
        self._last_status_t = -1e9
        self._last_state = ""
        self._planned_sent = False
        self.reposition = make_repositioner(scenario, clcbs_time_limit)
        self._plans: dict[tuple[Pose, Pose], Plan] = {}
        self.watch = transport.LivelinessWatch(session, fleet, self._on_liveliness)
        self._pub_ref = [
            session.declare_publisher(
                keys.car_reference(fleet, i), congestion_control=zenoh.CongestionControl.BLOCK
            )
            for i in range(self.n)
        ]
        self._pub_ack = session.declare_publisher(
            keys.clock_ack(fleet), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._pub_status = session.declare_publisher(keys.mission_status(fleet))
        self._pub_estop = session.declare_publisher(
            keys.estop(fleet), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._subs = [
            session.declare_subscriber(keys.car_state_all(fleet), self._on_car),
            session.declare_subscriber(keys.object_state(fleet), self._on_object),
            session.declare_subscriber(keys.clock(fleet), self._on_clock),
            session.declare_subscriber(keys.estop(fleet), self._on_estop),
        ]
        self._mission_q = session.declare_queryable(
            keys.mission(fleet), zenoh.handlers.FifoChannel(8)
        )
        self._token = session.liveliness().declare_token(keys.alive_coordinator(fleet))

    # ---------------------------------------------------------------------------------------
    # callbacks

    def _on_liveliness(self, service: str, alive: bool) -> None:
        if alive or service == "coordinator":
            return
        with self._cv:
            self._lost.append(service)
            self._cv.notify_all()

    def _on_car(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.CarState, sample)
        if m is None:
            return
        if keys.car_id_of(self.fleet, str(sample.key_expr)) != m.car or m.car >= self.n:
            self.drops.drop(str(sample.key_expr), f"car id {m.car} does not match the key")
            return
        with self._cv:
            self._cars[m.car] = m
            self._cv.notify_all()

    def _on_object(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.ObjectState, sample)
        if m is not None:
            with self._cv:
                self._object = m
                self._cv.notify_all()

    def _on_clock(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.ClockTick, sample)
        if m is not None:
            with self._cv:
                self._clock = m
                self._cv.notify_all()

    def _on_estop(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.EmergencyStop, sample)
        if m is None or not m.engaged or m.source == "coordinator":
            return
        with self._cv:
            self._external_stop = m
            self._cv.notify_all()

    # ---------------------------------------------------------------------------------------
    # missions

    def _status_msg(self, state: str | None = None, reason: str | None = None) -> msg.MissionStatus:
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
        )

    def _refuse(self, q: zenoh.Query, mission_id: str, reason: str) -> None:
        self.log.warning("mission %s refused: %s", mission_id, reason)
        st = dataclasses.replace(self._status_msg("failed", reason), mission=mission_id)
        q.reply(keys.mission(self.fleet), st.encode())

    def _serve_mission_queries(self) -> None:
        while True:
            q = self._mission_q.try_recv()
            if q is None:
                return
            key = keys.mission(self.fleet)
            try:
                payload = b"" if q.payload is None else bytes(q.payload.to_bytes())
                req = msg.MissionRequest.decode(payload)
            except CarpushError as err:
                self.drops.drop(key, str(err))
                self._refuse(q, "invalid", f"malformed mission request: {err}")
                continue
            self._start_mission(q, req)

    def _start_mission(self, q: zenoh.Query, req: msg.MissionRequest) -> None:
        from carpush_common.pipeline import make_plan

        if self.mission is not None and not self.mission.finished:
            self._refuse(q, req.mission, f"busy with mission {self.mission.mission_id}")
            return
        need = ["sim", *transport.car_services(self.n)]
        if self.real_world:
            need += transport.driver_services(self.n)
        missing = sorted(set(need) - self.watch.alive())
        if missing:
            self._refuse(q, req.mission, f"missing services: {', '.join(missing)}")
            return
        with self._cv:
            got = self._cv.wait_for(
                lambda: (
                    self._object is not None
                    and self._clock is not None
                    and self._clock.epoch >= req.epoch
                    and len(self._cars) == self.n
                ),
                timeout=2.0,
            )
            obj = self._object
        if not got or obj is None:
            self._refuse(q, req.mission, f"no state from the simulator (epoch {req.epoch}) yet")
            return
        goal = req.goal if req.goal is not None else self.scenario.object.goal
        start = self.scenario.object.start
        if (
            math.dist(start[:2], obj.pose[:2]) > REPLAN_START_DISTANCE
            or abs(wrap_angle(start[2] - obj.pose[2])) > REPLAN_START_HEADING
        ):
            start = obj.pose
        t0 = time.perf_counter()
        try:
            # the goal (or the measured start) may lie outside the arena: a ScenarioError here
            scenario = dataclasses.replace(
                self.scenario,
                object=dataclasses.replace(self.scenario.object, start=start, goal=goal),
            )
            plan = self._plans.get((start, goal))
            if plan is None:
                plan = make_plan(scenario)
                self._plans[(start, goal)] = plan
            feedback = self.feedback_default if req.feedback is None else req.feedback
            self.mission = Mission(
                req.mission, scenario, plan, self.reposition, self.params, feedback=feedback
            )
        except CarpushError as err:
            self._refuse(q, req.mission, f"planning_failed: {err}")
            return
        with self._cv:
            self._lost.clear()
        # a token lost while planning: cleared above, so look again (later losses land in _lost)
        missing = sorted(set(need) - self.watch.alive())
        if missing:
            self.mission = None
            self._refuse(q, req.mission, f"missing services: {', '.join(missing)}")
            return
        self.log.info(
            "mission %s accepted: %d segments, %.2f m, planned in %.3f s, feedback %s",
            req.mission,
            len(plan.segments),
            plan.path_length,
            time.perf_counter() - t0,
            feedback,
        )
        # a new mission releases any earlier emergency stop (the sim also clears it on reset)
        self._pub_estop.put(
            msg.EmergencyStop(
                source="coordinator", reason=f"mission {req.mission} starts", t=0.0, engaged=False
            ).encode()
        )
        with self._cv:
            self._external_stop = None
        self._planned_sent = False
        st = self._status_msg("accepted")
        q.reply(keys.mission(self.fleet), st.encode())
        self._pub_status.put(st.encode())
        self._planned_sent = True
        self._last_state = ""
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
                    or bool(self._lost)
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
        )

    def _handle_lost(self) -> None:
        """Fail the mission on a lost liveliness token or someone else's emergency stop."""
        with self._cv:
            lost, self._lost = self._lost, []
            stop, self._external_stop = self._external_stop, None
        m = self.mission
        if m is None or m.finished:
            return
        if lost:
            m.fail(
                f"{lost[0].replace('/', '_')}_lost: {', '.join(lost)} liveliness token disappeared"
            )
        elif stop is not None:
            m.fail(f"emergency_stop: by {stop.source}: {stop.reason}")

    def _finish_if_needed(self) -> None:
        m = self.mission
        if m is None or not m.finished:
            return
        if m.estop_reason is not None:
            self._pub_estop.put(
                msg.EmergencyStop(
                    source="coordinator",
                    reason=msg.clean_text(m.estop_reason),
                    t=self._clock.t if self._clock is not None else 0.0,
                ).encode()
            )
            self.log.warning("emergency stop: %s", m.estop_reason)
        st = self._status_msg()
        self._pub_status.put(st.encode())
        self.log.info(
            "mission %s %s%s (object at %.3f, %.3f, %.3f; %d malformed samples dropped)",
            m.mission_id,
            m.state,
            f": {m.reason}" if m.reason else "",
            *st.object_pose,
            self.drops.total,
        )
        self.mission = None

    def run(self, stop: transport.StopFlag) -> None:
        print("READY", flush=True)
        while not stop:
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
            clock = self._next_tick(0.05)
            self._handle_lost()
            if m.finished:
                self._finish_if_needed()
                continue
            if clock is None:
                continue
            try:
                refs = m.update(self._observation(clock))
            except Exception as err:
                # a bug must still stop the fleet (in real time the cars would drive on): fail
                # the mission, which sends the emergency stop, and keep the traceback in the log
                self.log.exception("tick %d: the mission update raised", clock.tick)
                m.fail(f"internal_error: {type(err).__name__}: {err}")
                refs = []
            for r in refs:
                self._pub_ref[r.car].put(
                    msg.SegmentReference(
                        car=r.car,
                        mission=m.mission_id,
                        ref_id=r.ref_id,
                        phase=r.phase,
                        segment=r.segment,
                        times=r.times,
                        poses=r.poses,
                        speeds=r.speeds,
                        curvatures=r.curvatures,
                        formation=r.formation,
                    ).encode()
                )
            self._last_tick = clock.tick
            if m.finished:
                self._finish_if_needed()
                continue
            if clock.mode == "lockstep":
                ack = msg.TickAck(tick=clock.tick, ref_ids=tuple(m.ref_ids), mission=m.mission_id)
                self._pub_ack.put(ack.encode())
            if m.state != self._last_state or clock.t - self._last_status_t >= STATUS_EVERY:
                if m.state != self._last_state:
                    self.log.info("mission %s: %s at t = %.2f s", m.mission_id, m.state, clock.t)
                self._last_state = m.state
                self._last_status_t = clock.t
                self._pub_status.put(self._status_msg().encode())

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._mission_q.undeclare()
        self._token.undeclare()
        self.watch.close()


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
        "--clcbs-time-limit", type=float, default=10.0, help="wall s per repositioning search"
    )
    parser.add_argument(
        "--world",
        choices=("sim", "real"),
        default="sim",
        help="real: also require every car's onboard adapter (carpush mushr) to be alive",
    )
    add_sensing_args(parser)
    transport.add_transport_args(parser)
    transport.add_insecure_arg(parser)
    parser.add_argument("--verbose", action="store_true", help="log at debug level")
    args = parser.parse_args(argv)
    log = transport.setup_logging("coordinator", args.verbose)
    stop = transport.StopFlag().install()
    try:
        scenario = load_scenario(args.scenario)
        # the feedback compares the measured object with the formation as it was when measured
        sensing = sensing_from_args(args, scenario)
        params = MissionParams(object_latency=EstimatorParams.for_sensing(sensing).latency)
        if args.lead_time is not None:
            params = dataclasses.replace(params, lead_time=args.lead_time)
        cfg = transport.config_from_args(args)
        if args.world == "real":  # real cars: mutual TLS and access control, or --insecure
            transport.require_secure(cfg, "carpush coordinator --world real", args.insecure, log)
    except CarpushError as err:
        log.error("%s", err)
        return 2
    log.info("%s", transport.describe(cfg))
    with zenoh.open(cfg) as session:
        service = CoordinatorService(
            session,
            args.fleet,
            scenario,
            params,
            args.feedback,
            log,
            args.clcbs_time_limit,
            real_world=args.world == "real",
        )
        try:
            service.run(stop)
        finally:
            m = service.mission
            if m is not None and not m.finished:
                m.fail("coordinator_stopped: the coordinator was shut down mid-mission")
                service._finish_if_needed()
            service.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
