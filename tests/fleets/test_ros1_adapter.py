"""The onboard adapter against a real ROS 1 graph: rosmaster, the stand-in MuSHR car as a rospy
node (``services/mushr_standin.py``) and ``python -m services.mushr_adapter --backend ros1`` run by
the ROS Python (Debian's /usr/bin/python3 in .venv-ros1, not carpush's .venv), with a zenoh router
and the fleet's side in this test. Skipped without ROS (deploy/ros1-debian.sh installs it).

The fast test checks the wiring in one graph: the adapter's node, topics and message types in the
master, commands in -> the car's mux passes them on navigation -> the car moves -> states out at
the rear axle with the odometry's speed, the e-stop -> zeros on the safety input, and the adapter
killed -> the mux's 0.2 s timeout stops the car. The slow ones measure those timings over several
trials and run the dry run.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import statistics
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh
from ros1_graph import RosGraph, ros_graph

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from services import transport
from tests.support import wait_until

FLEET = "ros1-test"
START = (0.5, -0.25, 0.3)  # the stand-in car's rear-axle start pose (m, m, rad)


def steps(log: Path) -> list[dict[str, float | str]]:
    """The stand-in car's per-step log (monotonic t, mux source, commanded and actual speed)."""
    rows = []
    for line in log.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):  # the line being written
            rows.append(json.loads(line))
    return rows


@dataclass
class Fleet:
    """The fleet's side of one car: a zenoh router with the test's publishers and the states."""

    session: zenoh.Session
    endpoint: str
    states: list[msg.CarState] = field(default_factory=list)
    tick: int = 0
    lease: int = 1  # the mission lease the test's heartbeat names (it plays the coordinator)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def on_state(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.states.append(msg.CarState.decode(transport.payload_bytes(sample)))

    def last_state(self) -> msg.CarState | None:
        with self._lock:
            return self.states[-1] if self.states else None

    def clock_and_command(self, speed: float, steer: float = 0.0) -> None:
        s = self.session
        s.put(
            keys.clock(FLEET),
            msg.ClockTick(
                tick=self.tick, t=0.05 * self.tick, period=0.05, mode="realtime"
            ).encode(),
        )
        s.put(
            keys.mission_heartbeat(FLEET),
            msg.MissionHeartbeat(mission="ros1", lease=self.lease, seq=self.tick).encode(),
        )
        s.put(
            keys.car_cmd(FLEET, 0),
            msg.CarCommand(car=0, tick=self.tick, speed=speed, steer=steer).encode(),
        )
        self.tick += 1

    def estop(self, engaged: bool) -> None:
        """Engage (anyone may), or release as a coordinator does: for a new mission's lease."""
        if engaged:
            stop = msg.EmergencyStop(source="test", reason="ros1", t=0.0)
            self.session.put(keys.estop(FLEET), stop.encode())
            return
        self.lease += 1
        release = msg.EmergencyStop(
            source="coordinator", reason="ros1", t=0.0, engaged=False, lease=self.lease
        )
        self.session.put(keys.estop_release(FLEET), release.encode())


@pytest.fixture
def car_graph(tmp_path: Path) -> Iterator[tuple[RosGraph, Fleet, Path]]:
    """rosmaster + the stand-in car ``/car`` + a zenoh router; the adapter is started by the test."""
    port = transport.free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    with (
        ros_graph(tmp_path) as graph,
        zenoh.open(transport.build_config("router", listen=[ep])) as session,
    ):
        fleet = Fleet(session, ep)
        sub = session.declare_subscriber(keys.car_state(FLEET, 0), fleet.on_state)
        log = tmp_path / "car.jsonl"
        start = ",".join(map(str, START))
        graph.spawn(
            "car",
            ["-m", "services.mushr_standin", "car", f"--start={start}", "--log", str(log)],
        )
        assert graph.wait_log("car", "READY"), graph.log("car")
        try:
            yield graph, fleet, log
        finally:
            sub.undeclare()


