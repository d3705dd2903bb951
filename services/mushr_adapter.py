"""``carpush mushr --id N``: the onboard adapter between the fleet and one real MuSHR car.

It takes the sim's place for its car, so that ``carpush car --id N`` cannot tell a real car from a
simulated one:

- subscribes to the car's command key and to the fleet's emergency stop;
- drives the car through its command mux every ``1 / --rate`` s (50 Hz; the mux times an input
  out after 0.2 s): the latest command, clamped to the car's limits, zero speed once it is older
  than ``--command-timeout`` (0.2 s), and zeros on the mux's *safety* input (it outranks teleop
  and navigation) from an emergency stop until the fleet releases it;
- answers every fleet clock tick with the car's ``CarState`` at the sim's key: the pose topic's
  ``base_link`` pose moved to the rear axle (``--rear-axle-offset``, -0.158 m along the heading),
  the VESC odometry's speed, the steering last commanded; no state while the pose is stale;
- declares the liveliness token ``carpush-alive/<fleet>/driver/<id>``.

A real fleet has no simulator, so ``carpush mushr --world`` runs the sim's other duties on the
base station: the fleet clock (``ClockTick``, mode "realtime", every ``--period`` s), the object's
state from motion capture (``--object-topic``), resets (a new epoch; real cars are not moved)
and the ``sim`` liveliness token the coordinator waits for.

Backends: ``ros1`` (rospy, ackermann_msgs), ``ros2`` (rclpy, ackermann_msgs), both imported only
when chosen, and ``loopback``: an in-process kinematic bicycle car behind a two-input mux, for tests
and for bench runs without a car. Malformed samples are logged, counted and dropped.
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
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import zenoh

from carpush_common import keys
from carpush_common import messages as msg
from carpush_common.config import CarModel, MppiParams, OnboardParams, load_scenario
from carpush_common.errors import CarpushError, DecodeError
from carpush_common.kinematics import STALE_COMMAND_TIMEOUT, drive_step
from carpush_common.onboard import DriveOutput, ObjectTracker, OnboardDriver
from services import transport

BACKENDS = ("loopback", "ros1", "ros2")
DEFAULT_POSE_TOPIC = "/car/car_pose"  # motion capture; the particle filter's is below
PARTICLE_FILTER_POSE_TOPIC = "/car/particle_filter/inferred_pose"
DEFAULT_ODOM_TOPIC = "/car/vesc/odom"
DEFAULT_CMD_TOPIC = "/car/mux/ackermann_cmd_mux/input/navigation"
DEFAULT_SAFETY_TOPIC = "/car/mux/ackermann_cmd_mux/input/safety"
DEFAULT_OBJECT_TOPIC = "/mocap/object/pose"
MUX_TIMEOUT = STALE_COMMAND_TIMEOUT  # s, every MuSHR mux input times out after this

PoseCallback = Callable[[Sequence[float], Sequence[float]], None]  # position xyz, quaternion xyzw
SpeedCallback = Callable[[float], None]


# --------------------------------------------------------------------------------------------
# backends: the car's side (pose and speed in, drive commands out)


class Backend:
    """A car (or a motion-capture feed): ``start`` registers the measurement callbacks,
    ``drive`` sends one drive command (thread-safe), ``close`` is safe to call twice."""

    name = "base"

    def start(self, on_pose: PoseCallback, on_speed: SpeedCallback | None = None) -> None:
        raise NotImplementedError

    def drive(self, out: DriveOutput) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


class LoopbackCar(Backend):
    """An in-process MuSHR stand-in: the actuation and arc kinematics of
    ``carpush_common.kinematics`` (``drive_step``: the drive's clamp, minimum speed included,
    the acceleration and steering-rate limits, rear-axle arcs), stepped every
    ``dt`` s on its own thread, behind a mux with the real one's safety-over-navigation priority
    and 0.2 s input timeout. It reports ``base_link`` poses (``-rear_axle_offset`` ahead of the
    rear axle) and its speed, like the particle filter (or motion capture) and the VESC odometry.

    ``applied`` keeps the last few thousand ``(monotonic s, speed, steer, input)`` it drove
    (input "navigation", "safety" or "none") for tests and bench checks.
    """

    name = "loopback"

    def __init__(
        self,
        car: CarModel,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        rear_axle_offset: float = -0.158,
        dt: float = 0.01,
    ) -> None:
        self.car = car
        self.offset = rear_axle_offset
        self.dt = dt
        self._lock = threading.Lock()
        self._x, self._y, self._th = start
        self._v = 0.0
        self._steer = 0.0
        self._inputs: dict[str, tuple[float, float, float]] = {}  # input -> (t, speed, steer)
        self.applied: deque[tuple[float, float, float, str]] = deque(maxlen=5000)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._on_pose: PoseCallback | None = None
        self._on_speed: SpeedCallback | None = None

    def start(self, on_pose: PoseCallback, on_speed: SpeedCallback | None = None) -> None:
        self._on_pose, self._on_speed = on_pose, on_speed
        self._thread = threading.Thread(target=self._loop, name="loopback-car", daemon=True)
        self._thread.start()

    def drive(self, out: DriveOutput) -> None:
        with self._lock:
            self._inputs["safety" if out.safety else "navigation"] = (
                time.monotonic(),
                out.speed,
                out.steer,
            )

    def pose(self) -> tuple[float, float, float]:
        """The rear-axle pose (m, m, rad) now."""
        with self._lock:
            return (self._x, self._y, self._th)

    def speed(self) -> float:
        with self._lock:
            return self._v

    def _mux(self, now: float) -> tuple[float, float, str]:
        for name in ("safety", "navigation"):
            got = self._inputs.get(name)
            if got is not None and now - got[0] <= MUX_TIMEOUT:
                return got[1], got[2], name
        return 0.0, self._steer, "none"

    def _loop(self) -> None:
        car = self.car
        nxt = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                v_cmd, s_cmd, source = self._mux(now)
                pose, self._v, self._steer = drive_step(
                    (self._x, self._y, self._th), self._v, self._steer, (v_cmd, s_cmd), car, self.dt
                )
                self._x, self._y, self._th = pose
                self.applied.append((now, v_cmd, s_cmd, source))
                bx = self._x - self.offset * math.cos(self._th)
                by = self._y - self.offset * math.sin(self._th)
                th, v = self._th, self._v
            if self._on_pose is not None:
                self._on_pose((bx, by, 0.0), (0.0, 0.0, math.sin(th / 2), math.cos(th / 2)))
            if self._on_speed is not None:
                self._on_speed(v)
            nxt += self.dt
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None


class StaticPose(Backend):
    """A motion-capture stand-in for ``--world --backend loopback``: one fixed pose, reported
    every ``dt`` s on its own thread."""

    name = "loopback"

    def __init__(self, pose: tuple[float, float, float], dt: float = 0.02) -> None:
        self._pose = pose
        self.dt = dt
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, on_pose: PoseCallback, on_speed: SpeedCallback | None = None) -> None:
        x, y, th = self._pose
        q = (0.0, 0.0, math.sin(th / 2), math.cos(th / 2))

        def loop() -> None:
            while not self._stop.is_set():
                on_pose((x, y, 0.0), q)
                self._stop.wait(self.dt)

        self._thread = threading.Thread(target=loop, name="static-pose", daemon=True)
        self._thread.start()

    def drive(self, out: DriveOutput) -> None:
        raise CarpushError("a motion-capture feed drives nothing")

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None


@dataclasses.dataclass(frozen=True)
class Topics:
    """ROS topics of one car (or of the object, with no command topics)."""

    pose: str
    odom: str | None = None
    cmd: str | None = None
    safety: str | None = None


def _pose_fields(pose_stamped: Any) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    p, q = pose_stamped.pose.position, pose_stamped.pose.orientation
    return (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)


class Ros1Backend(Backend):
    """ROS 1 (Noetic): PoseStamped and Odometry in, AckermannDriveStamped out. Untested here
    (no ROS on the build machine): a thin shell over rospy."""

    name = "ros1"

    def __init__(self, node_name: str, topics: Topics) -> None:
        try:
            import rospy
            from ackermann_msgs.msg import AckermannDriveStamped
            from geometry_msgs.msg import PoseStamped
            from nav_msgs.msg import Odometry
        except ImportError as err:
            raise CarpushError(
                f"--backend ros1 needs rospy, ackermann_msgs, geometry_msgs and nav_msgs "
                f"(source /opt/ros/noetic/setup.bash on the car): {err}"
            ) from None
        self._rospy, self._drive_msg = rospy, AckermannDriveStamped
        self._pose_msg, self._odom_msg = PoseStamped, Odometry
        self.node_name, self.topics = node_name, topics
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []

    def start(self, on_pose: PoseCallback, on_speed: SpeedCallback | None = None) -> None:
        rospy, t = self._rospy, self.topics
        # carpush's StopFlag owns SIGINT/SIGTERM
        rospy.init_node(self.node_name, anonymous=False, disable_signals=True)
        self._subs.append(
            rospy.Subscriber(t.pose, self._pose_msg, lambda m: on_pose(*_pose_fields(m)))
        )
        if t.odom and on_speed is not None:
            self._subs.append(
                rospy.Subscriber(t.odom, self._odom_msg, lambda m: on_speed(m.twist.twist.linear.x))
            )
        for name, topic in (("navigation", t.cmd), ("safety", t.safety)):
            if topic:
                self._pubs[name] = rospy.Publisher(topic, self._drive_msg, queue_size=1)

    def drive(self, out: DriveOutput) -> None:
        m = self._drive_msg()
        m.header.stamp = self._rospy.Time.now()
        m.drive.speed = out.speed
        m.drive.steering_angle = out.steer
        self._pubs["safety" if out.safety else "navigation"].publish(m)

    def close(self) -> None:
        for s in self._subs:
            s.unregister()
        self._subs.clear()
        if self._pubs:
            self._rospy.signal_shutdown("carpush mushr stopped")
            self._pubs.clear()


class Ros2Backend(Backend):
    """ROS 2 (the MuSHR Humble port): the same topics through rclpy, spun on its own thread.
    Untested here (no ROS on the build machine)."""

    name = "ros2"

    def __init__(self, node_name: str, topics: Topics) -> None:
        try:
            import rclpy
            from ackermann_msgs.msg import AckermannDriveStamped
            from geometry_msgs.msg import PoseStamped
            from nav_msgs.msg import Odometry
            from rclpy.executors import SingleThreadedExecutor
        except ImportError as err:
            raise CarpushError(
                f"--backend ros2 needs rclpy, ackermann_msgs, geometry_msgs and nav_msgs "
                f"(source /opt/ros/humble/setup.bash on the car): {err}"
            ) from None
        self._rclpy, self._drive_msg = rclpy, AckermannDriveStamped
        self._pose_msg, self._odom_msg = PoseStamped, Odometry
        self._executor_cls = SingleThreadedExecutor
        self.node_name, self.topics = node_name, topics
        self._node: Any = None
        self._executor: Any = None
        self._thread: threading.Thread | None = None
        self._pubs: dict[str, Any] = {}

    def start(self, on_pose: PoseCallback, on_speed: SpeedCallback | None = None) -> None:
        rclpy, t = self._rclpy, self.topics
        rclpy.init(args=None, signal_handler_options=rclpy.SignalHandlerOptions.NO)
        node = rclpy.create_node(self.node_name)
        node.create_subscription(self._pose_msg, t.pose, lambda m: on_pose(*_pose_fields(m)), 10)
        if t.odom and on_speed is not None:
            node.create_subscription(
                self._odom_msg, t.odom, lambda m: on_speed(m.twist.twist.linear.x), 10
            )
        for name, topic in (("navigation", t.cmd), ("safety", t.safety)):
            if topic:
                self._pubs[name] = node.create_publisher(self._drive_msg, topic, 1)
        self._node = node
        self._executor = self._executor_cls()
        self._executor.add_node(node)
        self._thread = threading.Thread(target=self._executor.spin, name="rclpy", daemon=True)
        self._thread.start()

    def drive(self, out: DriveOutput) -> None:
        m = self._drive_msg()
        m.header.stamp = self._node.get_clock().now().to_msg()
        m.drive.speed = float(out.speed)
        m.drive.steering_angle = float(out.steer)
        self._pubs["safety" if out.safety else "navigation"].publish(m)

    def close(self) -> None:
        if self._node is None:
            return
        self._executor.shutdown()
        self._node.destroy_node()
        self._node = None
        self._rclpy.try_shutdown()
        if self._thread is not None:
            self._thread.join(timeout=1.0)


def make_backend(name: str, node_name: str, topics: Topics) -> Backend:
    """A ROS backend by name (the loopback ones are built directly)."""
    if name == "ros1":
        return Ros1Backend(node_name, topics)
    if name == "ros2":
        return Ros2Backend(node_name, topics)
    raise CarpushError(f"backend must be one of {', '.join(BACKENDS)}, got {name!r}")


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
    ) -> None:
        if not 0 <= car_id < msg.MAX_CARS:
            raise CarpushError(f"--id {car_id} is not a car id (0..{msg.MAX_CARS - 1})")
        self.session = session
        self.fleet = fleet
        self.id = car_id
        self.driver = OnboardDriver(car, params)
        self.backend = backend
        self.log = log
        self.drops = transport.DropCounter(log)
        self.states_sent = 0
        self.states_missing = 0  # clock ticks answered with no state (no fresh pose)
        self._wake = threading.Event()
        self._last_reason = ""
        self._pub_state = session.declare_publisher(keys.car_state(fleet, car_id))
        self._subs = [
            session.declare_subscriber(keys.car_cmd(fleet, car_id), self._on_command),
            session.declare_subscriber(keys.estop(fleet), self._on_estop),
            session.declare_subscriber(keys.clock(fleet), self._on_clock),
        ]
        backend.start(self._on_pose, self._on_speed)
        self._token = session.liveliness().declare_token(keys.alive_driver(fleet, car_id))
        self._closed = False

    # callbacks (zenoh and ROS threads)

    def _on_command(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.CarCommand, sample)
        if m is None:
            return
        if m.car != self.id:
            self.drops.drop(str(sample.key_expr), f"command for car {m.car} on car {self.id}")
            return
        self.driver.command(m.speed, m.steer, time.monotonic())

    def _on_estop(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.EmergencyStop, sample)
        if m is None:
            return
        if m.engaged:
            self.driver.engage_estop(f"{m.source}: {m.reason}")
            self._wake.set()  # zeros now, not at the next period
            self.log.warning("emergency stop from %s: %s", m.source, m.reason)
        elif self.driver.estopped:
            self.driver.release_estop()
            self.log.warning("emergency stop released by %s", m.source)

    def _on_clock(self, sample: zenoh.Sample) -> None:
        m = self.drops.decode(msg.ClockTick, sample)
        if m is None:
            return
        state = self.driver.state(self.id, m.tick, m.t, time.monotonic())
        if state is None:
            self.states_missing += 1
            n = self.states_missing
            if n <= 3 or (n & (n - 1)) == 0:
                self.log.warning("tick %d: no fresh pose, no state sent (%d so far)", m.tick, n)
            return
        self._pub_state.put(state.encode())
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
        """Hand one drive command to the car now."""
        out = self.driver.output(time.monotonic())
        self.backend.drive(out)
        if out.reason != self._last_reason:
            self.log.info("drive: %s", out.reason)
            self._last_reason = out.reason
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
        for s in self._subs:
            s.undeclare()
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
        self._pub_object = session.declare_publisher(keys.object_state(fleet))
        self._pub_clock = session.declare_publisher(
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
                self.log.warning("tick %d: no fresh object pose (%d so far)", clock.tick, n)
        else:
            self._pub_object.put(obj.encode())
        self._pub_clock.put(clock.encode())

    def _serve_resets(self) -> None:
        key = keys.sim_reset(self.fleet)
        while (q := self._reset_q.try_recv()) is not None:
            try:
                payload = b"" if q.payload is None else bytes(q.payload.to_bytes())
                req = msg.ResetRequest.decode(payload)
            except DecodeError as err:
                self.drops.drop(key, str(err))
                q.reply(key, msg.Ack(ok=False, reason=f"malformed reset: {err}").encode())
                continue
            if len(req.car_poses):
                self.log.warning("reset: real cars are not moved; drive them to their starts")
            self.epoch += 1
            self.tick = 0
            self._t0 = time.monotonic()
            self.log.info(
                "reset %d (seed %d ignored: the real world draws no noise)", self.epoch, req.seed
            )
            q.reply(key, self._clock().encode())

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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="carpush mushr", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "scenario", type=Path, nargs="?", default=None, help="scenario TOML (car limits)"
    )
    p.add_argument("--id", type=int, default=None, help="car id, 0..N-1 (the car adapter)")
    p.add_argument("--world", action="store_true", help="run the base station's world bridge")
    p.add_argument("--backend", choices=BACKENDS, default="ros1")
    g = p.add_argument_group("ROS topics")
    g.add_argument("--pose-topic", default=DEFAULT_POSE_TOPIC, help="geometry_msgs/PoseStamped")
    g.add_argument("--odom-topic", default=DEFAULT_ODOM_TOPIC, help="nav_msgs/Odometry ('' off)")
    g.add_argument("--cmd-topic", default=DEFAULT_CMD_TOPIC, help="AckermannDriveStamped")
    g.add_argument("--safety-topic", default=DEFAULT_SAFETY_TOPIC, help="... for e-stop zeros")
    g.add_argument("--node-name", default=None, help="ROS node name (default carpush_mushr_ID)")
    d = OnboardParams()
    a = p.add_argument_group("adapter")
    a.add_argument("--command-timeout", type=float, default=d.command_timeout, metavar="S")
    a.add_argument("--rate", type=float, default=d.output_rate, metavar="HZ", help=">= 20")
    a.add_argument("--rear-axle-offset", type=float, default=d.rear_axle_offset, metavar="M")
    a.add_argument("--pose-timeout", type=float, default=d.pose_timeout, metavar="S")
    a.add_argument(
        "--min-speed", type=float, default=None, metavar="MPS", help="0.26 on the current VESC"
    )
    a.add_argument(
        "--start", type=_triple, default=(0.0, 0.0, 0.0), metavar="X,Y,TH", help="loopback car"
    )
    w = p.add_argument_group("world bridge (--world)")
    w.add_argument("--period", type=float, default=MppiParams().dt, metavar="S")
    w.add_argument("--object-topic", default=DEFAULT_OBJECT_TOPIC, help="PoseStamped of the box")
    w.add_argument("--object-offset", type=float, default=0.0, metavar="M")
    w.add_argument(
        "--object-pose", type=_triple, default=None, metavar="X,Y,TH", help="loopback object"
    )
    transport.add_transport_args(p)
    p.add_argument("--verbose", action="store_true")
    return p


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
        car = load_scenario(args.scenario).robots.car if args.scenario else CarModel()
        if args.min_speed is not None:
            car = dataclasses.replace(car, min_speed=args.min_speed)
        params = OnboardParams(
            command_timeout=args.command_timeout,
            output_rate=args.rate,
            rear_axle_offset=args.rear_axle_offset,
            pose_timeout=args.pose_timeout,
        )
        cfg = transport.config_from_args(args)
        node = args.node_name or ("carpush_world" if args.world else f"carpush_mushr_{args.id}")
        backend: Backend
        if args.world:
            if args.backend == "loopback":
                backend = StaticPose(args.object_pose or (0.0, 0.0, 0.0))
            else:
                backend = make_backend(args.backend, node, Topics(pose=args.object_topic))
        elif args.backend == "loopback":
            backend = LoopbackCar(car, args.start, params.rear_axle_offset)
        else:
            if not (args.cmd_topic and args.safety_topic):
                # without either mux input the first drive (or e-stop) command has nowhere to go
                raise CarpushError("--cmd-topic and --safety-topic must both name a topic")
            topics = Topics(
                args.pose_topic, args.odom_topic or None, args.cmd_topic, args.safety_topic
            )
            backend = make_backend(args.backend, node, topics)
    except CarpushError as err:
        log.error("%s", err)
        return 2
    with zenoh.open(cfg) as session:
        try:
            if args.world:
                tracker = ObjectTracker(args.object_offset, params.pose_timeout)
                world = WorldBridge(session, args.fleet, args.period, tracker, backend, log)
            else:
                adapter = MushrAdapter(session, args.fleet, args.id, car, params, backend, log)
        except CarpushError as err:
            log.error("cannot start: %s", err)
            backend.close()
            return 1
        if args.world:
            try:
                world.run(stop)
            finally:
                log.info(
                    "%d ticks, %d without an object pose, %d poses rejected, %d malformed dropped",
                    world.tick,
                    world.objects_missing,
                    tracker.rejected,
                    world.drops.total,
                )
                world.close()
            return 0
        try:
            adapter.run(stop)
        finally:
            c = adapter.driver.counters
            # leave the car stopped: zeros on the safety input (the mux holds them 0.2 s)
            adapter.driver.engage_estop("adapter stopped")
            adapter.step()
            log.info(
                "%d commands, %d states sent, %d ticks without a pose, %d stale outputs, "
                "%d e-stop outputs, %d poses rejected, dropped %d malformed",
                c.commands,
                adapter.states_sent,
                adapter.states_missing,
                c.stale_outputs,
                c.estop_outputs,
                c.rejected_poses,
                adapter.drops.total,
            )
            adapter.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
