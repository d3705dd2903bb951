"""``carpush sim SCENARIO.toml``: the MuJoCo world as a fleet service.

Publishes every car's state, the object's state and a clock tick each control period; applies
the cars' commands. Two modes:

- lockstep (default): after publishing tick k the sim waits for the coordinator's TickAck for k
  (so no sim time passes while nobody runs a mission, or while the coordinator plans), then for
  the tick-k command of every live car (liveliness tokens), at most ``--command-timeout`` wall
  seconds; a car without one is driven at zero speed for that step. Deterministic for a seed and
  faster than real time.
- real time (``--realtime``): one step every period on ``time.monotonic()``, the latest command
  of each car wins; a command older than ``--watchdog`` seconds means zero speed.

Every command is zero unless the coordinator's mission lease is live (its heartbeat, at most
0.2 s old; docs/safety.md) and the e-stop latch is released. The latch engages on an emergency
stop from anyone or when the coordinator's liveliness token goes away, and only the coordinator
releases it, as it starts a new mission (a reset does not). A lapsed lease is over for good and
the sim tells the fleet (an e-stop about that lease). After any stop a lockstep sim keeps
stepping on its own until every car has stopped (for at most 10 s of sim time:
:class:`carpush_common.sim.lockstep.SettleRule`). Resets and statistics are served as queries
(``carpush/<fleet>/sim/reset``, ``.../sim/stats``) to members of the fleet only.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from carpush_common.config import (
    CarActuation,
    Scenario,
    SensingParams,
    load_scenario,
    sensing_preset,
)
from carpush_common.errors import CarpushError, DecodeError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Members
from carpush_common.fleet.safety import DriveGate, Lapse, LapseNotice, SafetyParams, StopReport
from carpush_common.kinematics import STALE_COMMAND_TIMEOUT
from carpush_common.mission.plan_legs import initial_car_poses, sample_plan_path
from carpush_common.sim.lockstep import SETTLE_LIMIT_S, CommandGate, SettleRule
from carpush_common.sim.params import SimParams, TrialNoise
from carpush_common.sim.sensing import PoseSensor
from services import flags, transport
from services.flags import add_membership_args, add_noise_args, add_world_args
from services.fleet_link import (
    FleetLink,
    Received,
    foreign_reason,
    hear_heartbeat,
    member_settings,
    stop_message,
)
from services.service_main import serve
from services.world_args import Mismatch, parse_actuation, parse_mismatch, with_actuation

MAX_LATENCIES = 100_000  # command latencies kept for the statistics (the newest)


def sensing_from_args(args: argparse.Namespace, scenario: Scenario) -> SensingParams:
    """The scenario's sensing, or ``--sensing``'s preset, with ``--sensing-latency`` on top."""
    overrides = {} if args.sensing_latency is None else {"latency": args.sensing_latency}
    if args.sensing is not None:
        return sensing_preset(args.sensing, **overrides)
    if overrides:
        return dataclasses.replace(scenario.sensing, **overrides)
    return scenario.sensing


def mismatch_from_args(args: argparse.Namespace) -> Mismatch:
    """SimParams fields of the model-mismatch options."""
    return parse_mismatch(
        args.mass_scale, args.mu_ground_scale, args.mu_contact_scale, args.speed_scale
    )


def actuation_from_args(args: argparse.Namespace, scenario: Scenario) -> CarActuation:
    """The scenario's ``[actuation]`` with the real-car flags on top."""
    overrides = parse_actuation(args.breakaway, args.throttle_accel, args.steer_offset)
    return with_actuation(scenario.actuation, overrides) if overrides else scenario.actuation


def noise_from_args(args: argparse.Namespace) -> TrialNoise:
    return TrialNoise(
        object_pose_std=args.noise_object,
        car_pose_std=args.noise_car,
        mu_ground_rel=args.noise_mu_ground,
        mu_contact_rel=args.noise_mu_contact,
    )