def start_adapter(graph: RosGraph, fleet: Fleet, name: str = "adapter") -> None:
    graph.spawn(
        name,
        [
            "-m",
            "services.mushr_adapter",
            "--id",
            "0",
            "--backend",
            "ros1",
            "--fleet",
            FLEET,
            "--mode",
            "client",
            "--connect",
            fleet.endpoint,
        ],
    )
    assert graph.wait_log(name, "READY", 30.0), graph.log(name)


def test_adapter_drives_the_standin_car_through_a_real_rosmaster(
    car_graph: tuple[RosGraph, Fleet, Path],
) -> None:
    graph, fleet, log = car_graph
    start_adapter(graph, fleet)
    nav = "/car/mux/ackermann_cmd_mux/input/navigation"
    safety = "/car/mux/ackermann_cmd_mux/input/safety"
    pubs, subs = graph.state()
    node = "/carpush_mushr_0"
    assert node in pubs[nav] and node in pubs[safety], pubs
    assert node in subs["/car/car_pose"] and node in subs["/car/vesc/odom"], subs
    assert "/standin_car" in subs[nav] and "/standin_car" in subs[safety], subs
    types = graph.topic_types()
    assert types[nav] == types[safety] == "ackermann_msgs/AckermannDriveStamped", types

    # at rest: the state is the stand-in's rear axle (base_link moved back 0.158 m)
    def answered() -> bool:
        fleet.clock_and_command(0.0)
        return fleet.last_state() is not None

    wait_until(answered, 10)
    s0 = fleet.last_state()
    assert s0 is not None
    assert math.dist(s0.pose[:2], START[:2]) < 1e-3 and abs(s0.pose[2] - START[2]) < 1e-3, s0

    # commands -> the mux passes navigation -> the car moves along its heading at the speed
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        fleet.clock_and_command(0.4, 0.0)
        time.sleep(0.05)
    s1 = fleet.last_state()
    assert s1 is not None and abs(s1.speed - 0.4) < 0.02, s1
    moved = (s1.pose[0] - s0.pose[0]) * math.cos(START[2]) + (s1.pose[1] - s0.pose[1]) * math.sin(
        START[2]
    )
    assert 0.25 < moved < 0.45, (s0, s1)
    rows = steps(log)
    assert any(r["source"] == "navigation" and r["cmd"] == pytest.approx(0.4) for r in rows)

    # the e-stop: zeros on the safety input while navigation commands keep coming
    t_stop = time.monotonic()
    fleet.estop(True)
    for _ in range(10):
        fleet.clock_and_command(0.4, 0.0)
        time.sleep(0.05)
    rows = [r for r in steps(log) if float(r["t"]) > t_stop]
    first_safety = next(r for r in rows if r["source"] == "safety")
    assert float(first_safety["cmd"]) == 0.0
    # from then on the navigation commands never reach the car (a starved adapter may let the
    # safety input time out too: "none", still zero)
    after = rows[rows.index(first_safety) :]
    assert all(r["source"] != "navigation" for r in after), after
    assert float(rows[-1]["v"]) == 0.0, rows[-1]
    fleet.estop(False)

    # driving again, then the adapter dies: the mux's 0.2 s input timeout stops the car
    t_end = time.monotonic() + 0.5
    while time.monotonic() < t_end:
        fleet.clock_and_command(0.3, 0.0)
        time.sleep(0.05)
    assert steps(log)[-1]["source"] == "navigation"
    t_kill = time.monotonic()
    graph.stop("adapter", signal.SIGKILL)
    time.sleep(0.5)
    after = [r for r in steps(log) if float(r["t"]) > t_kill]
    t_none = next(float(r["t"]) for r in after if r["source"] == "none")
    t_rest = next(float(r["t"]) for r in after if float(r["v"]) == 0.0)
    # the last navigation command + 0.2 s: under load the adapter's last command can be up to
    # 0.2 s older than the kill, so only the upper bound is firm (the 0.2 s is test_standin's)
    assert 0.0 < t_none - t_kill < 0.35, t_none - t_kill
    assert t_rest > t_none
    print(
        f"adapter killed: mux timed out after {t_none - t_kill:.3f} s, car at rest after "
        f"{t_rest - t_kill:.3f} s"
    )


