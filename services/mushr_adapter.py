"""``carpush mushr --id N``: the onboard adapter between the fleet and one real MuSHR car.

It takes the sim's place for its car, so that ``carpush car --id N`` cannot tell a real car from a
simulated one:

- subscribes to the car's command key, the coordinator's mission heartbeat and the fleet's
  emergency stop and its release (only the fleet's members count: docs/safety.md);
- drives the car through its command mux every ``1 / --rate`` s (50 Hz; the mux times an input
  out after 0.2 s): the latest command, clamped to the car's limits, zero speed once it is older
  than ``--command-timeout`` (0.2 s) or without a live mission lease (a heartbeat at most 0.25 s
  old; a lapse is over for good and told to the fleet), and zeros on the mux's *safety* input (it
  outranks teleop and navigation) from an emergency stop until the coordinator releases it for
  a new mission;
- answers every fleet clock tick with the car's ``CarState`` at the sim's key: the pose topic's
  ``base_link`` pose moved to the rear axle (``--rear-axle-offset``, -0.158 m along the heading),
  the VESC odometry's speed, the steering last commanded, and the pose's stamp (``pose_t``: a
  pose that stopped updating keeps its stamp, so the fleet holds for a stale pose rather than
  taking the adapter for lost); zero speed once the pose is older than ``--pose-timeout``;
- declares the liveliness token ``carpush-alive/<fleet>/driver/<id>``, and latches the emergency
  stop (and ends the mission's lease) when the coordinator's token, once seen, goes away.

A real fleet has no simulator, so ``carpush mushr --world`` runs the sim's other duties on the
base station: the fleet clock (``ClockTick``, mode "realtime", every ``--period`` s), the object's
state from motion capture (``--object-topic``), resets (a new epoch; real cars are not moved)
and the ``sim`` liveliness token the coordinator waits for.

``--check`` is the dry run of a car before it may move (services/mushr_check.py).

Backends: ``ros1`` (rospy) and ``ros2`` (rclpy), services/mushr_ros.py, imported only when
chosen, and ``loopback`` (services/mushr_loopback.py): the stand-in MuSHR car in process, for
tests and bench runs without a car. Malformed samples are logged, counted and dropped.

This entry point runs on a car's ROS Python, 3.8 or newer, with only zenoh and msgpack besides the
ROS client (docs/real-cars.md): run it as ``python -m services.mushr_adapter``; keep it and what
it imports Python 3.8 compatible and free of numpy (tests/test_onboard_python.py checks).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import zenoh

from carpush_common.config import CarModel, Scenario, load_scenario
from carpush_common.control.params import MppiParams
from carpush_common.errors import CarpushError, DecodeError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Members
from carpush_common.fleet.preflight import passed, report
from carpush_common.fleet.safety import Lapse, LapseNotice, SafetyParams, StopReport
from carpush_common.onboard.driver import DriveOutput, ObjectTracker, OnboardDriver, OnboardParams
from services import flags, transport
from services.flags import add_membership_args
from services.fleet_link import (
    FleetLink,
    Received,
    TwinWatch,
    foreign_reason,
    hear_heartbeat,
    load_secret,
    refuse_a_twin,
    safety_from_env,
    stop_message,
)
from services.mushr_ros import (
    CAR_NAME,
    NAVIGATION_TOPIC,
    OBJECT_TOPIC,
    ODOM_TOPIC,
    POSE_TOPIC,
    SAFETY_TOPIC,
    TELEOP_TOPIC,
    Backend,
    Topics,
    make_backend,
)
from services.service_main import S, serve

BACKENDS = ("loopback", "ros1", "ros2")


# --------------------------------------------------------------------------------------------
# the car adapter


class MushrAdapter:
    """One car's adapter: the zenoh side around an :class:`OnboardDriver` and a backend."""

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        car_id: int,
        car: CarModel,
        params: OnboardParams,
        backend: Backend,
        log: logging.Logger,
        secret: bytes | None = None,
        n_cars: int | None = None,
        safety: SafetyParams | None = None,
    ) -> None:
        if not 0 <= car_id < msg.MAX_CARS:
            raise CarpushError(f"--id {car_id} is not a car id (0..{msg.MAX_CARS - 1})")
        self.session = session
        self.fleet = fleet
        self.id = car_id
        self.role = f"driver/{car_id}"
        refuse_a_twin(session, keys.alive_driver(fleet, car_id), self.role)
        self.driver = OnboardDriver(car, params, safety)
        self.backend = backend
        self.log = log
        self.drops = transport.DropCounter(log)
        self.states_sent = 0
        self.states_missing = 0  # clock ticks answered with no state (no pose yet)
        self._wake = threading.Event()
        self._last_reason = ""
        self._notice = LapseNotice(safety)
        self._stop = StopReport()
        members = Members(max(n_cars or 0, car_id + 1), drivers=True)
        self.link = link = FleetLink(session, fleet, self.role, secret, members, log, self.drops)
        self._pub_state = link.publisher(keys.car_state(fleet, car_id))
        self._pub_estop = link.publisher(
            keys.estop(fleet), congestion_control=zenoh.CongestionControl.BLOCK
        )
        link.subscribe(keys.car_cmd(fleet, car_id), self._on_command, capacity=32)
        self._heartbeats = link.channel(keys.mission_heartbeat(fleet))
        link.subscribe(keys.estop(fleet), self._on_estop, capacity=32, open_to_strangers=True)
        link.subscribe(keys.estop_release(fleet), self._on_release, capacity=16)
        link.subscribe(keys.clock(fleet), self._on_clock, capacity=32)
        self.driver.bind(self.role, link.epoch)
        self.twins = TwinWatch(
            link, keys.car_state(fleet, car_id), self._on_twin, message=msg.CarState
        )
        link.start()
        backend.start(self._on_pose, self._on_speed)
        self._token = session.liveliness().declare_token(keys.alive_driver(fleet, car_id))
        # a coordinator seen and then gone (killed, crashed, link lost) latches the e-stop until
        # a coordinator releases it, like the sim does: nobody is watching the mission any more
        self._coordinator_seen = False
        self.watch = transport.LivelinessWatch(
            session, fleet, self._on_liveliness, members, link.strangers
        )
        self._closed = False

    # callbacks (zenoh and ROS threads)

    def _on_command(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.CarCommand, rx.key, rx.payload)
        if m is None:
            return
        if m.car != self.id:
            self.drops.drop(rx.key, f"command for car {m.car} on car {self.id}")
            return
        # a lease that starts drops the commands from before it: take its heartbeat first
        for hb in self._heartbeats.take(time.monotonic()):
            self._on_heartbeat(hb)
        self.driver.command(m.speed, m.steer, rx.at)

    def _on_heartbeat(self, rx: Received) -> None:
        heard = hear_heartbeat(
            self.drops, rx, self.driver.heartbeat, self._notice, self.link.strangers
        )
        if heard is None:
            return
        heard.log_change(self.log)
        if heard.again is not None:
            self._tell_lapse(heard.again)

    def _on_estop(self, rx: Received) -> None:
        m = stop_message(self.drops, rx, engage=True)
        if m is None:
            return
        was = self.driver.estopped
        if self.driver.engage_estop(f"{m.source}: {m.reason}", m.lease, rx.at) and not was:
            self._wake.set()  # zeros now, not at the next period
            self.log.warning("emergency stop from %s: %s", m.source, m.reason)

    def _on_release(self, rx: Received) -> None:
        m = stop_message(self.drops, rx, engage=False)
        if m is None:
            return
        was = self.driver.estopped
        if not self.driver.release_estop(m.lease, rx.at, m.epochs):
            if m.epoch_of(self.role) != self.link.epoch and self.link.epoch is not None:
                self.link.strangers.drop(rx.key, foreign_reason(m.lease))
        elif was:
            self.log.warning("emergency stop released by %s (lease %d)", m.source, m.lease)

    def _on_liveliness(self, service: str, alive: bool) -> None:
        if service != "coordinator":
            return
        if alive:
            self._coordinator_seen = True
            self.log.info("coordinator alive")
        elif self._coordinator_seen:
            self.driver.coordinator_lost(time.monotonic())
            self._wake.set()
            self.log.warning(
                "coordinator lost: zeros on the safety input at %.3f (monotonic) until a release",
                time.monotonic(),
            )

    def _on_twin(self, nonce: bytes) -> None:
        """Another process answers as this car's adapter: both hold the car and stop the fleet."""
        why = f"{self.role} runs twice (incarnations {self.link.epoch_text}, {nonce.hex()[:8]})"
        self.driver.engage_estop(why, 0, time.monotonic())
        self._wake.set()
        self.log.error("%s: zeros on the safety input, stopping the fleet", why)
        self._pub_estop.put(
            msg.EmergencyStop(source=self.role, reason=msg.clean_text(why), t=0.0).encode()
        )

    def _tell_lapse(self, lapse: Lapse) -> None:
        self.log.warning("%s: zero speed at %.3f (monotonic)", lapse.describe(), time.monotonic())
        self._pub_estop.put(
            msg.EmergencyStop(
                source=self.role, reason=msg.clean_text(lapse.describe()), t=0.0, lease=lapse.lease
            ).encode()
        )

    def _on_clock(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.ClockTick, rx.key, rx.payload)
        if m is None:
            return
        state = self.driver.state(self.id, m.tick, m.t, time.monotonic())
        if state is None:
            self.states_missing += 1
            n = self.states_missing
            if n <= 3 or (n & (n - 1)) == 0:
                self.log.warning("tick %d: no pose yet, no state sent (%d so far)", m.tick, n)
            return
        self._pub_state.put(msg.replace(state, wall=time.time()).encode())
        self.states_sent += 1

    def _on_pose(self, position: Sequence[float], orientation: Sequence[float]) -> None:
        if not self.driver.pose(position, orientation, time.monotonic()):
            n = self.driver.counters.rejected_poses
            if n <= 3 or (n & (n - 1)) == 0:
                self.log.warning("rejected pose #%d: %s %s", n, position, orientation)

    def _on_speed(self, speed: float) -> None:
        self.driver.measured_speed(speed, time.monotonic())

    # main loop

    def step(self) -> DriveOutput:
        """Hand one drive command to the car now (and tell the fleet of a lapsed lease)."""
        now = time.monotonic()
        for rx in self._heartbeats.take(now):  # what arrived, before the lease is judged
            self._on_heartbeat(rx)
        out = self.driver.output(now)
        self.backend.drive(out)
        seen = self.driver.measured(now)
        if out.reason != self._last_reason:
            self.log.info("drive: %s at %.3f (monotonic)", out.reason, now)
            if self._last_reason == "command" and seen is not None:
                self._stop.stopped(now, [seen[0]])
            self._last_reason = out.reason
        if seen is not None and (rest := self._stop.step(now, [seen[0]], [seen[1]])):
            self.log.info(
                "car at rest %.3f s after its drive went to zero, %.3f m driven since", *rest
            )
        for lapse in self.driver.take_lapses():
            if lapse.cause == "timeout":  # a lost coordinator's token was logged already
                self._tell_lapse(self._notice.lapsed(lapse, now))
        return out

    def run(self, stop: transport.StopFlag) -> None:
        print("READY", flush=True)
        period = self.driver.period
        nxt = time.monotonic()
        while not stop:
            self.step()
            nxt += period
            now = time.monotonic()
            if nxt < now - period:  # fell behind (a stall): restart the schedule
                nxt = now
            self._wake.wait(max(0.0, nxt - now))
            self._wake.clear()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.link.close()
        self.watch.close()
        self._token.undeclare()
        self.backend.close()