@dataclass(frozen=True, kw_only=True)
class SimOptions:
    """How one simulator service runs (``carpush sim``'s flags): ``command_timeout`` s a lockstep
    tick waits for the cars' commands, ``watchdog`` s after which a real-time car's last command
    is stale, ``seed`` the first trial's, ``video`` a file to render to; the fleet's secret
    (None: nothing sealed or verified), safety margins and pose sensor model."""

    fleet: str
    scenario: Scenario
    params: SimParams
    realtime: bool
    command_timeout: float
    watchdog: float
    seed: int
    video: Path | None = None
    secret: bytes | None = None
    safety: SafetyParams | None = None
    sensing: SensingParams | None = None


class SimService:
    """The simulator's zenoh shell; :meth:`run` is the main loop."""

    def __init__(self, session: zenoh.Session, options: SimOptions, log: logging.Logger) -> None:
        from carpush_common.planning.pipeline import make_plan
        from carpush_common.sim import Simulator

        self.options = o = options
        sensing = o.sensing
        self.session = session
        self.fleet = o.fleet
        self.scenario = o.scenario
        self.n = o.scenario.robots.count
        self.realtime = o.realtime
        self.mode: msg.ClockMode = "realtime" if o.realtime else "lockstep"
        self.command_timeout = o.command_timeout
        self.watchdog = o.watchdog
        self.log = log
        sensing = o.scenario.sensing if sensing is None else sensing
        self.sim = Simulator(o.scenario, o.params)
        # what the fleet measures: every car, then the object (carpush_common.sim.sensing)
        self.sensor = PoseSensor(sensing, self.n + 1, o.seed)
        self.period = o.params.control_period
        plan = make_plan(o.scenario)
        self.default_poses = initial_car_poses(plan, o.scenario.robots.car)
        self._planned_path = sample_plan_path(plan)  # drawn into the video
        self.drops = transport.DropCounter(log)
        self.video_path = o.video
        self._video: Any = None
        self._renderer: Any = None
        self._cv = threading.Condition()
        self.safety = o.safety if o.safety is not None else SafetyParams()
        self.gate = CommandGate(self.n, o.scenario.robots.car, o.watchdog)
        self.drive = DriveGate(self.safety)
        self.drive.set_lockstep(not o.realtime)
        self.settle = SettleRule()
        self._stop = StopReport()
        self._driving = False
        self._stopped_at = 0.0
        self._notice = LapseNotice(self.safety)
        self._ack_tick = -1
        self.tick = 0
        self.epoch = -1  # the startup reset makes it 0
        self._published_at: dict[int, float] = {}
        self._reset_stats()
        members = Members(self.n)
        self.link = FleetLink(session, o.fleet, "sim", o.secret, members, log, self.drops)
        self.watch = transport.LivelinessWatch(
            session, o.fleet, self._on_liveliness, members, self.link.strangers
        )
        # lockstep: a state dropped under congestion would make a run depend on timing (the
        # clock tick already blocks); real time: a late state is worth less than the next one
        states_cc = zenoh.CongestionControl.DROP if o.realtime else zenoh.CongestionControl.BLOCK
        link = self.link
        self._pub_state = [
            link.publisher(keys.car_state(o.fleet, i), congestion_control=states_cc)
            for i in range(self.n)
        ]
        self._pub_object = link.publisher(keys.object_state(o.fleet), congestion_control=states_cc)
        self._pub_truth = [
            link.publisher(keys.sim_truth_car(o.fleet, i), congestion_control=states_cc)
            for i in range(self.n)
        ]
        self._pub_truth_object = link.publisher(
            keys.sim_truth_object(o.fleet), congestion_control=states_cc
        )
        self._pub_clock = link.publisher(
            keys.clock(o.fleet), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._pub_estop = link.publisher(
            keys.estop(o.fleet), congestion_control=zenoh.CongestionControl.BLOCK
        )
        link.subscribe(keys.car_cmd_all(o.fleet), self._on_command, capacity=16 * self.n)
        link.subscribe(keys.clock_ack(o.fleet), self._on_ack, capacity=64)
        self._heartbeats = link.channel(keys.mission_heartbeat(o.fleet))
        link.subscribe(keys.estop(o.fleet), self._on_estop, capacity=32, open_to_strangers=True)
        link.subscribe(keys.estop_release(o.fleet), self._on_release, capacity=16)
        self.drive.bind("sim", link.epoch)
        link.start()
        self._reset_q = session.declare_queryable(
            keys.sim_reset(o.fleet), zenoh.handlers.FifoChannel(16)
        )
        self._stats_q = session.declare_queryable(
            keys.sim_stats(o.fleet), zenoh.handlers.FifoChannel(16)
        )
        self.reset(o.seed, self.default_poses)
        self._token = session.liveliness().declare_token(keys.alive_sim(o.fleet))

    # ---------------------------------------------------------------------------------------
    # handlers (the fleet link's worker thread; liveliness on zenoh's)

    def _on_liveliness(self, service: str, alive: bool) -> None:
        if service != "coordinator" or alive:
            with self._cv:
                self._cv.notify_all()
            return
        # nobody watches the mission any more (in real time the cars would drive on)
        with self._cv:
            lapse = self.drive.coordinator_lost("sim", time.monotonic())
            self._cv.notify_all()
        self.log.warning(
            "coordinator lost: every command is zero at %.3f (monotonic) until a new mission's "
            "release",
            time.monotonic(),
        )
        if lapse is not None:
            self._report_lapse(lapse)

    def _report_lapse(self, lapse: Lapse) -> None:
        with self._cv:
            self._notice.lapsed(lapse, time.monotonic())
        self.log.warning(
            "%s: every command is zero at %.3f (monotonic)", lapse.describe(), time.monotonic()
        )
        self._pub_estop.put(
            msg.EmergencyStop(
                source="sim",
                reason=msg.clean_text(lapse.describe()),
                t=self.sim.time,
                lease=lapse.lease,
            ).encode()
        )

    def _on_command(self, rx: Received) -> None:
        car = keys.car_id_of(self.fleet, rx.key)
        m = self.drops.decode_payload(msg.CarCommand, rx.key, rx.payload)
        if m is None:
            return
        if car is None or m.car != car or car >= self.n:
            self.drops.drop(rx.key, f"car id {m.car} does not match the key")
            return
        with self._cv:
            self.gate.command(car, m.tick, m.speed, m.steer, rx.at)
            sent = self._published_at.get(m.tick)
            if sent is not None and m.tick == self.tick:
                self._latencies.append(rx.at - sent)
            self._cv.notify_all()

    def _on_ack(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.TickAck, rx.key, rx.payload)
        if m is None:
            return
        with self._cv:
            self._ack_tick = max(self._ack_tick, m.tick)
            self._cv.notify_all()

    def _on_heartbeat(self, rx: Received) -> None:
        with self._cv:
            heard = hear_heartbeat(
                self.drops, rx, self.drive.heartbeat, self._notice, self.link.strangers
            )
            self._cv.notify_all()
        if heard is None:
            return
        heard.log_change(self.log, self.drive.lease.longest_gap)
        if heard.again is not None:
            self._report_lapse(heard.again)

    def _on_estop(self, rx: Received) -> None:
        m = stop_message(self.drops, rx, engage=True)
        if m is None:
            return
        with self._cv:
            verdict = self.drive.engage(m.source, m.reason, m.lease, rx.at)
            self._cv.notify_all()
        if verdict == "engaged":
            self.log.warning(
                "emergency stop engaged by %s: %s; every command is zero at %.3f (monotonic)",
                m.source,
                m.reason,
                rx.at,
            )

    def _on_release(self, rx: Received) -> None:
        m = stop_message(self.drops, rx, engage=False)
        if m is None:
            return
        with self._cv:
            was = self.drive.stop is not None
            foreign = self.drive.foreign
            released = self.drive.release(m.lease, rx.at, m.epochs)
            foreign = self.drive.foreign > foreign
            self._cv.notify_all()
        if foreign:
            self.link.strangers.drop(rx.key, foreign_reason(m.lease))
        if released and was:
            # every mission starts with one
            self.log.info("emergency stop released by %s: %s", m.source, m.reason)

    # ---------------------------------------------------------------------------------------
    # world

    def reset(self, seed: int, car_poses: np.ndarray) -> None:
        self._close_video()
        self.sim.reset(seed, car_poses)
        self.sensor.reset(seed)
        for e in self.sensor.events:
            self.log.info(
                "sensing %s of bodies %s (the last is the object) at %.2f-%.2f s",
                e.kind,
                ",".join(map(str, e.bodies)),
                e.start,
                e.end,
            )
        with self._cv:
            self.tick = 0
            self.epoch += 1
            self.gate.clear()
            self._ack_tick = -1
            self._published_at.clear()
        self._reset_stats()
        if self.video_path is not None and self.epoch == 1:
            self._open_video()
        self.publish()

    def _add_frame(self) -> None:
        """One video frame: the world, the goal and planned path drawn in, time and error."""
        from carpush_common.sim.render import annotate, push_caption, scenario_overlay

        goal = self.scenario.object.goal
        overlay = scenario_overlay(goal, self.scenario.object.size, self._planned_path)
        caption = push_caption(
            f"{self.scenario.name}  fleet {self.fleet}", self.sim.time, self.sim.object_pose(), goal
        )
        self._video.add(annotate(self._renderer.frame(overlay), caption))

    def _open_video(self) -> None:
        """Record the first trial (the first reset request) to ``video_path``."""
        from carpush_common.sim.render import SimRenderer, VideoWriter

        if self.video_path is None:
            return
        try:
            self._renderer = SimRenderer(self.sim)
            self._video = VideoWriter(self.video_path, fps=1.0 / self.period)
            self._add_frame()
        except CarpushError as err:
            self.log.error("no video: %s", err)
            self._close_video()
            self.video_path = None

    def _close_video(self) -> None:
        if self._video is not None:
            self._video.close()
            self.log.info("wrote %d video frames to %s", self._video.frames, self.video_path)
            self.video_path = None
        if self._renderer is not None:
            self._renderer.close()
        self._video = None
        self._renderer = None

    def _reset_stats(self) -> None:
        self._latencies: deque[float] = deque(maxlen=MAX_LATENCIES)
        self._steps = 0
        self._on_time = 0
        self._missed = 0
        self._stale = 0
        self._overruns = 0
        self._wall0: float | None = None
        self._wall_last = 0.0

    def publish(self) -> None:
        """Publish every state of the current tick, then its clock tick: the measured states
        (through the sensor) for the fleet, the exact ones on the truth keys for scoring."""
        t = self.sim.time
        poses = self.sim.car_poses()
        obj = self.sim.object_pose()
        measured = self.sensor.observe(t, np.vstack([poses, obj[None]]))
        stamps = np.clip(self.sensor.stamps(), 0.0, t)  # when each measured pose was taken
        # the fleet gets the VESC's odometry and the steering set-point (a car whose gain is off
        # reports its speed in command units); the truth keys the actual speed
        odometry, actual = self.sim.odometry(), self.sim.car_speeds()
        steer = np.clip(self.sim.car_steering(), -msg.MAX_STEER, msg.MAX_STEER)
        floor = self.drive.lease.highest
        wall = time.time()
        encoding = 0.0
        for pubs, car_poses, speeds, at in (
            (self._pub_state, measured, odometry, stamps),
            (self._pub_truth, poses, actual, None),
        ):
            for i in range(self.n):
                state = msg.CarState(
                    car=i,
                    tick=self.tick,
                    t=t,
                    pose=(float(car_poses[i, 0]), float(car_poses[i, 1]), float(car_poses[i, 2])),
                    speed=float(speeds[i]),
                    steer=float(steer[i]),
                    pose_t=None if at is None else float(at[i]),
                    lease_floor=floor,
                    wall=wall,
                )
                t0 = time.perf_counter()
                payload = state.encode()
                encoding += time.perf_counter() - t0
                pubs[i].put(payload)
        for pub, o, tw, o_at in (
            (self._pub_object, measured[self.n], self.sensor.twist(self.n), float(stamps[self.n])),
            (self._pub_truth_object, obj, self.sim.object_twist(), None),
        ):
            twist = tuple(float(np.clip(v, -100.0, 100.0)) for v in tw)
            t0 = time.perf_counter()
            payload = msg.ObjectState(
                tick=self.tick,
                t=t,
                pose=(float(o[0]), float(o[1]), float(o[2])),
                twist=(twist[0], twist[1], twist[2]),
                pose_t=o_at,
            ).encode()
            encoding += time.perf_counter() - t0
            pub.put(payload)
        with self._cv:
            self._published_at[self.tick] = time.monotonic()
            self._published_at.pop(self.tick - 50, None)
        t0 = time.perf_counter()
        payload = self.clock_msg(t).encode()
        self.link.profile.add("encode", encoding + time.perf_counter() - t0)
        self._pub_clock.put(payload)

    def clock_msg(self, t: float | None = None) -> msg.ClockTick:
        return msg.ClockTick(
            tick=self.tick,
            t=self.sim.time if t is None else t,
            period=self.period,
            mode=self.mode,
            epoch=self.epoch,
        )

    def _live_cars(self) -> list[int]:
        alive = self.watch.alive()
        return [i for i in range(self.n) if f"car/{i}" in alive]

    def _commands(self, lockstep: bool) -> np.ndarray:
        """(N, 2) commands to apply now; zero for stopped, stale or missing ones."""
        now = time.monotonic()
        with self._cv:
            cmds, seen = self.gate.commands(
                self.tick, now, self._live_cars(), self.drive.may_drive, lockstep
            )
            self._on_time += seen.on_time
            self._missed += seen.missed
            self._stale += seen.stale
        return cmds

    def step(self, cmds: np.ndarray) -> None:
        now = time.monotonic()
        if self._wall0 is None:
            self._wall0 = now
        with self._cv:
            driving = self.drive.may_drive
        clock = now if self.realtime else self.sim.time  # lockstep: sim seconds
        if self._driving and not driving:
            self._stop.stopped(clock, self.sim.car_poses()[:, :2].tolist())
            self._stopped_at = now
        self._driving = driving
        t0 = time.perf_counter()
        self.sim.step(cmds)
        self.link.profile.add("sim step", time.perf_counter() - t0)
        self.link.profile.count("ticks")
        rest = self._stop.step(
            clock + (0.0 if self.realtime else self.period),
            self.sim.car_poses()[:, :2].tolist(),
            self.sim.car_speeds().tolist(),
        )
        if rest is not None:
            self.log.info(
                "every car at rest %.3f s after their commands went to zero at %.3f "
                "(monotonic), the farthest having driven %.3f m since",
                rest[0],
                self._stopped_at,
                rest[1],
            )
        self._steps += 1
        self.tick += 1
        self.publish()
        if self._video is not None:
            self._add_frame()
        self._wall_last = time.monotonic()

    def stats(self) -> msg.SimStats:
        with self._cv:
            lat = np.array(self._latencies) * 1000.0
        wall = 0.0 if self._wall0 is None else self._wall_last - self._wall0
        return msg.SimStats(
            mode=self.mode,
            steps=self._steps,
            sim_s=self._steps * self.period,
            wall_s=wall,
            on_time=self._on_time,
            missed=self._missed,
            stale_steps=self._stale,
            latency_p50_ms=float(np.percentile(lat, 50)) if lat.size else 0.0,
            latency_p99_ms=float(np.percentile(lat, 99)) if lat.size else 0.0,
            latency_max_ms=float(lat.max()) if lat.size else 0.0,
            overruns=self._overruns,
            mu_ground=float(self.sim.mu_ground),
            decode_errors=self.drops.total,
            strangers=self.link.strangers.total,
        )

    # ---------------------------------------------------------------------------------------
    # queries

    def _serve_queries(self) -> None:
        while True:
            q = self._reset_q.try_recv()
            if q is None:
                break
            self._serve_reset(q)
        key = keys.sim_stats(self.fleet)
        while True:
            q = self._stats_q.try_recv()
            if q is None:
                break
            _, verdict = self.link.verify_query(q, key)
            if not verdict.ok:
                self.link.refused(key, f"query: {verdict.reason}")
                self.link.reply(q, key, msg.Ack(ok=False, reason=verdict.reason).encode())
                continue
            self.link.reply(q, key, self.stats().encode())

    def _serve_reset(self, q: zenoh.Query) -> None:
        key = keys.sim_reset(self.fleet)
        payload, verdict = self.link.verify_query(q, key)
        if not verdict.ok:
            self.link.refused(key, f"query: {verdict.reason}")
            self.link.reply(q, key, msg.Ack(ok=False, reason=f"refused: {verdict.reason}").encode())
            return
        try:
            req = msg.ResetRequest.decode(payload)
            poses = req.car_poses if len(req.car_poses) else self.default_poses
            self.reset(req.seed, poses)
        except DecodeError as err:
            self.drops.drop(key, str(err))
            self.link.reply(
                q, key, msg.Ack(ok=False, reason=msg.clean_text(f"malformed reset: {err}")).encode()
            )
            return
        except CarpushError as err:
            self.link.reply(
                q, key, msg.Ack(ok=False, reason=msg.clean_text(f"reset failed: {err}")).encode()
            )
            return
        self.log.info("reset %d: seed %d, mu_ground %.3f", self.epoch, req.seed, self.sim.mu_ground)
        self.link.reply(q, key, self.clock_msg().encode())

    # ---------------------------------------------------------------------------------------
    # main loops

    def run(self, stop: transport.StopFlag) -> None:
        print("READY", flush=True)
        if self.realtime:
            self._run_realtime(stop)
        else:
            self._run_lockstep(stop)

    def check_lease(self) -> None:
        """Take the heartbeats that arrived, then lapse the mission lease if it went silent
        (and tell the fleet)."""
        now = time.monotonic()
        for rx in self._heartbeats.take(now):
            self._on_heartbeat(rx)
        with self._cv:
            lapse = self.drive.check(now)
        if lapse is not None:
            self._report_lapse(lapse)

    def _run_lockstep(self, stop: transport.StopFlag) -> None:
        republish = time.monotonic() + 0.2
        while not stop:
            self._serve_queries()
            self.check_lease()
            with self._cv:
                stopped = not self.drive.may_drive
                acked = self._ack_tick >= self.tick
            was_gave_up = self.settle.gave_up
            decision = self.settle.decide(stopped, self.sim.time, self.sim.car_speeds())
            if decision == "settle":
                self.step(np.zeros((self.n, 2)))
                continue
            if self.settle.gave_up and not was_gave_up:
                self.log.warning(
                    "cars still moving %.0f s after the stop: no more steps", SETTLE_LIMIT_S
                )
            if decision == "run" and acked:
                t0 = time.perf_counter()
                self._wait_commands()
                self.link.profile.add("wait commands", time.perf_counter() - t0)
                self.step(self._commands(lockstep=True))
                continue
            # idle: nobody runs a mission; re-announce the tick for late joiners
            if time.monotonic() >= republish:
                self.publish()
                republish = time.monotonic() + 0.2

            # wake on an ack or a change of the gate (stopped cars under a stop: its release)
            def woken(was: bool = stopped) -> bool:
                stopped_now = not self.drive.may_drive
                return stopped_now != was or (not was and self._ack_tick >= self.tick)

            t0 = time.perf_counter()
            with self._cv:
                self._cv.wait_for(woken, timeout=0.02)
            if decision == "run":  # a mission runs: the coordinator's ack is what we wait for
                self.link.profile.add("wait ack", time.perf_counter() - t0)

    def _wait_commands(self) -> None:
        deadline = time.monotonic() + self.command_timeout

        def answered() -> bool:
            return not self.drive.may_drive or self.gate.answered(self.tick, self._live_cars())

        while True:
            with self._cv:
                if answered():
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    late = self.gate.late(self.tick, self._live_cars())
                    self.log.warning("tick %d: no command from cars %s in time", self.tick, late)
                    return
                self._cv.wait(min(left, 0.02))
            self.check_lease()  # the lease may lapse while a car keeps the sim waiting

    def _run_realtime(self, stop: transport.StopFlag) -> None:
        next_t = time.monotonic() + self.period
        while not stop:
            self._serve_queries()
            self.check_lease()
            now = time.monotonic()
            if now < next_t:
                stop.event.wait(min(next_t - now, 0.01))
                continue
            if now - next_t > self.period:
                self._overruns += 1
                next_t = now
            self.step(self._commands(lockstep=False))
            next_t += self.period

    def close(self) -> None:
        self.link.close()
        self._reset_q.undeclare()
        self._stats_q.undeclare()
        self._token.undeclare()
        self.watch.close()
        self._close_video()


def main(argv: list[str] | None = None) -> int:
    parser = transport.cli_parser("carpush sim", __doc__)
    parser.add_argument("scenario", type=Path, help="scenario TOML file")
    parser.add_argument("--realtime", action="store_true", help="fixed-rate real-time mode")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first reset")
    parser.add_argument(
        "--command-timeout", type=float, default=1.0, help="lockstep wait per tick (wall s)"
    )
    parser.add_argument(
        "--watchdog",
        type=float,
        default=STALE_COMMAND_TIMEOUT,
        help="real time: older commands mean zero speed (s)",
    )
    parser.add_argument("--period", type=float, default=None, help="control period (s)")
    parser.add_argument("--planar-cars", action="store_true", help="kinematic planar car model")
    parser.add_argument(
        "--video", type=Path, default=None, help="record the first trial (.mp4, .gif or a folder)"
    )
    add_noise_args(parser)
    add_world_args(parser)
    flags.add_transport_args(parser)
    add_membership_args(parser)
    parser.add_argument("--verbose", action="store_true", help="log at debug level")
    args = parser.parse_args(argv)
    log = transport.setup_logging("sim", args.verbose)
    stop = transport.StopFlag().install()
    try:
        scenario = load_scenario(args.scenario)
        scenario = dataclasses.replace(scenario, actuation=actuation_from_args(args, scenario))
        period = {} if args.period is None else {"control_period": args.period}
        params = SimParams(
            noise=noise_from_args(args),
            planar_cars=args.planar_cars,
            **period,
            **mismatch_from_args(args),
        )
        sensing = sensing_from_args(args, scenario)
        cfg, secret, safety = member_settings(args)
    except CarpushError as err:
        log.error("%s", err)
        return 2
    log.info("sensing: %s", sensing)
    if scenario.actuation.enabled:
        log.info("real-car actuation: %s", scenario.actuation)

    def summary(service: SimService) -> None:
        st = service.stats()
        log.info(
            "%d steps, %.1f sim s in %.1f wall s (%.1fx), missed %d, latency p50 %.2f ms",
            st.steps,
            st.sim_s,
            st.wall_s,
            st.sim_s / st.wall_s if st.wall_s > 0 else math.nan,
            st.missed,
            st.latency_p50_ms,
        )

    options = SimOptions(
        fleet=args.fleet,
        scenario=scenario,
        params=params,
        realtime=args.realtime,
        command_timeout=args.command_timeout,
        watchdog=args.watchdog,
        seed=args.seed,
        video=args.video,
        secret=secret,
        safety=safety,
        sensing=sensing,
    )
    return serve(
        cfg,
        stop,
        log,
        "the simulator",
        lambda session: SimService(session, options, log),
        summary,
    )


if __name__ == "__main__":
    sys.exit(main())