COORDINATOR_STAND_IN = """
import sys, time, zenoh
from carpush_common.fleet import keys
from services import transport
cfg = transport.build_config("client", connect=[sys.argv[1]])
with zenoh.open(cfg) as s:
    token = s.liveliness().declare_token(keys.alive_coordinator(sys.argv[2]))
    print("READY", flush=True)
    while True:
        time.sleep(1.0)
"""


def drive_for(fleet: Fleet, seconds: float, speed: float = 0.4) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        fleet.clock_and_command(speed, 0.0)
        time.sleep(0.05)


@pytest.mark.slow
def test_safety_chain_through_ros_over_trials(car_graph: tuple[RosGraph, Fleet, Path]) -> None:
    """Adapter killed -> the mux's timeout stops the car; coordinator lost -> zeros on safety.
    Five trials each at 0.4 m/s; times from the SIGKILL (monotonic clock, shared by the
    processes) to the stand-in's first step without navigation / with safety, and to rest."""
    graph, fleet, log = car_graph
    trials = 5
    adapter_killed: list[tuple[float, float]] = []
    for k in range(trials):
        start_adapter(graph, fleet, f"adapter{k}")
        drive_for(fleet, 1.0)
        assert steps(log)[-1]["source"] == "navigation"
        t_kill = time.monotonic()
        graph.stop(f"adapter{k}", signal.SIGKILL)

        def stopped_by_the_mux(t_kill: float = t_kill) -> bool:
            # at rest, and the mux's navigation input timed out (a loaded machine may bring the
            # car to rest on the adapter's last zeros before the mux's timeout shows)
            rows = steps(log)
            none = any(r["source"] == "none" and float(r["t"]) > t_kill for r in rows)
            return none and float(rows[-1]["v"]) == 0.0

        wait_until(stopped_by_the_mux, 5.0, "the mux to stop the car")
        after = [r for r in steps(log) if float(r["t"]) > t_kill]
        t_none = next(float(r["t"]) for r in after if r["source"] == "none")
        t_rest = next(float(r["t"]) for r in after if float(r["v"]) == 0.0)
        adapter_killed.append((t_none - t_kill, t_rest - t_kill))

    start_adapter(graph, fleet, "adapter")
    coordinator_lost: list[tuple[float, float]] = []
    for k in range(trials):
        name = f"coordinator{k}"
        graph.spawn(
            name, [sys.executable, "-c", COORDINATOR_STAND_IN, fleet.endpoint, FLEET], python=False
        )
        assert graph.wait_log(name, "READY")
        assert graph.wait_log("adapter", "coordinator alive", 10.0)
        fleet.estop(False)  # what a coordinator sends when its mission starts
        drive_for(fleet, 1.0)
        assert steps(log)[-1]["source"] == "navigation", steps(log)[-1]
        t_kill = time.monotonic()
        graph.stop(name, signal.SIGKILL)
        wait_until(lambda: float(steps(log)[-1]["v"]) == 0.0, 5.0)
        for _ in range(4):  # the controller would keep commanding: the latch holds
            fleet.clock_and_command(0.4, 0.0)
            time.sleep(0.05)
        after = [r for r in steps(log) if float(r["t"]) > t_kill]
        t_safety = next(float(r["t"]) for r in after if r["source"] == "safety")
        t_rest = next(float(r["t"]) for r in after if float(r["v"]) == 0.0)
        assert after[-1]["source"] == "safety" and float(after[-1]["v"]) == 0.0
        coordinator_lost.append((t_safety - t_kill, t_rest - t_kill))

    def summary(rows: list[tuple[float, float]]) -> str:
        a, b = zip(*rows, strict=True)
        return (
            f"{statistics.median(a) * 1e3:.0f} ms median, {max(a) * 1e3:.0f} ms max; at rest "
            f"{statistics.median(b) * 1e3:.0f} ms median, {max(b) * 1e3:.0f} ms max"
        )

    print(f"\nadapter SIGKILL -> mux input timed out: {summary(adapter_killed)} ({trials} trials)")
    print(f"coordinator SIGKILL -> safety zeros: {summary(coordinator_lost)} ({trials} trials)")
    assert all(0.1 < a < 0.35 for a, _ in adapter_killed), adapter_killed
    assert all(a < 0.3 for a, _ in coordinator_lost), coordinator_lost
