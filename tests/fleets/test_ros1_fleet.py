"""A two-car mission over a real ROS 1 graph (slow): rosmaster; two stand-in MuSHR cars
(``/car0``, ``/car1``) and the stand-in pushed box as rospy nodes; per car the onboard adapter
``python -m services.mushr_adapter --backend ros1`` on the ROS Python and the unchanged controller
``carpush car``; the world bridge ``--world --backend ros1`` fed by the box's ROS pose topic; the
unchanged ``carpush coordinator --world real``; a zenoh router; ``rosbag record`` on every topic
the adapters and the world bridge touch. Skipped without ROS (deploy/ros1-debian.sh).

The mission must finish "done" with the box at its goal, and the recorded ROS traffic must carry the
fleet's commands field for field (speed, steering angle, frame, stamps; zeros only on the safety
input); then the coordinator is killed and both cars must get zeros on the safety input within
0.3 s. The test prints the figures (docs/real-cars.md quotes them).
"""

from __future__ import annotations

import itertools
import json
import math
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh
from ros1_graph import ROOT, ROS1_PYTHON, RosGraph, ros_graph

from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.mission.plan_legs import initial_car_poses
from carpush_common.planning.pipeline import make_plan
from services import transport
from tests.support import request_mission, wait_until

SCENARIO = ROOT / "scenarios" / "case1.toml"
FLEET = "ros1-fleet"


