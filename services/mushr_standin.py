"""Stand-in MuSHR cars and a pushed object as real ROS 1 nodes (rospy), for tests and rehearsals
without hardware.

``python -m services.mushr_standin car --name car0 --start=X,Y,TH``: one car in the namespace
``/car0`` (MuSHR's topics, ../shared/reference/mushr.md): the command mux on
``/car0/mux/ackermann_cmd_mux/input/{safety,teleop,navigation,default}`` (priorities 10, 5, 1, 0,
0.2 s timeouts) forwarding to ``/car0/mux/ackermann_cmd_mux/output``, the kinematic car of
``carpush_common.onboard.standin`` behind it (stepped at ``--rate``, 100 Hz), its ``base_link`` pose on
``/car0/car_pose`` (``geometry_msgs/PoseStamped``, ``--pose-rate`` 100 Hz, like motion capture)
and its VESC odometry on ``/car0/vesc/odom`` (``nav_msgs/Odometry``, ``--odom-rate`` 50 Hz).
``--vesc-min-speed 0.26`` models the current VESC driver. ``--log FILE`` writes one JSON line per
step (monotonic time, the mux's input, the car's speed) for timing checks.

``python -m services.mushr_standin object --size L,W --start=X,Y,TH --cars car0,car1``: the
pushed box (:class:`carpush_common.onboard.standin.StickyObject`) carried by the cars whose bumpers push
it, read from their pose and odometry topics; its centre's pose on ``/mocap/object/pose``.

``python -m services.mushr_standin dump-bag FILE``: a rosbag's messages as JSON lines, for tests
that check recorded ROS traffic.

Run it with a Python that has rospy and the message packages (``.venv-ros1`` from
deploy/ros1-debian.sh, or a sourced ROS install) and ``ROS_MASTER_URI`` set. It needs numpy
(``carpush_common.kinematics``); the onboard adapter does not.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

from carpush_common.config import CarModel, load_scenario
from carpush_common.errors import CarpushError
from carpush_common.onboard.driver import planar_pose
from carpush_common.onboard.standin import MUX_INPUTS, AckermannMux, KinematicCar, StickyObject
from services.mushr_ros import MUX_OUTPUT_TOPIC, OBJECT_TOPIC, ODOM_TOPIC, POSE_TOPIC

REAR_AXLE_OFFSET = -0.158  # m, base_link to the rear axle along the heading (racecar-uw-nano)


def _triple(text: str) -> tuple[float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 3 or not all(math.isfinite(p) for p in parts):
        raise argparse.ArgumentTypeError(f"expected X,Y,THETA, got {text!r}")
    return (parts[0], parts[1], parts[2])


def _pair(text: str) -> tuple[float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 2 or not all(math.isfinite(p) and p > 0 for p in parts):
        raise argparse.ArgumentTypeError(f"expected LENGTH,WIDTH (m), got {text!r}")
    return (parts[0], parts[1])


def _ros() -> Any:
    try:
        import rospy
    except ImportError as err:
        raise CarpushError(f"the stand-in needs rospy (deploy/ros1-debian.sh): {err}") from None
    return rospy


def _quaternion(theta: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(theta / 2.0), math.cos(theta / 2.0))


def _set_pose(pose_msg: Any, x: float, y: float, theta: float) -> None:
    pose_msg.position.x, pose_msg.position.y, pose_msg.position.z = x, y, 0.0
    q = pose_msg.orientation
    q.x, q.y, q.z, q.w = _quaternion(theta)


def run_car(args: argparse.Namespace) -> int:
    rospy = _ros()
    from ackermann_msgs.msg import AckermannDriveStamped
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry

    scenario = load_scenario(args.scenario) if args.scenario else None
    car_model = scenario.robots.car if scenario is not None else CarModel()
    # drive like car N of the scenario's [actuation] (breakaway, gain, offset...): the ideal car
    real = None
    if scenario is not None and args.actuation_of is not None:
        real = scenario.actuation.for_car(args.actuation_of)
    name = args.name
    rospy.init_node(f"standin_{name}", anonymous=False)
    lock = threading.Lock()
    mux = AckermannMux()
    car = KinematicCar(car_model, args.start, args.vesc_min_speed, real)
    prefix = f"/{name}/mux/ackermann_cmd_mux/input/"

    def on_input(input_name: str) -> Any:
        def cb(m: Any) -> None:
            with lock:
                mux.command(input_name, m.drive.speed, m.drive.steering_angle, time.monotonic())

        return cb

    subs = [
        rospy.Subscriber(prefix + n, AckermannDriveStamped, on_input(n), queue_size=5)
        for n, _ in MUX_INPUTS
    ]
    pub_pose = rospy.Publisher(POSE_TOPIC.format(car=name), PoseStamped, queue_size=5)
    pub_odom = rospy.Publisher(ODOM_TOPIC.format(car=name), Odometry, queue_size=5)
    pub_mux = rospy.Publisher(
        MUX_OUTPUT_TOPIC.format(car=name), AckermannDriveStamped, queue_size=5
    )
    log = open(args.log, "a", buffering=1) if args.log else None  # noqa: SIM115
    dt = 1.0 / args.rate
    pose_every = max(1, round(args.rate / args.pose_rate))
    odom_every = max(1, round(args.rate / args.odom_rate))
    print("READY", flush=True)
    step = 0
    nxt = time.monotonic()
    try:
        while not rospy.is_shutdown():
            now = time.monotonic()
            with lock:
                out = mux.select(now)
                car.step(out.speed, out.steer, dt)
                bx, by, th = car.base_link(REAR_AXLE_OFFSET)
                v, steer = car.odometry, car.steer
            stamp = rospy.Time.now()
            if out.source != "none":
                m = AckermannDriveStamped()
                m.header.stamp = stamp
                m.header.frame_id = "base_link"
                m.drive.speed, m.drive.steering_angle = out.speed, out.steer
                pub_mux.publish(m)
            if step % pose_every == 0:
                p = PoseStamped()
                p.header.stamp, p.header.frame_id = stamp, args.frame
                _set_pose(p.pose, bx, by, th)
                pub_pose.publish(p)
            if step % odom_every == 0:
                o = Odometry()
                o.header.stamp, o.header.frame_id, o.child_frame_id = stamp, "odom", "base_link"
                _set_pose(o.pose.pose, bx, by, th)
                o.twist.twist.linear.x = v
                o.twist.twist.angular.z = v * math.tan(steer) / car_model.wheelbase
                pub_odom.publish(o)
            if log is not None:
                log.write(
                    json.dumps(
                        {"t": now, "source": out.source, "cmd": out.speed, "v": v, "steer": steer}
                    )
                    + "\n"
                )
            step += 1
            nxt += dt
            if nxt < time.monotonic() - 0.5:  # a stall: restart the schedule
                nxt = time.monotonic()
            time.sleep(max(0.0, nxt - time.monotonic()))
    finally:
        for s in subs:
            s.unregister()
        if log is not None:
            log.close()
    return 0


def run_object(args: argparse.Namespace) -> int:
    rospy = _ros()
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry

    car_model = load_scenario(args.scenario).robots.car if args.scenario else CarModel()
    rospy.init_node("standin_object", anonymous=False)
    box = StickyObject(args.size, args.start)
    lock = threading.Lock()
    poses: dict[int, tuple[float, float, float]] = {}
    speeds: dict[int, float] = {}

    def on_pose(i: int) -> Any:
        def cb(m: Any) -> None:
            p, q = m.pose.position, m.pose.orientation
            pose = planar_pose((p.x, p.y, p.z), (q.x, q.y, q.z, q.w), args.rear_axle_offset)
            with lock:
                poses[i] = pose

        return cb

    def on_odom(i: int) -> Any:
        def cb(m: Any) -> None:
            with lock:
                speeds[i] = m.twist.twist.linear.x

        return cb

    subs = []
    for i, name in enumerate(args.cars):
        subs.append(rospy.Subscriber(POSE_TOPIC.format(car=name), PoseStamped, on_pose(i)))
        subs.append(rospy.Subscriber(ODOM_TOPIC.format(car=name), Odometry, on_odom(i)))
    pub = rospy.Publisher(args.topic, PoseStamped, queue_size=5)
    dt = 1.0 / args.rate
    print("READY", flush=True)
    nxt = time.monotonic()
    try:
        while not rospy.is_shutdown():
            with lock:
                cars = [(i, poses[i], speeds.get(i, 0.0)) for i in poses]
            x, y, th = box.update(cars, car_model.bumper_front)
            m = PoseStamped()
            m.header.stamp, m.header.frame_id = rospy.Time.now(), args.frame
            _set_pose(m.pose, x, y, th)
            pub.publish(m)
            nxt += dt
            if nxt < time.monotonic() - 0.5:
                nxt = time.monotonic()
            time.sleep(max(0.0, nxt - time.monotonic()))
    finally:
        for s in subs:
            s.unregister()
    return 0


def _fields(m: Any) -> Any:
    """A ROS message as plain JSON data (nested slots; times as float seconds)."""
    if hasattr(m, "to_sec"):  # rospy.Time, rospy.Duration
        return m.to_sec()
    if hasattr(m, "__slots__") and hasattr(m, "_slot_types"):
        return {k: _fields(getattr(m, k)) for k in m.__slots__}
    if isinstance(m, (list, tuple)):
        return [_fields(v) for v in m]
    return m


def dump_bag(args: argparse.Namespace) -> int:
    try:
        import rosbag
    except ImportError as err:
        raise CarpushError(f"dump-bag needs rosbag (deploy/ros1-debian.sh): {err}") from None
    with rosbag.Bag(str(args.bag)) as bag:
        for topic, m, t in bag.read_messages():
            row = {"topic": topic, "t": t.to_sec(), "type": m._type, "msg": _fields(m)}
            print(json.dumps(row))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mushr_standin", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    c = sub.add_parser("car", help="one stand-in car")
    c.add_argument("--name", default="car", help="ROS namespace (car, car0...)")
    c.add_argument("--start", type=_triple, default=(0.0, 0.0, 0.0), metavar="X,Y,TH")
    c.add_argument("--scenario", type=Path, default=None, help="car limits (default MuSHR)")
    c.add_argument("--vesc-min-speed", type=float, default=0.0, metavar="MPS")
    c.add_argument(
        "--actuation-of",
        type=int,
        default=None,
        metavar="N",
        help="drive like car N of the scenario's [actuation] (default: the ideal car)",
    )
    c.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="physics step")
    c.add_argument("--pose-rate", type=float, default=100.0, metavar="HZ")
    c.add_argument("--odom-rate", type=float, default=50.0, metavar="HZ")
    c.add_argument("--frame", default="map", help="frame of the pose (the fleet's world)")
    c.add_argument("--log", type=Path, default=None, help="JSON lines, one per step")
    o = sub.add_parser("object", help="the pushed box")
    o.add_argument("--size", type=_pair, required=True, metavar="L,W")
    o.add_argument("--start", type=_triple, required=True, metavar="X,Y,TH")
    o.add_argument("--cars", type=lambda s: s.split(","), required=True, help="car0,car1")
    o.add_argument("--scenario", type=Path, default=None, help="bumper geometry")
    o.add_argument("--topic", default=OBJECT_TOPIC)
    o.add_argument("--rate", type=float, default=100.0, metavar="HZ")
    o.add_argument("--frame", default="map")
    o.add_argument(
        "--rear-axle-offset",
        type=float,
        default=REAR_AXLE_OFFSET,
        metavar="M",
        help="the cars' pose topics' point to the rear axle (0: racecar_state's car_pose)",
    )
    d = sub.add_parser("dump-bag", help="a rosbag as JSON lines")
    d.add_argument("bag", type=Path)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.what == "car":
            return run_car(args)
        if args.what == "object":
            return run_object(args)
        return dump_bag(args)
    except CarpushError as err:
        print(f"mushr_standin: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