# --------------------------------------------------------------------------------------------
# the world bridge (base station)


class WorldBridge:
    """The sim's non-car duties for a real fleet: clock, object state, resets, ``sim`` token."""

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        period: float,
        tracker: ObjectTracker,
        source: Backend,
        log: logging.Logger,
        secret: bytes | None = None,
        n_cars: int | None = None,
    ) -> None:
        if not (math.isfinite(period) and 0.005 <= period <= 1.0):
            raise CarpushError(f"--period must be in [0.005, 1] s, got {period}")
        self.session = session
        self.fleet = fleet
        self.period = period
        self.tracker = tracker
        self.source = source
        self.log = log
        self.drops = transport.DropCounter(log)
        self.epoch = 0
        self.tick = 0
        self._t0 = time.monotonic()
        self.objects_missing = 0
        members = Members(n_cars or msg.MAX_CARS, drivers=True)
        self.link = FleetLink(session, fleet, "sim", secret, members, log, self.drops)
        self._pub_object = self.link.publisher(keys.object_state(fleet))
        self._pub_clock = self.link.publisher(
            keys.clock(fleet), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._reset_q = session.declare_queryable(
            keys.sim_reset(fleet), zenoh.handlers.FifoChannel(16)
        )

        def on_pose(position: Sequence[float], orientation: Sequence[float]) -> None:
            tracker.pose(position, orientation, time.monotonic())

        source.start(on_pose)
        self._token = session.liveliness().declare_token(keys.alive_sim(fleet))
        self._closed = False

    def _clock(self) -> msg.ClockTick:
        return msg.ClockTick(
            tick=self.tick,
            t=self.tick * self.period,
            period=self.period,
            mode="realtime",
            epoch=self.epoch,
        )

    def publish(self) -> None:
        now = time.monotonic()
        clock = self._clock()
        obj = self.tracker.state(clock.tick, clock.t, now)
        if obj is None:
            self.objects_missing += 1
            n = self.objects_missing
            if n <= 3 or (n & (n - 1)) == 0:
                self.log.warning("tick %d: no object pose yet (%d so far)", clock.tick, n)
        else:
            self._pub_object.put(obj.encode())
        self._pub_clock.put(clock.encode())

    def _serve_resets(self) -> None:
        key = keys.sim_reset(self.fleet)
        while (q := self._reset_q.try_recv()) is not None:
            payload, verdict = self.link.verify_query(q, key)
            if not verdict.ok:
                self.link.refused(key, f"query: {verdict.reason}")
                refusal = msg.Ack(ok=False, reason=msg.clean_text(f"refused: {verdict.reason}"))
                self.link.reply(q, key, refusal.encode())
                continue
            try:
                req = msg.ResetRequest.decode(payload)
            except DecodeError as err:
                self.drops.drop(key, str(err))
                refusal = msg.Ack(ok=False, reason=msg.clean_text(f"malformed reset: {err}"))
                self.link.reply(q, key, refusal.encode())
                continue
            except ImportError as err:  # a reset's car poses are an array: numpy
                self.log.error("cannot decode a reset without numpy (%s): refused", err)
                refusal = msg.Ack(ok=False, reason="world bridge without numpy")
                self.link.reply(q, key, refusal.encode())
                continue
            if len(req.car_poses):
                self.log.warning("reset: real cars are not moved; drive them to their starts")
            self.epoch += 1
            self.tick = 0
            self._t0 = time.monotonic()
            self.log.info(
                "reset %d (seed %d ignored: the real world draws no noise)", self.epoch, req.seed
            )
            self.link.reply(q, key, self._clock().encode())

    def run(self, stop: transport.StopFlag) -> None:
        print("READY", flush=True)
        while not stop:
            self._serve_resets()
            self.publish()
            nxt = self._t0 + (self.tick + 1) * self.period
            now = time.monotonic()
            if nxt < now:  # late: skip the missed ticks, time stays wall time
                self.tick = int((now - self._t0) / self.period)
                nxt = self._t0 + (self.tick + 1) * self.period
            time.sleep(max(0.0, nxt - now))
            self.tick += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.link.close()
        self._reset_q.undeclare()
        self._token.undeclare()
        self.source.close()


# --------------------------------------------------------------------------------------------
# command line


def _triple(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 3 or not all(math.isfinite(p) for p in parts):
        raise argparse.ArgumentTypeError(f"expected X,Y,THETA (three numbers), got {text!r}")
    return (parts[0], parts[1], parts[2])


def car_topics(args: argparse.Namespace) -> Topics:
    """The car's ROS topics: MuSHR's in the namespace ``--car-name``, unless a flag names one."""
    d = Topics.for_car(args.car_name)

    def pick(flag: str | None, default: str | None) -> str | None:
        return default if flag is None else (flag or None)

    topics = dataclasses.replace(
        d,
        pose=pick(args.pose_topic, d.pose) or "",
        odom=pick(args.odom_topic, d.odom),
        cmd=pick(args.cmd_topic, d.cmd),
        safety=pick(args.safety_topic, d.safety),
        teleop=pick(args.teleop_topic, d.teleop),
    )
    if not topics.pose:
        raise CarpushError("--pose-topic must name a topic")
    if not (topics.cmd and topics.safety):
        # without either mux input the first drive (or e-stop) command has nowhere to go
        raise CarpushError("--cmd-topic and --safety-topic must both name a topic")
    return topics


def build_parser() -> argparse.ArgumentParser:
    p = transport.cli_parser("carpush mushr", __doc__)
    p.add_argument(
        "scenario", type=Path, nargs="?", default=None, help="scenario TOML (car limits)"
    )
    p.add_argument("--id", type=int, default=None, help="car id, 0..N-1 (the car adapter)")
    p.add_argument("--world", action="store_true", help="run the base station's world bridge")
    p.add_argument(
        "--backend", choices=BACKENDS, default="ros1", help="how to reach the car (loopback: none)"
    )
    g = p.add_argument_group("ROS topics (defaults: MuSHR's, in the namespace --car-name)")
    g.add_argument(
        "--car-name",
        default=CAR_NAME,
        help="the car's ROS namespace (car; car0, car1... when several cars share a ROS master)",
    )
    g.add_argument("--pose-topic", default=None, help=f"PoseStamped ({POSE_TOPIC})")
    g.add_argument("--odom-topic", default=None, help=f"Odometry ({ODOM_TOPIC}; '' off)")
    g.add_argument("--cmd-topic", default=None, help=f"AckermannDriveStamped ({NAVIGATION_TOPIC})")
    g.add_argument("--safety-topic", default=None, help=f"e-stop zeros ({SAFETY_TOPIC})")
    g.add_argument(
        "--teleop-topic", default=None, help=f"the joystick, watched by --check ({TELEOP_TOPIC})"
    )
    g.add_argument("--node-name", default=None, help="ROS node name (default carpush_mushr_ID)")
    d = OnboardParams()
    a = p.add_argument_group("adapter")
    a.add_argument(
        "--command-timeout",
        type=float,
        default=d.command_timeout,
        metavar="S",
        help="older commands mean zero speed",
    )
    a.add_argument("--rate", type=float, default=d.output_rate, metavar="HZ", help=">= 20")
    a.add_argument(
        "--rear-axle-offset",
        type=float,
        default=d.rear_axle_offset,
        metavar="M",
        help="rear axle ahead of the tracked pose, along the heading",
    )
    a.add_argument(
        "--pose-timeout",
        type=float,
        default=d.pose_timeout,
        metavar="S",
        help="older poses hold the car at zero speed (its state goes on, stamped)",
    )
    a.add_argument(
        "--loopback-pose-pause",
        type=float,
        default=0.0,
        metavar="S",
        help="loopback: SIGUSR1 pauses its pose feed for S s (a motion-capture loss)",
    )
    a.add_argument(
        "--min-speed", type=float, default=None, metavar="MPS", help="0.26 on the current VESC"
    )
    a.add_argument(
        "--start", type=_triple, default=(0.0, 0.0, 0.0), metavar="X,Y,TH", help="loopback car"
    )
    c = p.add_argument_group("dry run (--id N --check: before the car may move)")
    c.add_argument(
        "--check",
        action="store_true",
        help="check the ROS topics and the fleet, drive nothing but safety zeros, exit 0 if fit",
    )
    c.add_argument(
        "--check-seconds", type=float, default=2.0, metavar="S", help="how long the dry run lasts"
    )
    w = p.add_argument_group("world bridge (--world)")
    w.add_argument(
        "--period", type=float, default=MppiParams().dt, metavar="S", help="clock tick period"
    )
    w.add_argument("--object-topic", default=OBJECT_TOPIC, help="PoseStamped of the box")
    w.add_argument(
        "--object-offset",
        type=float,
        default=0.0,
        metavar="M",
        help="object centre ahead of its tracked pose",
    )
    w.add_argument(
        "--object-pose", type=_triple, default=None, metavar="X,Y,TH", help="loopback object"
    )
    flags.add_transport_args(p)
    add_membership_args(p)
    flags.add_insecure_arg(p)
    p.add_argument("--verbose", action="store_true", help="log at debug level")
    return p


class _Setup(NamedTuple):
    """What ``carpush mushr``'s flags say, checked: the flags, the logger, the zenoh config,
    the car (its model, min speed applied), the adapter's parameters, the fleet's secret and
    safety margins, the scenario (None: none given) and its number of cars."""

    args: argparse.Namespace
    log: logging.Logger
    cfg: zenoh.Config
    car: CarModel
    params: OnboardParams
    secret: bytes | None
    safety: SafetyParams
    scenario: Scenario | None


def _setup(args: argparse.Namespace, name: str, log: logging.Logger) -> _Setup:
    """The checked settings of the car or world bridge ``name``; CarpushError."""
    scenario = load_scenario(args.scenario) if args.scenario else None
    car = scenario.robots.car if scenario is not None else CarModel()
    secret = load_secret(args.fleet_secret_file)
    safety = safety_from_env()
    if args.min_speed is not None:
        car = dataclasses.replace(car, min_speed=args.min_speed)
    params = OnboardParams(
        command_timeout=args.command_timeout,
        output_rate=args.rate,
        rear_axle_offset=args.rear_axle_offset,
        pose_timeout=args.pose_timeout,
    )
    cfg = transport.config_from_args(args)
    # on a lab network: mutual TLS, or --insecure
    off_machine = transport.talks_off_machine(cfg)
    transport.require_secure(cfg, f"carpush mushr ({name})", args.insecure, log, off_machine)
    return _Setup(args, log, cfg, car, params, secret, safety, scenario)


def _backend(s: _Setup) -> Backend:
    """The car's (or the world's) ROS backend, or the in-process loopback one."""
    args, log = s.args, s.log
    node = args.node_name or ("carpush_world" if args.world else f"carpush_mushr_{args.id}")
    if args.backend != "loopback":
        topics = Topics(pose=args.object_topic) if args.world else car_topics(args)
        return make_backend(args.backend, node, topics)
    # imported here: the in-process car needs numpy, the ROS path does not
    from services.mushr_loopback import LoopbackCar, StaticPose

    loopback: LoopbackCar | StaticPose
    if args.world:
        loopback = StaticPose(args.object_pose or (0.0, 0.0, 0.0))
    else:
        real = s.scenario.actuation.for_car(args.id) if s.scenario is not None else None
        loopback = LoopbackCar(s.car, args.start, s.params.rear_axle_offset, real=real)
    if args.loopback_pose_pause > 0.0:
        pause = args.loopback_pose_pause

        def on_usr1(signum: int, frame: object) -> None:
            loopback.pause_poses(pause)
            log.warning("loopback: pose feed paused for %.2f s (SIGUSR1)", pause)

        signal.signal(signal.SIGUSR1, on_usr1)
    return loopback


def _check(s: _Setup, backend: Backend) -> int:
    """``--check``: the dry run (exit 0 when every required check passed, else 1)."""
    from services.mushr_check import dry_run
    from services.mushr_ros import RosBackend

    assert isinstance(backend, RosBackend)  # the loopback ones were refused above
    args = s.args
    checks = dry_run(
        s.cfg, args.fleet, args.id, s.car, s.params, backend, s.log, window=args.check_seconds
    )
    print(report(checks), flush=True)
    return 0 if passed(checks) else 1


def _serve_world(s: _Setup, backend: Backend, stop: transport.StopFlag) -> int:
    """``--world``: the world bridge until ``stop``."""
    args, log = s.args, s.log
    n_cars = s.scenario.robots.count if s.scenario is not None else None
    tracker = ObjectTracker(args.object_offset, s.params.pose_timeout)

    def world_summary(world: WorldBridge) -> None:
        log.info(
            "%d ticks, %d without an object pose, %d poses rejected, %d malformed dropped",
            world.tick,
            world.objects_missing,
            tracker.rejected,
            world.drops.total,
        )

    return serve(
        s.cfg,
        stop,
        log,
        "the world bridge",
        owning(
            backend,
            lambda session: WorldBridge(
                session, args.fleet, args.period, tracker, backend, log, s.secret, n_cars
            ),
        ),
        world_summary,
    )


def _serve_car(s: _Setup, backend: Backend, stop: transport.StopFlag) -> int:
    """``--id N``: car N's adapter until ``stop``."""
    args, log = s.args, s.log
    n_cars = s.scenario.robots.count if s.scenario is not None else None

    def adapter_summary(adapter: MushrAdapter) -> None:
        c = adapter.driver.counters
        # leave the car stopped: zeros on the safety input (the mux holds them 0.2 s)
        adapter.driver.engage_estop("adapter stopped", 0, time.monotonic())
        adapter.step()
        log.info(
            "%d commands, %d states sent, %d ticks without a pose, %d stale outputs, "
            "%d without a mission, %d e-stop outputs, %d lapses, %d poses rejected, "
            "dropped %d malformed, ignored %d from strangers",
            c.commands,
            adapter.states_sent,
            adapter.states_missing,
            c.stale_outputs,
            c.no_mission_outputs,
            c.estop_outputs,
            c.lapses,
            c.rejected_poses,
            adapter.drops.total,
            adapter.link.strangers.total,
        )

    return serve(
        s.cfg,
        stop,
        log,
        f"car {args.id}'s adapter",
        owning(
            backend,
            lambda session: MushrAdapter(
                session,
                args.fleet,
                args.id,
                s.car,
                s.params,
                backend,
                log,
                s.secret,
                n_cars,
                s.safety,
            ),
        ),
        adapter_summary,
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.world == (args.id is not None):
        print(
            "carpush mushr: give either --id N (a car) or --world (the base station)",
            file=sys.stderr,
        )
        return 2
    name = "world" if args.world else f"mushr{args.id}"
    log = transport.setup_logging(name, args.verbose)
    stop = transport.StopFlag().install()
    try:
        setup = _setup(args, name, log)
        backend = _backend(setup)
        if args.check and (args.world or args.backend == "loopback"):
            raise CarpushError("--check is the dry run of a ROS car: --id N --backend ros1|ros2")
    except CarpushError as err:
        log.error("%s", err)
        return 2
    if args.check:
        return _check(setup, backend)
    if args.world:
        return _serve_world(setup, backend, stop)
    return _serve_car(setup, backend, stop)


def owning(backend: Backend, build: Callable[[zenoh.Session], S]) -> Callable[[zenoh.Session], S]:
    """``build``, closing ``backend`` when it fails (once built, the service closes it)."""

    def built(session: zenoh.Session) -> S:
        try:
            return build(session)
        except CarpushError:
            backend.close()
            raise

    return built


if __name__ == "__main__":
    sys.exit(main())
