"""``carpush car --id N SCENARIO.toml``: one car's MPPI controller as a fleet service.

Subscribes to every car's state (its own, and the others' for the formation term), the
object's state (to hold while any of these poses is stale, by its stamp:
``carpush_common.fleet.pose_watch``), its reference, the clock, the coordinator's tick acks, the mission heartbeat and the emergency stop
and its release; publishes one command per tick and its status every 0.05 s (its heartbeat).
The policy is :class:`carpush_common.control.car_agent.CarAgent`:

- lockstep: it answers tick k after the coordinator's TickAck for k, with the reference the ack
  names (so a reference decided at tick k applies at tick k whatever the delivery order);
- real time: it answers every clock tick with the live mission's newest reference.

It drives only while the mission's lease is live (docs/safety.md): without a heartbeat for
0.2 s it commands zero, drops the mission's references and tells the fleet (an e-stop about
that lease); nothing resumes until a new mission. Before its reference starts and once it has
ended (plus ``--hold-after`` s) it commands zero speed (holding position); after an emergency
stop it commands zero until the coordinator releases it for a new mission.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from carpush_common.config import Scenario, load_scenario
from carpush_common.control.car_agent import CarAgent, CarDecision
from carpush_common.control.drive_adapt import DriveAdapter, DriveAdaptParams
from carpush_common.control.params import MppiParams
from carpush_common.errors import CarpushError, ControlError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Members
from carpush_common.fleet.pose_watch import describe_stale, pose_age, stale_poses
from carpush_common.fleet.safety import Lapse, LapseNotice, SafetyParams
from carpush_common.mission.estimation import EstimatorParams, FleetPoseFilter
from services import flags, transport
from services.flags import add_membership_args, add_sensing_args
from services.fleet_link import (
    FleetLink,
    Received,
    TwinWatch,
    foreign_reason,
    hear_heartbeat,
    member_settings,
    refuse_a_twin,
    stop_message,
)
from services.service_main import serve
from services.sim_service import sensing_from_args

STATE_WAIT = 0.5  # s of wall time to wait for this tick's own state or named reference
# the heartbeat is withheld once the main loop made no progress for this long (a deadlock);
# a main loop only slowed by its controller (CPU load) stays a live member
MAIN_LOOP_STALL = 2 * STATE_WAIT + 0.5
REFERENCE_LANE_BYTES = 8 * msg.MAX_PAYLOAD_BYTES  # references queued before the agent takes them


@dataclass(frozen=True, kw_only=True)
class CarOptions:
    """How one car controller service runs (``carpush car``'s flags): ``car_id`` its car,
    ``params`` its MPPI settings, ``hold_after`` s it holds after its reference ends; the fleet's
    secret, safety margins, pose estimator and learned drive (None: the model's drive as is)."""

    fleet: str
    car_id: int
    scenario: Scenario
    params: MppiParams
    hold_after: float
    secret: bytes | None = None
    safety: SafetyParams | None = None
    estimator: EstimatorParams | None = None
    drive: DriveAdaptParams | None = None


class CarService:
    """The controller's zenoh shell around a :class:`CarAgent`; :meth:`run` is the main loop.

    Everything received is verified and decoded on the fleet link's worker thread; the main loop
    answers ticks and checks the mission lease; a heartbeat thread publishes the car's status
    every ``SafetyParams.member_period`` s (the coordinator declares a car whose status stops for
    ``lost_after`` s lost) while the main loop shows progress.
    """

    def __init__(self, session: zenoh.Session, options: CarOptions, log: logging.Logger) -> None:
        from carpush_common.control import CarController

        self.options = o = options
        if not 0 <= o.car_id < o.scenario.robots.count:
            raise CarpushError(
                f"--id {o.car_id} is not a car of this scenario (0..{o.scenario.robots.count - 1})"
            )
        self.session = session
        self.fleet = o.fleet
        self.id = o.car_id
        self.role = f"car/{o.car_id}"
        refuse_a_twin(session, keys.alive_car(o.fleet, o.car_id), self.role)
        self.scenario = o.scenario
        self.car = o.scenario.robots.car
        self.params = o.params
        self.safety = o.safety if o.safety is not None else SafetyParams()
        self.log = log
        self.drops = transport.DropCounter(log)
        # every car's pose estimate from its measured pose and odometry (own and formation)
        self._estimator = FleetPoseFilter(o.estimator or EstimatorParams(), self.car.wheelbase)
        self._cv = threading.Condition()
        self._states: dict[int, msg.CarState] = {}
        self._object: msg.ObjectState | None = None
        self._logged_stale: tuple[str, ...] = ()
        self.agent = CarAgent(
            o.car_id,
            lambda seed: CarController(self.car, o.params, seed=seed),
            o.params.dt,
            o.hold_after,
            self.safety,
            push_noise_scale=o.params.push_noise_scale,
            make_drive=None if o.drive is None else partial(DriveAdapter, o.drive, self.car),
        )
        self._notice = LapseNotice(self.safety)
        self._triggers: queue.Queue[tuple[msg.ClockMode, int, tuple[int, ...], str]] = queue.Queue(
            256
        )
        self._decision = CarDecision(0.0, 0.0, "idle")
        self._commands = 0
        self._last_tick = -1
        self._last_handled: tuple[str, int] = ("", -1)  # (mission, tick) answered last
        self._progress = time.monotonic()  # the main loop's last sign of life
        self._last_status_tick = 0
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self.compute_times: deque[float] = deque(maxlen=20_000)
        members = Members(o.scenario.robots.count, drivers=True)
        self.link = FleetLink(session, o.fleet, self.role, o.secret, members, log, self.drops)
        self._pub_cmd = self.link.publisher(
            keys.car_cmd(o.fleet, o.car_id), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._pub_status = self.link.publisher(keys.car_status(o.fleet, o.car_id))
        self._pub_estop = self.link.publisher(
            keys.estop(o.fleet), congestion_control=zenoh.CongestionControl.BLOCK
        )
        link = self.link
        link.subscribe(keys.car_state_all(o.fleet), self._on_state, capacity=128)
        link.subscribe(keys.object_state(o.fleet), self._on_object, capacity=16)
        link.subscribe(
            keys.car_reference(o.fleet, o.car_id),
            self._on_reference,
            capacity=16,
            max_bytes=REFERENCE_LANE_BYTES,
        )
        link.subscribe(keys.clock(o.fleet), self._on_clock, capacity=32)
        link.subscribe(keys.clock_ack(o.fleet), self._on_ack, capacity=64)
        self._heartbeats = link.channel(keys.mission_heartbeat(o.fleet))
        link.subscribe(keys.estop(o.fleet), self._on_estop, capacity=32, open_to_strangers=True)
        link.subscribe(keys.estop_release(o.fleet), self._on_release, capacity=16)
        self.agent.gate.bind(self.role, link.epoch)
        self.twins = TwinWatch(
            link, keys.car_status(o.fleet, o.car_id), self._on_twin, message=msg.CarStatus
        )
        link.start()
        self._token = session.liveliness().declare_token(keys.alive_car(o.fleet, o.car_id))

    # ---------------------------------------------------------------------------------------
    # handlers (the fleet link's worker thread; heartbeats: the main loop's beat)

    def _on_state(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.CarState, rx.key, rx.payload)
        if m is None:
            return
        car = keys.car_id_of(self.fleet, rx.key)
        if car != m.car or m.car >= self.scenario.robots.count:
            self.drops.drop(rx.key, f"car id {m.car} does not match the key")
            return
        if m.wall > 0.0:  # the sender stamped its wall clock (0: not); one machine, one clock
            self.link.profile.add("delivery", max(0.0, time.time() - m.wall))
            self.link.profile.count("states")
        with self._cv:
            self._states[m.car] = m
            self._cv.notify_all()

    def _on_object(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.ObjectState, rx.key, rx.payload)
        if m is not None:
            with self._cv:
                self._object = m

    def _stale(self, t: float) -> tuple[str, ...]:
        """The stale poses at fleet time ``t`` (the car's state's), by their own stamps: every
        car's (the formation) and the object's, once one was heard."""
        cars = [
            0.0
            if (s := self._states.get(i)) is None
            else pose_age(t, s.t if s.pose_t is None else s.pose_t)
            for i in range(self.scenario.robots.count)
        ]
        o = self._object
        obj = None if o is None else pose_age(t, o.t if o.pose_t is None else o.pose_t)
        return stale_poses(cars, obj, self.agent.pose_watch)

    def _on_reference(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.SegmentReference, rx.key, rx.payload)
        if m is None:
            return
        if m.car != self.id:
            self.drops.drop(rx.key, f"reference for car {m.car} on car {self.id}")
            return
        # the mission's first heartbeat went out before its first reference: take it first
        self._take_heartbeats(time.monotonic())
        with self._cv:
            verdict = self.agent.reference(m)
            self._cv.notify_all()
        if verdict in ("not_live", "too_old"):
            self.drops.drop(rx.key, f"reference {m.ref_id} of mission {m.mission}: {verdict}")

    def _on_clock(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.ClockTick, rx.key, rx.payload)
        if m is None:
            return
        self.agent.gate.set_lockstep(m.mode == "lockstep")
        if m.mode == "realtime":
            self._trigger(("realtime", m.tick, (), ""))

    def _on_ack(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.TickAck, rx.key, rx.payload)
        if m is not None:
            self._trigger(("lockstep", m.tick, m.ref_ids, m.mission))

    def _trigger(self, item: tuple[msg.ClockMode, int, tuple[int, ...], str]) -> None:
        try:
            self._triggers.put_nowait(item)
        except queue.Full:
            self.drops.drop(keys.clock(self.fleet), "more ticks queued than the car can answer")

    def _on_heartbeat(self, rx: Received) -> None:
        with self._cv:
            heard = hear_heartbeat(
                self.drops, rx, self.agent.heartbeat, self._notice, self.link.strangers
            )
            self._cv.notify_all()
        if heard is None:
            return
        heard.log_change(self.log, self.agent.gate.lease.longest_gap)
        if heard.again is not None:
            self._report_lapse(heard.again)

    def _take_heartbeats(self, now: float) -> None:
        for rx in self._heartbeats.take(now):
            self._on_heartbeat(rx)

    def _on_estop(self, rx: Received) -> None:
        m = stop_message(self.drops, rx, engage=True)
        if m is None:
            return
        with self._cv:
            verdict = self.agent.engage(m.source, m.reason, m.lease, rx.at)
        if verdict == "engaged":
            # answer at once: the sim zeroes commands too, this makes the car's own view agree
            tick = max(self._last_tick, 0)
            self._pub_cmd.put(msg.CarCommand(car=self.id, tick=tick, speed=0.0, steer=0.0).encode())
            self.log.warning("emergency stop from %s: %s", m.source, m.reason)

    def _on_release(self, rx: Received) -> None:
        m = stop_message(self.drops, rx, engage=False)
        if m is None:
            return
        with self._cv:
            was = self.agent.gate.stop is not None
            foreign = self.agent.gate.foreign
            released = self.agent.release(m.lease, rx.at, m.epochs)
            foreign = self.agent.gate.foreign > foreign
        if foreign:
            self.link.strangers.drop(rx.key, foreign_reason(m.lease))
        if released and was:
            self.log.info("emergency stop released for lease %d", m.lease)

    # ---------------------------------------------------------------------------------------
    # the lease, the heartbeat

    def _on_twin(self, nonce: bytes) -> None:
        """Another process answers as this car: both stop the fleet and say so (the coordinator
        fails the mission naming them)."""
        why = f"{self.role} runs twice (incarnations {self.link.epoch_text}, {nonce.hex()[:8]})"
        with self._cv:
            self.agent.engage(self.role, why, 0, time.monotonic())
        self.log.error("%s: stopping the fleet", why)
        self._pub_estop.put(
            msg.EmergencyStop(source=self.role, reason=msg.clean_text(why), t=0.0).encode()
        )

    def _report_lapse(self, lapse: Lapse) -> None:
        self.log.warning("%s: commanding zero, references dropped", lapse.describe())
        self._pub_estop.put(
            msg.EmergencyStop(
                source=self.role, reason=msg.clean_text(lapse.describe()), t=0.0, lease=lapse.lease
            ).encode()
        )

    def beat(self) -> None:
        """The main loop's round: check the lease, show progress to the heartbeat thread."""
        now = time.monotonic()
        self._take_heartbeats(now)  # what arrived, before judging the lease
        with self._cv:
            lapse = self.agent.check(now)
            if lapse is not None:
                self._notice.lapsed(lapse, now)
        if lapse is not None:
            self._report_lapse(lapse)
        self._progress = now

    def _heartbeat_loop(self) -> None:
        withheld = False
        while not self._hb_stop.wait(self.safety.member_period):
            stalled = time.monotonic() - self._progress > MAIN_LOOP_STALL
            if stalled and not withheld:
                self.log.error("main loop stalled for %.1f s: heartbeat withheld", MAIN_LOOP_STALL)
            withheld = stalled
            if not stalled:
                with contextlib.suppress(zenoh.ZError):
                    self._publish_status()

    def start_heartbeat(self) -> None:
        if self._hb_thread is None:
            self._hb_thread = threading.Thread(
                target=self._heartbeat_loop, name="heartbeat", daemon=True
            )
            self._hb_thread.start()

    def _wait_for(self, predicate: Any, timeout: float) -> bool:
        """Wait for ``predicate`` (under the lock) at most ``timeout`` s, beating meanwhile."""
        deadline = time.monotonic() + timeout
        while True:
            with self._cv:
                left = deadline - time.monotonic()
                if self._cv.wait_for(predicate, min(max(left, 0.0), self.safety.member_period)):
                    return True
            if left <= 0:
                return False
            self.beat()

    # ---------------------------------------------------------------------------------------
    # the tick

    def _states_ready(self, mode: msg.ClockMode, tick: int) -> bool:
        """Lockstep: every car's state of ``tick`` (the formation term reads them all, which
        keeps a run deterministic); real time: this car's state of ``tick`` or later."""
        if mode == "lockstep":
            return all(
                (s := self._states.get(i)) is not None and s.tick == tick
                for i in range(self.scenario.robots.count)
            )
        own = self._states.get(self.id)
        return own is not None and own.tick >= tick

    def handle(
        self, mode: msg.ClockMode, tick: int, ref_ids: tuple[int, ...], mission: str = ""
    ) -> None:
        if (mission, tick) == self._last_handled:
            return  # repeated (ticks restart after a reset; the mission tells trials apart)
        t_start = time.perf_counter()
        states_ready = self._wait_for(lambda: self._states_ready(mode, tick), STATE_WAIT)
        self.link.profile.add("wait states", time.perf_counter() - t_start)
        if not states_ready:
            own = self._states.get(self.id)
            if own is None or (mode == "lockstep" and own.tick != tick):
                self.log.warning("tick %d: states did not arrive; skipping", tick)
                return
        lockstep = mode == "lockstep"
        want = (ref_ids[self.id] if self.id < len(ref_ids) else -1) if lockstep else -1
        if (
            lockstep
            and want >= 0
            and not self._wait_for(lambda: self.agent.has(mission, want), STATE_WAIT)
        ):
            self.log.warning("tick %d: reference %d did not arrive; holding", tick, want)
            want = -1
        t_decide = time.perf_counter()
        with self._cv:
            state = self._states[self.id]
            now = {i: s for i, s in self._states.items() if s.tick == state.tick}
            # this car's odometry through its learned drive (the others' as they report it)
            odometry = {i: (s.t, s.pose, s.speed, s.steer) for i, s in now.items()}
            odometry[self.id] = (state.t, state.pose, *self.agent.actual(state.speed, state.steer))
            estimates = self._estimator.update(odometry)
            others = {i: estimates[i] for i in now if i != self.id}
            try:
                d = self.agent.decide(
                    estimates[self.id],
                    state.speed,
                    state.steer,
                    state.t,
                    others,
                    mission if lockstep else None,
                    want if lockstep else None,
                    stale=self._stale(state.t),
                    measured=state.pose,
                )
            except ControlError as err:
                # never die on a controller complaint: stop this car, start afresh next tick
                self.log.error("tick %d: controller error, commanding zero: %s", tick, err)
                self.agent.fault()
                d = CarDecision(0.0, 0.0, "idle")
        if self.agent.stale != self._logged_stale:
            self._logged_stale = self.agent.stale
            if self.agent.stale:
                self.log.warning("tick %d: holding: %s", tick, describe_stale(self.agent.stale))
            else:
                self.log.info("tick %d: poses fresh again", tick)
        self._decision = d
        t_encode = time.perf_counter()
        self.link.profile.add("mppi", t_encode - t_decide)
        compute = t_encode - t_start
        self.compute_times.append(compute)
        payload = msg.CarCommand(
            car=self.id, tick=tick, speed=d.speed, steer=d.steer, compute_s=compute
        ).encode()
        self.link.profile.add("encode", time.perf_counter() - t_encode)
        self._pub_cmd.put(payload)
        self.link.profile.count("commands")
        self._commands += 1
        self._last_tick = tick
        self._last_status_tick = tick
        self._last_handled = (mission, tick)

    def _publish_status(self) -> None:
        d = self._decision
        self._pub_status.put(
            msg.CarStatus(
                car=self.id,
                state=self.agent.state,
                ref_id=d.ref_id,
                tick=max(self._last_status_tick, 0),
                tracking_error_m=min(d.tracking_error, 1e5),
                decode_errors=self.drops.total,
                commands=self._commands,
                strangers=self.link.strangers.total,
                lease_floor=self.agent.gate.lease.highest,
                wall=time.time(),
            ).encode()
        )

    def run(self, stop: transport.StopFlag) -> None:
        self.start_heartbeat()
        print("READY", flush=True)
        while not stop:
            self.beat()
            t0 = time.perf_counter()
            try:
                mode, tick, ref_ids, mission = self._triggers.get(
                    timeout=self.safety.member_period / 2
                )
            except queue.Empty:
                continue
            self.link.profile.add("wait tick", time.perf_counter() - t0)
            if mode == "realtime":
                # behind: answer only the newest tick
                while True:
                    try:
                        mode, tick, ref_ids, mission = self._triggers.get_nowait()
                    except queue.Empty:
                        break
            self.handle(mode, tick, ref_ids, mission)

    def close(self) -> None:
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=2.0)
        self.link.close()
        self._token.undeclare()


def main(argv: list[str] | None = None) -> int:
    parser = transport.cli_parser("carpush car", __doc__)
    parser.add_argument("scenario", type=Path, help="scenario TOML file")
    parser.add_argument("--id", type=int, required=True, help="car id, 0..N-1")
    parser.add_argument("--samples", type=int, default=None, help="MPPI samples")
    parser.add_argument("--horizon", type=int, default=None, help="MPPI horizon (steps)")
    parser.add_argument(
        "--hold-after", type=float, default=0.5, help="s after the reference ends: zero speed"
    )
    parser.add_argument(
        "--no-drive-adapt",
        action="store_true",
        help="trust the car model: no online speed-gain and steering-offset estimate, no start "
        "strategy (for comparisons)",
    )
    add_sensing_args(parser)
    flags.add_transport_args(parser)
    add_membership_args(parser)
    parser.add_argument("--verbose", action="store_true", help="log at debug level")
    args = parser.parse_args(argv)
    log = transport.setup_logging(f"car{args.id}", args.verbose)
    stop = transport.StopFlag().install()
    transport.limit_torch_threads()
    try:
        scenario = load_scenario(args.scenario)
        over: dict[str, int] = {}
        if args.samples is not None:
            over["num_samples"] = args.samples
        if args.horizon is not None:
            over["horizon"] = args.horizon
        params = MppiParams(**over)  # type: ignore[arg-type]
        estimator = EstimatorParams.for_sensing(sensing_from_args(args, scenario))
        cfg, secret, safety = member_settings(args)
    except CarpushError as err:
        log.error("%s", err)
        return 2
    log.info("pose estimator: %s", estimator)

    def summary(service: CarService) -> None:
        ct = np.array(service.compute_times) * 1000.0
        if ct.size:
            log.info(
                "%d commands, compute p50 %.2f ms p99 %.2f ms (last %d), dropped %d malformed, "
                "ignored %d from strangers",
                service._commands,
                float(np.percentile(ct, 50)),
                float(np.percentile(ct, 99)),
                ct.size,
                service.drops.total,
                service.link.strangers.total,
            )

    options = CarOptions(
        fleet=args.fleet,
        car_id=args.id,
        scenario=scenario,
        params=params,
        hold_after=args.hold_after,
        secret=secret,
        safety=safety,
        estimator=estimator,
        drive=None if args.no_drive_adapt else DriveAdaptParams(),
    )
    return serve(
        cfg,
        stop,
        log,
        f"car {args.id}",
        lambda session: CarService(session, options, log),
        summary,
    )


if __name__ == "__main__":
    sys.exit(main())
