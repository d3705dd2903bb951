"""The car's side of ``carpush mushr``: backends that read a car's pose and speed and drive it.

:class:`RosBackend` holds everything ROS 1 and ROS 2 share: the topics, the message fields
(``geometry_msgs/PoseStamped`` in, ``nav_msgs/Odometry`` in, ``ackermann_msgs/AckermannDriveStamped``
out on the mux's navigation input, or on its safety input for the emergency stop), the header
stamp and frame, and the graph check of the dry run. :class:`Ros1Backend` (rospy) and
:class:`Ros2Backend` (rclpy) only supply the client calls: open a node, subscribe, advertise,
the time now, list a topic's peers, close. ROS is imported only when a ROS backend is built.

Python 3.8 compatible (a car's ROS Python: Noetic 3.8, Humble 3.10); no numpy. The loopback
backends (an in-process car, a fixed object pose) are in ``services/mushr_loopback.py``.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from typing import Any, Callable, Sequence, Tuple

from carpush_common.errors import CarpushError
from carpush_common.onboard.driver import DriveOutput

# typing's Callable and Sequence: runtime aliases, Python 3.8 cannot subscript collections.abc
PoseCallback = Callable[[Sequence[float], Sequence[float]], None]  # position xyz, quaternion xyzw
SpeedCallback = Callable[[float], None]
Peers = Tuple[Tuple[str, ...], Tuple[str, ...]]  # (publishing nodes, subscribing nodes)

CAR_NAME = "car"  # MuSHR's namespace for a lone car; several cars on one ROS master: car0, car1...
POSE_TOPIC = "/{car}/car_pose"  # simulation or motion capture
PARTICLE_FILTER_POSE_TOPIC = "/{car}/particle_filter/inferred_pose"
ODOM_TOPIC = "/{car}/vesc/odom"
NAVIGATION_TOPIC = "/{car}/mux/ackermann_cmd_mux/input/navigation"
SAFETY_TOPIC = "/{car}/mux/ackermann_cmd_mux/input/safety"
TELEOP_TOPIC = "/{car}/mux/ackermann_cmd_mux/input/teleop"  # the joystick (joy_teleop)
MUX_OUTPUT_TOPIC = "/{car}/mux/ackermann_cmd_mux/output"
OBJECT_TOPIC = "/mocap/object/pose"
DRIVE_FRAME = "base_link"  # the frame of a drive command: the car's own


class Backend:
    """A car (or a motion-capture feed): ``start`` registers the measurement callbacks,
    ``drive`` sends one drive command (thread-safe), ``close`` is safe to call twice."""

    name = "base"

    def start(self, on_pose: PoseCallback, on_speed: SpeedCallback | None = None) -> None:
        raise NotImplementedError

    def drive(self, out: DriveOutput) -> None:
        raise NotImplementedError

    def peers(self, topic: str) -> Peers:
        """Nodes publishing and subscribing ``topic`` (the dry run's graph check)."""
        raise CarpushError(f"the {self.name} backend has no graph to inspect")

    def close(self) -> None:
        pass


@dataclasses.dataclass(frozen=True)
class Topics:
    """ROS topics of one car (or of the object, with no command topics). ``mux_output``: the
    mux's output, which the dry run watches for its zeros (None: not checked). ``teleop``: the
    mux's joystick input, which the dry run watches for a joystick blocking navigation."""

    pose: str
    odom: str | None = None
    cmd: str | None = None
    safety: str | None = None
    mux_output: str | None = None
    teleop: str | None = None

    @classmethod
    def for_car(cls, car: str = CAR_NAME) -> Topics:
        """MuSHR's topics of the car in namespace ``car``."""
        return cls(
            pose=POSE_TOPIC.format(car=car),
            odom=ODOM_TOPIC.format(car=car),
            cmd=NAVIGATION_TOPIC.format(car=car),
            safety=SAFETY_TOPIC.format(car=car),
            mux_output=MUX_OUTPUT_TOPIC.format(car=car),
            teleop=TELEOP_TOPIC.format(car=car),
        )


def pose_fields(pose_stamped: Any) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    """``(position xyz, orientation xyzw)`` of a ``geometry_msgs/PoseStamped``."""
    p, q = pose_stamped.pose.position, pose_stamped.pose.orientation
    return (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)


def odom_speed(odometry: Any) -> float:
    """Forward speed (m/s) of a ``nav_msgs/Odometry``: ``twist.twist.linear.x`` (the VESC's odometry
    gives it in the car's own frame)."""
    return float(odometry.twist.twist.linear.x)


def fill_drive(m: Any, out: DriveOutput, stamp: Any, frame_id: str = DRIVE_FRAME) -> Any:
    """``ackermann_msgs/AckermannDriveStamped`` ``m`` set to ``out``: ``drive.speed`` m/s (rear
    axle, signed), ``drive.steering_angle`` rad (positive left), header stamped ``stamp`` in
    ``frame_id``; velocity, acceleration and jerk 0 (as fast as the car can: MuSHR reads only
    speed and steering)."""
    m.header.stamp = stamp
    m.header.frame_id = frame_id
    d = m.drive
    d.speed = float(out.speed)
    d.steering_angle = float(out.steer)
    d.steering_angle_velocity = 0.0
    d.acceleration = 0.0
    d.jerk = 0.0
    return m


class RosBackend(Backend):
    """The part ROS 1 and ROS 2 share (see the module); subclasses give the client calls."""

    def __init__(self, node_name: str, topics: Topics, frame_id: str = DRIVE_FRAME) -> None:
        self.node_name, self.topics, self.frame_id = node_name, topics, frame_id
        self._pubs: dict[str, Any] = {}
        self._lock = threading.Lock()
        # message classes, set by the subclass: PoseStamped, Odometry, AckermannDriveStamped
        self.pose_msg: Any = None
        self.odom_msg: Any = None
        self.drive_msg: Any = None

    # what a client library provides

    def _open(self) -> None:
        raise NotImplementedError

    def _subscribe(self, topic: str, msg_type: Any, callback: Callable[[Any], None]) -> None:
        raise NotImplementedError

    def _advertise(self, topic: str, msg_type: Any) -> Any:
        raise NotImplementedError

    def _stamp(self) -> Any:
        raise NotImplementedError

    # shared

    def start(self, on_pose: PoseCallback, on_speed: SpeedCallback | None = None) -> None:
        t = self.topics
        self._open()
        self._subscribe(t.pose, self.pose_msg, lambda m: on_pose(*pose_fields(m)))
        if t.odom and on_speed is not None:
            self._subscribe(t.odom, self.odom_msg, lambda m: on_speed(odom_speed(m)))
        for name, topic in (("navigation", t.cmd), ("safety", t.safety)):
            if topic:
                self._pubs[name] = self._advertise(topic, self.drive_msg)

    def drive(self, out: DriveOutput) -> None:
        m = fill_drive(self.drive_msg(), out, self._stamp(), self.frame_id)
        pub = self._pubs["safety" if out.safety else "navigation"]
        with self._lock:  # the drive loop and the e-stop's immediate zeros
            pub.publish(m)

    def subscribe_drive(self, topic: str, callback: Callable[[Any], None]) -> None:
        """Watch drive commands on ``topic`` (the dry run reads the mux's output)."""
        self._subscribe(topic, self.drive_msg, callback)


class Ros1Backend(RosBackend):
    """ROS 1 (Noetic; Debian's ROS 1 in the tests): rospy."""

    name = "ros1"

    def __init__(self, node_name: str, topics: Topics, frame_id: str = DRIVE_FRAME) -> None:
        super().__init__(node_name, topics, frame_id)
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
        self._rospy = rospy
        self.pose_msg, self.odom_msg, self.drive_msg = PoseStamped, Odometry, AckermannDriveStamped
        self._subs: list[Any] = []
        self._opened = False

    def _open(self) -> None:
        import rosgraph

        if not rosgraph.is_master_online():  # init_node would wait for it for ever
            raise CarpushError(f"no ROS master at {rosgraph.get_master_uri()}: start roscore")
        # rospy's logging setup gives the root logger its own handlers (the ROS log file): keep
        # ours beside them, or every carpush log line would go to ~/.ros/log only
        root = logging.getLogger()
        handlers, level = list(root.handlers), root.level
        # carpush's StopFlag owns SIGINT/SIGTERM
        self._rospy.init_node(self.node_name, anonymous=False, disable_signals=True)
        for h in handlers:
            if h not in root.handlers:
                root.addHandler(h)
        root.setLevel(level)
        self._opened = True

    def _subscribe(self, topic: str, msg_type: Any, callback: Callable[[Any], None]) -> None:
        self._subs.append(self._rospy.Subscriber(topic, msg_type, callback))

    def _advertise(self, topic: str, msg_type: Any) -> Any:
        return self._rospy.Publisher(topic, msg_type, queue_size=1)

    def _stamp(self) -> Any:
        return self._rospy.Time.now()

    def peers(self, topic: str) -> Peers:
        import rosgraph

        pubs, subs, _ = rosgraph.Master("/" + self.node_name).getSystemState()
        return (
            tuple(n for t, nodes in pubs if t == topic for n in nodes),
            tuple(n for t, nodes in subs if t == topic for n in nodes),
        )

    def close(self) -> None:
        for s in self._subs:
            s.unregister()
        self._subs.clear()
        for p in self._pubs.values():
            p.unregister()
        self._pubs.clear()
        if self._opened:
            self._opened = False
            self._rospy.signal_shutdown("carpush mushr stopped")


class Ros2Backend(RosBackend):
    """ROS 2 (the MuSHR Humble port): rclpy, spun on its own thread. Not run here (rclpy does
    not install on this machine); everything but these client calls is tested through ROS 1."""

    name = "ros2"

    def __init__(self, node_name: str, topics: Topics, frame_id: str = DRIVE_FRAME) -> None:
        super().__init__(node_name, topics, frame_id)
        try:
            import rclpy
            from ackermann_msgs.msg import AckermannDriveStamped
            from geometry_msgs.msg import PoseStamped
            from nav_msgs.msg import Odometry
            from rclpy.executors import SingleThreadedExecutor
            from rclpy.signals import SignalHandlerOptions
        except ImportError as err:
            raise CarpushError(
                f"--backend ros2 needs rclpy, ackermann_msgs, geometry_msgs and nav_msgs "
                f"(source /opt/ros/humble/setup.bash on the car): {err}"
            ) from None
        self._rclpy, self._executor_cls = rclpy, SingleThreadedExecutor
        self._no_signals = SignalHandlerOptions.NO  # carpush's StopFlag owns SIGINT/SIGTERM
        self.pose_msg, self.odom_msg, self.drive_msg = PoseStamped, Odometry, AckermannDriveStamped
        self._node: Any = None
        self._executor: Any = None
        self._thread: threading.Thread | None = None

    def _open(self) -> None:
        rclpy = self._rclpy
        rclpy.init(args=None, signal_handler_options=self._no_signals)
        self._node = rclpy.create_node(self.node_name)
        self._executor = self._executor_cls()
        self._executor.add_node(self._node)
        self._thread = threading.Thread(target=self._executor.spin, name="rclpy", daemon=True)
        self._thread.start()

    def _subscribe(self, topic: str, msg_type: Any, callback: Callable[[Any], None]) -> None:
        self._node.create_subscription(msg_type, topic, callback, 10)

    def _advertise(self, topic: str, msg_type: Any) -> Any:
        return self._node.create_publisher(msg_type, topic, 1)

    def _stamp(self) -> Any:
        return self._node.get_clock().now().to_msg()

    def peers(self, topic: str) -> Peers:
        node = self._node
        return (
            tuple(i.node_name for i in node.get_publishers_info_by_topic(topic)),
            tuple(i.node_name for i in node.get_subscriptions_info_by_topic(topic)),
        )

    def close(self) -> None:
        if self._node is None:
            return
        self._executor.shutdown()
        self._node.destroy_node()
        self._node = None
        self._rclpy.try_shutdown()
        if self._thread is not None:
            self._thread.join(timeout=1.0)


def make_backend(name: str, node_name: str, topics: Topics) -> RosBackend:
    """A ROS backend by name (the loopback ones are in ``services.mushr_loopback``)."""
    if name == "ros1":
        return Ros1Backend(node_name, topics)
    if name == "ros2":
        return Ros2Backend(node_name, topics)
    raise CarpushError(f"a ROS backend is ros1 or ros2, got {name!r}")