def stand_in_steps(path: Path) -> list[dict[str, float | str]]:
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def dump_bag(graph: RosGraph, bag: Path) -> list[dict]:
    r = subprocess.run(
        [str(ROS1_PYTHON), "-m", "services.mushr_standin", "dump-bag", str(bag)],
        cwd=ROOT,
        env=graph.env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    return [json.loads(line) for line in r.stdout.splitlines()]


def f32(x: float) -> float:
    """``x`` as the float32 an AckermannDrive field carries."""
    import struct

    return float(struct.unpack("f", struct.pack("f", x))[0])


@pytest.mark.slow
def test_two_car_mission_over_ros1_completes_and_the_coordinators_loss_stops_the_cars(
    tmp_path: Path,
) -> None:
    scenario = load_scenario(SCENARIO)
    n = scenario.robots.count
    car = scenario.robots.car
    starts = initial_car_poses(make_plan(scenario), car)
    port = transport.free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    zflags = ["--fleet", FLEET, "--mode", "client", "--connect", ep]
    names = [f"car{i}" for i in range(n)]
    topics = ["/mocap/object/pose"]
    for name in names:
        topics += [
            f"/{name}/mux/ackermann_cmd_mux/input/navigation",
            f"/{name}/mux/ackermann_cmd_mux/input/safety",
            f"/{name}/car_pose",
            f"/{name}/vesc/odom",
        ]
    bag = tmp_path / "traffic.bag"
    with (
        ros_graph(tmp_path) as graph,
        zenoh.open(transport.build_config("router", listen=[ep])) as router,
    ):
        lock = threading.Lock()
        commands: dict[int, list[msg.CarCommand]] = {i: [] for i in range(n)}
        states: dict[int, list[msg.CarState]] = {i: [] for i in range(n)}
        objects: list[msg.ObjectState] = []
        missions: list[msg.MissionStatus] = []

        def collect(
            kind: type[msg.Message], into: list[Any] | dict[int, list[Any]]
        ) -> Callable[[zenoh.Sample], None]:
            def cb(sample: zenoh.Sample) -> None:
                m = kind.decode(transport.payload_bytes(sample))
                with lock:
                    if isinstance(into, dict):
                        into[m.car].append(m)  # type: ignore[attr-defined]
                    else:
                        into.append(m)

            return cb

        subs = [
            router.declare_subscriber(keys.car_cmd_all(FLEET), collect(msg.CarCommand, commands)),
            router.declare_subscriber(keys.car_state_all(FLEET), collect(msg.CarState, states)),
            router.declare_subscriber(keys.object_state(FLEET), collect(msg.ObjectState, objects)),
            router.declare_subscriber(
                keys.mission_status(FLEET), collect(msg.MissionStatus, missions)
            ),
        ]
        watch = transport.LivelinessWatch(router, FLEET)
        try:
            logs = {}
            for i, name in enumerate(names):
                logs[i] = tmp_path / f"{name}.jsonl"
                pose = ",".join(f"{v:.6f}" for v in starts[i])
                graph.spawn(
                    name,
                    [
                        "-m",
                        "services.mushr_standin",
                        "car",
                        "--name",
                        name,
                        f"--start={pose}",
                        "--scenario",
                        str(SCENARIO),
                        "--log",
                        str(logs[i]),
                    ],
                )
            o = scenario.object
            graph.spawn(
                "object",
                [
                    "-m",
                    "services.mushr_standin",
                    "object",
                    "--size",
                    f"{o.size[0]},{o.size[1]}",
                    "--start=" + ",".join(map(str, o.start)),
                    "--cars",
                    ",".join(names),
                    "--scenario",
                    str(SCENARIO),
                ],
            )
            graph.spawn("rosbag", ["rosbag", "record", "-O", str(bag), *topics], python=False)
            graph.spawn(
                "world",
                ["-m", "services.mushr_adapter", "--world", "--backend", "ros1", *zflags],
            )
            for i, name in enumerate(names):
                graph.spawn(
                    f"mushr{i}",
                    [
                        "-m",
                        "services.mushr_adapter",
                        str(SCENARIO),
                        "--id",
                        str(i),
                        "--backend",
                        "ros1",
                        "--car-name",
                        name,
                        *zflags,
                    ],
                )
                graph.spawn(
                    f"controller{i}",
                    [
                        sys.executable,
                        "-m",
                        "services.cli",
                        "car",
                        str(SCENARIO),
                        "--id",
                        str(i),
                        *zflags,
                    ],
                    python=False,
                )
            graph.spawn(
                "coordinator",
                [
                    sys.executable,
                    "-m",
                    "services.cli",
                    "coordinator",
                    str(SCENARIO),
                    "--world",
                    "real",
                    "--lead-time",
                    "0.1",
                    "--insecure",  # a loopback router without certificates (docs/security.md)
                    *zflags,
                ],
                python=False,
            )
            need = ["sim", "coordinator", *transport.car_services(n)]
            missing = watch.wait_for(need, 180.0)
            assert not missing, (missing, {k: graph.log(k)[-2000:] for k in graph.procs})
            wait_until(lambda: len(objects) > 5 and all(states.values()), 30.0)

            request_mission(router, FLEET, "ros1", timeout=120.0)
            t_accept = time.monotonic()
            wait_until(lambda: any(m.finished for m in missions), 240.0, what=lambda: missions[-1:])
            t_done = time.monotonic()
            final = [m for m in missions if m.finished][-1]
            assert final.state == "done", (final.state, final.reason)
            phases = {m.state for m in missions}
            assert {"positioning", "pushing"} <= phases, phases
            time.sleep(0.5)
            with lock:
                obj = objects[-1]
                last_states = {i: states[i][-1] for i in range(n)}
                cmds = {i: list(commands[i]) for i in range(n)}
            goal = scenario.object.goal
            assert math.dist(obj.pose[:2], goal[:2]) < 0.1, obj  # the coordinator's "done"

            # the coordinator dies: every adapter latches zeros on its car's safety input
            t_kill = time.monotonic()
            graph.stop("coordinator", signal.SIGKILL)
            time.sleep(1.0)
            kill_to_safety = []
            for i in range(n):
                after = [r for r in stand_in_steps(logs[i]) if float(r["t"]) > t_kill]
                first = next(r for r in after if r["source"] == "safety")
                assert float(first["cmd"]) == 0.0
                kill_to_safety.append(float(first["t"]) - t_kill)
                assert after[-1]["source"] == "safety" and float(after[-1]["v"]) == 0.0
            assert max(kill_to_safety) < 0.3, kill_to_safety
        finally:
            graph.stop("rosbag")
            for s in subs:
                s.undeclare()
            watch.close()
        for name in [k for k in graph.procs if k.startswith(("mushr", "world"))]:
            assert graph.stop(name) == 0, graph.log(name)[-3000:]

        # the recorded ROS traffic
        rows = dump_bag(graph, bag)
    by_topic: dict[str, list[dict]] = {}
    for r in rows:
        by_topic.setdefault(r["topic"], []).append(r)
    for i, name in enumerate(names):
        nav = by_topic[f"/{name}/mux/ackermann_cmd_mux/input/navigation"]
        safety = by_topic[f"/{name}/mux/ackermann_cmd_mux/input/safety"]
        assert all(r["type"] == "ackermann_msgs/AckermannDriveStamped" for r in nav + safety)
        stamps = [r["msg"]["header"]["stamp"] for r in nav]
        assert all(b > a for a, b in itertools.pairwise(stamps)), "stamps not increasing"
        lag = [r["t"] - r["msg"]["header"]["stamp"] for r in nav]
        assert 0.0 <= statistics.median(lag) < 0.05 and max(lag) < 0.5, (min(lag), max(lag))
        assert {r["msg"]["header"]["frame_id"] for r in nav + safety} == {"base_link"}
        period = statistics.median(b - a for a, b in itertools.pairwise(stamps))
        assert 0.015 < period < 0.03, period  # the adapter's 50 Hz
        sent = {(f32(c.speed), f32(c.steer)) for c in cmds[i]}
        moving = [r["msg"]["drive"] for r in nav if r["msg"]["drive"]["speed"] != 0.0]
        assert len(moving) > 100, len(moving)
        unmatched = [d for d in moving if (d["speed"], d["steering_angle"]) not in sent]
        assert not unmatched, unmatched[:5]  # every driven command is a controller's, unchanged
        for d in (r["msg"]["drive"] for r in nav):
            assert abs(d["speed"]) <= f32(car.max_speed) and abs(d["steering_angle"]) <= f32(
                car.max_steer
            )
            assert d["steering_angle_velocity"] == d["acceleration"] == d["jerk"] == 0.0
        assert safety, "no e-stop zeros on the safety input"
        assert all(
            r["msg"]["drive"]["speed"] == 0.0 and r["msg"]["drive"]["steering_angle"] == 0.0
            for r in safety
        )
        # the state the fleet saw is the pose topic's base_link moved to the rear axle
        p = by_topic[f"/{name}/car_pose"][-1]["msg"]
        assert p["header"]["frame_id"] == "map"
        q = p["pose"]["orientation"]
        th = math.atan2(2 * q["w"] * q["z"], 1 - 2 * q["z"] ** 2)
        rear = (
            p["pose"]["position"]["x"] - 0.158 * math.cos(th),
            p["pose"]["position"]["y"] - 0.158 * math.sin(th),
        )
        assert math.dist(last_states[i].pose[:2], rear) < 2e-3, (last_states[i], rear)
    print(
        f"mission done {t_done - t_accept:.1f} s after it was accepted; object at "
        f"({obj.pose[0]:.3f}, {obj.pose[1]:.3f}, {obj.pose[2]:.3f}); coordinator killed -> "
        f"zeros on the safety inputs after {', '.join(f'{d * 1e3:.0f}' for d in kill_to_safety)} ms"
    )
