"""``carpush car --id N SCENARIO.toml``: one car's MPPI controller as a fleet service.

Subscribes to every car's state (its own, and the others' for the formation term), its
reference, the clock, the coordinator's tick acks and the emergency stop; publishes one command
per tick and a status about twice a second.

- lockstep: it answers tick k after the coordinator's TickAck for k, with the reference the ack
  names (so a reference decided at tick k applies at tick k whatever the delivery order);
- real time: it answers every clock tick with its latest reference.

Before its reference starts and once it has ended (plus ``--hold-after`` s) it commands zero
speed (holding position); after an emergency stop it commands zero until released.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import queue
import sys
import threading
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from carpush_common import keys
from carpush_common import messages as msg
from carpush_common.config import EstimatorParams, MppiParams, Scenario, load_scenario
from carpush_common.errors import CarpushError, ControlError
from carpush_common.estimation import FleetPoseFilter
from carpush_common.mission import sample_reference
from services import transport
from services.sim_service import add_sensing_args, sensing_from_args

STATE_WAIT = 0.5  # s of wall time to wait for this tick's own state or named reference


class CarService:
    """The controller's zenoh shell; :meth:`run` is the main loop."""

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        car_id: int,
        scenario: Scenario,
        params: MppiParams,
        hold_after: float,
        log: logging.Logger,
        estimator: EstimatorParams | None = None,
    ) -> None:
        from carpush_common.control import CarController

        if not 0 <= car_id < scenario.robots.count:
            raise CarpushError(
                f"--id {car_id} is not a car of this scenario (0..{scenario.robots.count - 1})"
            )
        self._controller_cls = CarController
        self.session = session
        self.fleet = fleet
        self.id = car_id
        self.scenario = scenario
        self.car = scenario.robots.car
        self.params = params
        self.hold_after = hold_after
        self.log = log
        self.drops = transport.DropCounter(log)
        # every car's pose estimate from its measured pose and odometry (own and formation)
        self._estimator = FleetPoseFilter(estimator or EstimatorParams(), self.car.wheelbase)
        self._cv = threading.Condition()
        self._states: dict[int, msg.CarState] = {}
        # references of the newest mission by ref_id, and the one received last
        self._refs: dict[int, msg.SegmentReference] = {}
        self._refs_mission = ""
        self._latest: msg.SegmentReference | None = None
        self._estop = False
        self._triggers: queue.Queue[tuple[str, int, tuple[int, ...], str]] = queue.Queue()
        self._controller: Any = None
        self._mission = ""
        self._active_ref = -1
        self._state_name = "idle"
        self._commands = 0
        self._tracking_error = 0.0
        self._last_tick = -1
        self._last_handled: tuple[str, int] = ("", -1)  # (mission, tick) answered last
        self._t_last = 0.0
        self._last_status = 0.0
        self.compute_times: list[float] = []
        self._pub_cmd = session.declare_publisher(
            keys.car_cmd(fleet, car_id), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._pub_status = session.declare_publisher(keys.car_status(fleet, car_id))
        self._subs = [
            session.declare_subscriber(keys.car_state_all(fleet), self._on_state),
            session.declare_subscriber(keys.car_reference(fleet, car_id), self._on_reference),
            session.declare_subscriber(keys.clock(fleet), self._on_clock),
            session.declare_subscriber(keys.clock_ack(fleet), self._on_ack),
            session.declare_subscriber(keys.estop(fleet), self._on_estop),
        ]
        self._token = session.liveliness().declare_token(keys.alive_car(fleet, car_id))

    # ---------------------------------------------------------------------------------------
    # callbacks (zenoh threads)

    def _on_state(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.CarState, sample)
        if m is None:
            return
        car = keys.car_id_of(self.fleet, str(sample.key_expr))
        if car != m.car:
            self.drops.drop(str(sample.key_expr), f"car id {m.car} does not match the key")
            return
        with self._cv:
            self._states[m.car] = m
            self._cv.notify_all()

    def _on_reference(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.SegmentReference, sample)
        if m is None:
            return
        if m.car != self.id:
            self.drops.drop(str(sample.key_expr), f"reference for car {m.car} on car {self.id}")
            return
        with self._cv:
            if m.mission != self._refs_mission:
                self._refs.clear()
                self._refs_mission = m.mission
            self._refs[m.ref_id] = m
            for old in [r for r in self._refs if r < m.ref_id - 8]:
                del self._refs[old]
            self._latest = m
            self._cv.notify_all()

    def _on_clock(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.ClockTick, sample)
        if m is not None and m.mode == "realtime":
            self._triggers.put(("realtime", m.tick, (), ""))

    def _on_ack(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.TickAck, sample)
        if m is not None:
            self._triggers.put(("lockstep", m.tick, m.ref_ids, m.mission))

    def _on_estop(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.EmergencyStop, sample)
        if m is None:
            return
        with self._cv:
            self._estop = m.engaged
        if m.engaged:
            # answer at once: the sim zeroes commands too, this makes the car's own view agree
            tick = max(self._last_tick, 0)
            self._pub_cmd.put(msg.CarCommand(car=self.id, tick=tick, speed=0.0, steer=0.0).encode())
            self.log.warning("emergency stop from %s: %s", m.source, m.reason)

    # ---------------------------------------------------------------------------------------
    # the tick

    def _wait_for(self, predicate: Any, timeout: float) -> bool:
        with self._cv:
            return bool(self._cv.wait_for(predicate, timeout))

    def _states_ready(self, mode: str, tick: int) -> bool:
        """Lockstep: every car's state of ``tick`` (the formation term reads them all, which
        keeps a run deterministic); real time: this car's state of ``tick`` or later."""
        if mode == "lockstep":
            return all(
                (s := self._states.get(i)) is not None and s.tick == tick
                for i in range(self.scenario.robots.count)
            )
        own = self._states.get(self.id)
        return own is not None and own.tick >= tick

    def handle(self, mode: str, tick: int, ref_ids: tuple[int, ...], mission: str = "") -> None:
        if (mission, tick) == self._last_handled:
            return  # repeated (ticks restart after a reset; the mission tells trials apart)
        t_start = time.perf_counter()
        if not self._wait_for(lambda: self._states_ready(mode, tick), STATE_WAIT):
            own = self._states.get(self.id)
            if own is None or (mode == "lockstep" and own.tick != tick):
                self.log.warning("tick %d: states did not arrive; skipping", tick)
                return
        ref: msg.SegmentReference | None = None
        if mode == "lockstep":
            want = ref_ids[self.id] if self.id < len(ref_ids) else -1

            def named() -> bool:
                return self._refs_mission == mission and want in self._refs

            if want >= 0 and not self._wait_for(named, STATE_WAIT):
                self.log.warning("tick %d: reference %d did not arrive; holding", tick, want)
                want = -1
        with self._cv:
            state = self._states[self.id]
            now = {i: s for i, s in self._states.items() if s.tick == state.tick}
            estimates = self._estimator.update(
                {i: (s.t, s.pose, s.speed, s.steer) for i, s in now.items()}
            )
            state = dataclasses.replace(state, pose=estimates[self.id])
            others = {i: estimates[i] for i in now if i != self.id}
            if mode == "lockstep":
                ref = self._refs.get(want) if want >= 0 else None
            else:
                ref = self._latest
            estop = self._estop
        try:
            speed, steer = self._control(state, ref, others, estop)
        except ControlError as err:
            # never die on a controller complaint: stop this car, start afresh next tick
            self.log.error("tick %d: controller error, commanding zero: %s", tick, err)
            self._mission = ""
            speed, steer = 0.0, 0.0
        compute = time.perf_counter() - t_start
        self.compute_times.append(compute)
        self._pub_cmd.put(
            msg.CarCommand(
                car=self.id, tick=tick, speed=speed, steer=steer, compute_s=compute
            ).encode()
        )
        self._commands += 1
        self._last_tick = tick
        self._last_handled = (mission, tick)
        self._publish_status(tick)

    def _control(
        self,
        state: msg.CarState,
        ref: msg.SegmentReference | None,
        others: dict[int, tuple[float, float, float]],
        estop: bool,
    ) -> tuple[float, float]:
        if estop:
            self._state_name = "stopped"
            return 0.0, 0.0
        if ref is None:
            self._state_name = "idle"
            return 0.0, 0.0
        if ref.mission != self._mission or state.t < self._t_last:
            seed = zlib.crc32(f"{ref.mission}/{self.id}".encode())
            self._controller = self._controller_cls(self.car, self.params, seed=seed)
            self._mission = ref.mission
            self._active_ref = -1
        if ref.ref_id != self._active_ref:
            from carpush_common.control import TimedReference

            times, poses, speeds, curv = ref.times, ref.poses, ref.speeds, ref.curvatures
            if len(times) == 1:
                times = np.array([times[0], times[0] + 1e-3])
                poses = np.repeat(poses, 2, axis=0)
                speeds = np.zeros(2)
                curv = np.zeros(2)
            self._controller.set_reference(
                TimedReference(times, poses, speeds, curv),
                ref.formation_offsets(),
                noise_scale=self.params.push_noise_scale if ref.phase == "push" else 1.0,
            )
            self._active_ref = ref.ref_id
        t = state.t
        self._t_last = t
        target, _ = sample_reference(ref.times, ref.poses, ref.speeds, t)
        self._tracking_error = float(np.hypot(target[0] - state.pose[0], target[1] - state.pose[1]))
        if t < ref.times[0] - self.params.dt or t > ref.times[-1] + self.hold_after:
            self._state_name = "holding"
            return 0.0, 0.0
        self._state_name = "tracking"
        x = (*state.pose, state.speed, state.steer)
        speed, steer = (float(v) for v in self._controller.command(x, t, others))
        if not (math.isfinite(speed) and math.isfinite(steer)):
            # the sim would drop the command as malformed and wait out its timeout every tick
            raise ControlError(f"the controller returned a non-finite command ({speed}, {steer})")
        return speed, steer

    def _publish_status(self, tick: int) -> None:
        now = time.monotonic()
        if now - self._last_status < 0.5:
            return
        self._last_status = now
        self._pub_status.put(
            msg.CarStatus(
                car=self.id,
                state=self._state_name,
                ref_id=self._active_ref,
                tick=max(tick, 0),
                tracking_error_m=min(self._tracking_error, 1e5),
                decode_errors=self.drops.total,
                commands=self._commands,
            ).encode()
        )

    def run(self, stop: transport.StopFlag) -> None:
        print("READY", flush=True)
        while not stop:
            try:
                mode, tick, ref_ids, mission = self._triggers.get(timeout=0.05)
            except queue.Empty:
                continue
            if mode == "realtime":
                # behind: answer only the newest tick
                while True:
                    try:
                        mode, tick, ref_ids, mission = self._triggers.get_nowait()
                    except queue.Empty:
                        break
            self.handle(mode, tick, ref_ids, mission)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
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
    add_sensing_args(parser)
    transport.add_transport_args(parser)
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
        cfg = transport.config_from_args(args)
    except CarpushError as err:
        log.error("%s", err)
        return 2
    log.info("%s", transport.describe(cfg))
    log.info("pose estimator: %s", estimator)
    with zenoh.open(cfg) as session:
        try:
            service = CarService(
                session, args.fleet, args.id, scenario, params, args.hold_after, log, estimator
            )
        except CarpushError as err:
            log.error("cannot start car %d: %s", args.id, err)
            return 1
        try:
            service.run(stop)
        finally:
            ct = np.array(service.compute_times) * 1000.0
            if ct.size:
                log.info(
                    "%d commands, compute p50 %.2f ms p99 %.2f ms, dropped %d malformed",
                    ct.size,
                    float(np.percentile(ct, 50)),
                    float(np.percentile(ct, 99)),
                    service.drops.total,
                )
            service.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
