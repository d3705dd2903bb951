"""The tests' hands and eyes beside MuSHR's real chain (a rospy node, run with the ROS Python).

``python tests/mushr/probe.py --cars car0,car1 --control FILE --log FILE``:

- places each car: racecar_state integrates odometry from wherever ``initialpose`` put it, so for
  every new ``gen`` in the control file (JSON ``{"gen": k, "starts": [[x, y, th], ...],
  "buttons": {"car0": [5], ...}}``) it publishes ``/carI/initialpose`` until ``/carI/car_pose``
  is within 2 mm and 2 mrad of the start, then logs ``{"kind": "placed", "gen": k}``;
- is each car's joystick: ``sensor_msgs/Joy`` on ``/carI/teleop/joy`` at 20 Hz (joy_node's
  autorepeat rate in MuSHR's joy_teleop.yaml) with the buttons the control file holds for that car
  (5 is RB, the autonomous-control deadman), logging every change;
- records ``/carI/car_pose`` and ``/carI/vesc/odom`` as JSON lines with ``time.monotonic()``, the
  clock the tests' fault times are taken on.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import threading
import time
from pathlib import Path
from typing import Any

import rospy
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Joy


def yaw(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--cars", required=True)
    p.add_argument("--control", type=Path, required=True)
    p.add_argument("--log", type=Path, required=True)
    args = p.parse_args()
    cars = args.cars.split(",")
    rospy.init_node("carpush_test_probe", disable_signals=True)
    lock = threading.Lock()
    out = open(args.log, "a", buffering=1)  # noqa: SIM115 (open for the node's life)

    def write(row: dict[str, Any]) -> None:
        row["t"] = time.monotonic()
        with lock:
            out.write(json.dumps(row) + "\n")

    poses: dict[str, tuple[float, float, float]] = {}

    def on_pose(name: str) -> Any:
        def cb(m: Any) -> None:
            pose = (m.pose.position.x, m.pose.position.y, yaw(m.pose.orientation))
            poses[name] = pose
            write({"kind": "pose", "car": name, "pose": pose, "frame": m.header.frame_id})

        return cb

    def on_odom(name: str) -> Any:
        def cb(m: Any) -> None:
            write({"kind": "odom", "car": name, "v": m.twist.twist.linear.x})

        return cb

    subs = [rospy.Subscriber(f"/{c}/car_pose", PoseStamped, on_pose(c)) for c in cars]
    subs += [rospy.Subscriber(f"/{c}/vesc/odom", Odometry, on_odom(c)) for c in cars]
    init = {
        c: rospy.Publisher(f"/{c}/initialpose", PoseWithCovarianceStamped, queue_size=1)
        for c in cars
    }
    joys = {c: rospy.Publisher(f"/{c}/teleop/joy", Joy, queue_size=1) for c in cars}
    print("READY", flush=True)
    gen, placed, held = -1, True, {c: () for c in cars}
    control: dict[str, Any] = {}
    last_init = 0.0
    while not rospy.is_shutdown():
        with contextlib.suppress(OSError, ValueError):  # being replaced: the next round
            control = json.loads(args.control.read_text())
        if control.get("gen", -1) != gen:
            gen, placed = control["gen"], False
        now = time.monotonic()
        if not placed:
            starts = control["starts"]
            ok = all(
                c in poses
                and math.dist(poses[c][:2], s[:2]) < 2e-3
                and abs(math.remainder(poses[c][2] - s[2], math.tau)) < 2e-3
                for c, s in zip(cars, starts, strict=True)
            )
            if ok:
                placed = True
                write({"kind": "placed", "gen": gen})
            elif now - last_init > 0.3:
                last_init = now
                for c, (x, y, th) in zip(cars, starts, strict=True):
                    m = PoseWithCovarianceStamped()
                    m.header.stamp, m.header.frame_id = rospy.Time.now(), "map"
                    m.pose.pose.position.x, m.pose.pose.position.y = x, y
                    m.pose.pose.orientation.z = math.sin(th / 2.0)
                    m.pose.pose.orientation.w = math.cos(th / 2.0)
                    init[c].publish(m)
        for c in cars:
            buttons = tuple(control.get("buttons", {}).get(c, ()))
            if buttons != held[c]:
                held[c] = buttons
                write({"kind": "joy", "car": c, "buttons": list(buttons)})
            j = Joy()
            j.header.stamp = rospy.Time.now()
            j.axes = [0.0] * 6
            j.buttons = [1 if b in buttons else 0 for b in range(12)]
            joys[c].publish(j)
        time.sleep(0.05)
    for s in subs:
        s.unregister()
    out.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
