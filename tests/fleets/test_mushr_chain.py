"""Two cars through MuSHR's own ROS 1 car software (e2e; deploy/ros1-mushr.sh builds it).

Per car, in its namespace ``/carI`` (tests/mushr/car.launch): MuSHR's mux launch (the
ackermann_cmd_mux nodelet with mux.yaml and its 6 Hz default zeros), ``ackermann_to_vesc``,
``throttle_interpolator``, mushr_sim's fake VESC driver, ``vesc_to_odom``, ``racecar_state`` (the
car's pose, ``/carI/car_pose``) and ``joy_teleop`` with MuSHR's joy_teleop.yaml, fed a simulated
joystick that holds RB (the deadman) unless a test lets go; per car ``carpush mushr --backend
ros1`` and ``carpush car``; the world bridge on the stand-in box (MuSHR has no box; it follows
the cars' real poses) and ``carpush coordinator --world real``. Car 1's adapter and controller
reach the router through a TCP relay, so that a test can cut that car's link.

- case 1 finishes ``done`` with the box within 5 cm of its goal; the adapter's topics, types and
  peers are those of the running graph (the master's view, not our documentation);
- faults mid-push (adapter SIGKILL, coordinator SIGKILL, ``carpush estop``, car 1's link cut):
  every car comes to rest; the time and distance after the fault are printed (docs/real-cars.md);
- the deadman: RB released on car 1 mid-push -> joy_teleop's zeros hold car 1, the coordinator
  fails the mission with ``car_not_following: car/1`` and the whole team stops.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import pytest
import zenoh
from ros1_graph import ROOT, ROS1_PYTHON, RosGraph, mushr_env, mushr_missing, ros_graph

from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.mission.plan_legs import initial_car_poses
from carpush_common.planning.pipeline import make_plan
from services import transport
from tests.support import carpush, request_mission, wait_until

pytestmark = pytest.mark.e2e

SCENARIO = ROOT / "scenarios" / "case1.toml"
FLEET = "mushr-chain"
LAUNCH = ROOT / "tests" / "mushr" / "car.launch"
PROBE = ROOT / "tests" / "mushr" / "probe.py"
RB = 5  # joy_teleop.yaml: autonomous_control's deadman button
REST_SPEED = 1e-3  # m/s: at rest on the car's odometry


class Relay:
    """A TCP relay on 127.0.0.1 to ``target``; :meth:`cut` drops every connection through it
    and refuses new ones (a car's radio link gone)."""

    def __init__(self, target: int) -> None:
        self.target = target
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self._socks: list[socket.socket] = []
        self._lock = threading.Lock()
        self.cut_at: float | None = None
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                a, _ = self.server.accept()
            except OSError:
                return
            try:
                b = socket.create_connection(("127.0.0.1", self.target))
            except OSError:
                a.close()
                continue
            with self._lock:
                if self.cut_at is not None:
                    a.close()
                    b.close()
                    return
                self._socks += [a, b]
            for src, dst in ((a, b), (b, a)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        with contextlib.suppress(OSError):
            while data := src.recv(65536):
                dst.sendall(data)
        with contextlib.suppress(OSError):
            dst.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        with self._lock:
            self.cut_at = time.monotonic()
            self.server.close()
            for s in self._socks:
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()


@dataclass
class Chain:
    graph: RosGraph
    router: zenoh.Session
    tmp: Path
    endpoint: str
    relay: Relay
    starts: list[tuple[float, ...]]  # rear axles (m, m, rad)
    names: list[str]
    missions: list[msg.MissionStatus] = field(default_factory=list)
    objects: list[msg.ObjectState] = field(default_factory=list)
    commands: list[msg.CarCommand] = field(default_factory=list)
    estops: list[tuple[float, msg.EmergencyStop]] = field(default_factory=list)  # (arrival, stop)
    gen: int = 0
    count: int = 0

    def zflags(self, car: int | None = None) -> list[str]:
        ep = f"tcp/127.0.0.1:{self.relay.port}" if car == 1 else self.endpoint
        return ["--fleet", FLEET, "--mode", "client", "--connect", ep]

    def control(self, buttons: dict[str, list[int]]) -> None:
        c = {"gen": self.gen, "starts": self.starts, "buttons": buttons}
        path = self.tmp / "control.json"
        (self.tmp / "control.tmp").write_text(json.dumps(c))
        (self.tmp / "control.tmp").replace(path)

    def rows(self, kind: str, car: str | None = None, after: float = -math.inf) -> list[dict]:
        out = []
        for line in (self.tmp / "probe.jsonl").read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                r = json.loads(line)
                if r["kind"] == kind and r["t"] > after and (car is None or r["car"] == car):
                    out.append(r)
        return out

    def spawn_adapter(self, i: int) -> None:
        self.graph.spawn(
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
                self.names[i],
                # racecar_state's car_pose is the point it integrates as the rear axle
                "--rear-axle-offset",
                "0",
                *self.zflags(i),
            ],
        )

    def spawn_coordinator(self) -> None:
        self.graph.spawn(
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
                *self.zflags(),
            ],
            python=False,
        )

    def spawn_object(self) -> None:
        o = load_scenario(SCENARIO).object
        self.graph.spawn(
            "object",
            [
                "-m",
                "services.mushr_standin",
                "object",
                "--size",
                f"{o.size[0]},{o.size[1]}",
                "--start=" + ",".join(map(str, o.start)),
                "--cars",
                ",".join(self.names),
                "--rear-axle-offset",
                "0",
                "--scenario",
                str(SCENARIO),
            ],
        )

    def fresh_start(self) -> None:
        """Cars back at case 1's start poses (racecar_state's initialpose), the box at its start,
        RB held on every joystick, and every member of the fleet alive."""
        self.gen += 1
        self.control({n: [RB] for n in self.names})
        wait_until(lambda: self.rows("placed") and self.rows("placed")[-1]["gen"] == self.gen, 30)
        if "object" in self.graph.procs:
            self.graph.stop("object")
        self.objects.clear()
        self.spawn_object()
        start = load_scenario(SCENARIO).object.start
        wait_until(
            lambda: self.objects and math.dist(self.objects[-1].pose[:2], start[:2]) < 1e-3, 30
        )
        watch = transport.LivelinessWatch(self.router, FLEET)
        try:
            need = ["sim", "coordinator", *transport.car_services(len(self.names))]
            missing = watch.wait_for(need, 120.0)
        finally:
            watch.close()
        assert not missing, (missing, {k: self.graph.log(k)[-1500:] for k in self.graph.procs})

    def start_mission(self) -> float:
        self.count += 1
        self.missions.clear()
        request_mission(self.router, FLEET, self.current(), timeout=120.0)
        return time.monotonic()

    def current(self) -> str:
        return f"chain{self.count}"

    def statuses(self) -> list[msg.MissionStatus]:
        """The current mission's statuses (a finished one's status is re-published: not ours)."""
        return [m for m in self.missions if m.mission == self.current()]

    def finished(self) -> msg.MissionStatus | None:
        return next((m for m in self.statuses() if m.finished), None)

    def logs(self) -> str:
        return "\n".join(f"--- {k}\n{self.graph.log(k)[-1500:]}" for k in self.graph.procs)

    def wait_pushing(self, after: float = 1.0) -> msg.MissionStatus | None:
        """Until the mission has pushed for ``after`` s and both cars drive at push speed; None
        then, or the mission's final status when it ended before."""

        ended = self.finished
        wait_until(
            lambda: any(m.state == "pushing" for m in self.statuses()) or ended(),
            120.0,
            lambda: self.statuses()[-1:],
        )
        t = time.monotonic() + after

        def moving() -> bool:
            last = [self.rows("odom", name, after=time.monotonic() - 0.2) for name in self.names]
            return ended() is not None or (
                time.monotonic() > t and all(r and r[-1]["v"] > 0.2 for r in last)
            )

        wait_until(moving, 30.0, "both cars pushing at speed")
        return ended()

    def push(self) -> None:
        """A fresh case 1 mission, until both cars push at speed. On this shared 2-core machine
        a process can be starved past the fleet's 0.25 s member and lease timeouts (it then fails
        the mission, correctly): a mission that ended before the push is tried once more."""
        reasons = []
        for attempt in (1, 2):
            self.fresh_start()
            self.start_mission()
            final = self.wait_pushing()
            if final is None:
                return
            reasons.append(final.reason)
            print(f"mission {final.mission} ended before the push ({final.reason}): try {attempt}")
        raise AssertionError(f"no mission reached the push: {reasons}")

    def at_rest(self, since: float, quiet: float = 0.5) -> bool:
        """Whether every car's odometry has read zero for the last ``quiet`` s after ``since``."""
        now = time.monotonic()
        for name in self.names:
            odom = self.rows("odom", name, after=since)
            moving = [r for r in odom if abs(r["v"]) >= REST_SPEED]
            if not odom or now - (moving[-1]["t"] if moving else since) < quiet:
                return False
        return True

    def after_fault(self, t_fault: float) -> dict[str, tuple[float, float]]:
        """Per car, once every car has been at rest for 0.5 s: (time from ``t_fault`` to rest
        on its odometry, s; distance its car_pose moved after ``t_fault``, m)."""
        wait_until(lambda: self.at_rest(t_fault), 10.0, "every car at rest after the fault")
        out = {}
        for name in self.names:
            odom = self.rows("odom", name, after=t_fault - 5.0)
            before = [r for r in odom if r["t"] <= t_fault]
            after = [r for r in odom if r["t"] > t_fault]
            assert before and after, name
            assert abs(before[-1]["v"]) > 0.1, (name, before[-1])  # it was moving
            moving = [r for r in after if abs(r["v"]) >= REST_SPEED]
            rest = next(r for r in after if not moving or r["t"] > moving[-1]["t"])
            assert abs(after[-1]["v"]) < REST_SPEED, (name, after[-1])
            poses = self.rows("pose", name, after=t_fault - 5.0)
            p0 = [r for r in poses if r["t"] <= t_fault][-1]["pose"]
            p1 = poses[-1]["pose"]
            out[name] = (rest["t"] - t_fault, math.dist(p0[:2], p1[:2]))
        return out


@pytest.fixture(scope="module")
def chain(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Chain]:
    missing = mushr_missing()
    if missing:
        pytest.skip(missing)
    tmp = tmp_path_factory.mktemp("mushr-chain")
    scenario = load_scenario(SCENARIO)
    n = scenario.robots.count
    assert n == 2
    starts = [
        tuple(map(float, p)) for p in initial_car_poses(make_plan(scenario), scenario.robots.car)
    ]
    port = transport.free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    with (
        ros_graph(tmp) as graph,
        zenoh.open(transport.build_config("router", listen=[ep])) as router,
    ):
        c = Chain(graph, router, tmp, ep, Relay(port), starts, [f"car{i}" for i in range(n)])
        lock = threading.Lock()

        def collect(kind: type[msg.Message], into: list[Any]) -> Any:
            def cb(sample: zenoh.Sample) -> None:
                with lock:
                    into.append(kind.decode(transport.payload_bytes(sample)))

            return cb

        def on_estop(sample: zenoh.Sample) -> None:
            with lock:
                c.estops.append(
                    (time.monotonic(), msg.EmergencyStop.decode(transport.payload_bytes(sample)))
                )

        subs = [
            router.declare_subscriber(keys.estop(FLEET), on_estop),
            router.declare_subscriber(
                keys.mission_status(FLEET), collect(msg.MissionStatus, c.missions)
            ),
            router.declare_subscriber(
                keys.object_state(FLEET), collect(msg.ObjectState, c.objects)
            ),
            router.declare_subscriber(keys.car_cmd_all(FLEET), collect(msg.CarCommand, c.commands)),
        ]
        try:
            menv = mushr_env(graph.env)
            for name in c.names:
                graph.spawn(
                    f"launch-{name}",
                    ["roslaunch", str(LAUNCH), f"car_name:={name}", "joy:=true"],
                    python=False,
                    env=menv,
                )
                # one launch at a time: each checks the master's run_id that the first one set
                graph.wait_log(f"launch-{name}", "joy_teleop", 60.0)
            c.control({name: [RB] for name in c.names})
            graph.spawn(
                "probe",
                [
                    str(PROBE),
                    "--cars",
                    ",".join(c.names),
                    "--control",
                    str(tmp / "control.json"),
                    "--log",
                    str(tmp / "probe.jsonl"),
                ],
            )
            graph.wait_log("probe", "READY", 60.0)
            wait_until(
                lambda: (tmp / "probe.jsonl").exists() and c.rows("placed"),
                60.0,
                lambda: {k: graph.log(k)[-1500:] for k in graph.procs},
            )
            graph.spawn(
                "world",
                ["-m", "services.mushr_adapter", "--world", "--backend", "ros1", *c.zflags()],
            )
            for i in range(n):
                c.spawn_adapter(i)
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
                        *c.zflags(i),
                    ],
                    python=False,
                )
            c.spawn_coordinator()
            yield c
        finally:
            for s in subs:
                s.undeclare()


def test_case1_through_mushrs_chain_finishes_within_5_cm_on_the_graphs_real_topics(
    chain: Chain,
) -> None:
    chain.fresh_start()
    graph = chain.graph
    t0 = chain.start_mission()
    wait_until(chain.finished, 240.0, lambda: chain.statuses()[-1:])
    final = chain.finished()
    assert final is not None
    assert final.state == "done", (final.state, final.reason)
    goal = load_scenario(SCENARIO).object.goal
    err = math.dist(chain.objects[-1].pose[:2], goal[:2])
    assert err < 0.05, chain.objects[-1]
    print(
        f"case 1 through MuSHR's chain: done {time.monotonic() - t0:.1f} s after acceptance, "
        f"box {err * 100:.1f} cm from its goal"
    )

    # how close the following cars came to car_not_following (its 0.2 s window)
    log = graph.wait_log("coordinator", "longest command disagreements")
    print(next(x for x in log.splitlines() if "longest command disagreements" in x))

    # the adapter against what the running MuSHR nodes publish and subscribe (the master)
    pubs, subs = graph.state()
    types = graph.topic_types()
    for i, name in enumerate(chain.names):
        me = f"/carpush_mushr_{i}"
        mux = f"/{name}/mux/nodelet_manager"  # the mux nodelet runs in its manager
        for inp in ("navigation", "safety"):
            topic = f"/{name}/mux/ackermann_cmd_mux/input/{inp}"
            assert me in pubs[topic] and mux in subs[topic], (topic, pubs[topic], subs[topic])
            assert types[topic] == "ackermann_msgs/AckermannDriveStamped"
        assert pubs[f"/{name}/mux/ackermann_cmd_mux/input/teleop"] == [f"/{name}/teleop/joy_teleop"]
        assert (
            f"/{name}/mux/zero_ackermann_cmd"
            in pubs[f"/{name}/mux/ackermann_cmd_mux/input/default"]
        )
        out = f"/{name}/mux/ackermann_cmd_mux/output"
        assert f"/{name}/vesc/ackermann_to_vesc" in subs[out], subs[out]
        pose, odom = f"/{name}/car_pose", f"/{name}/vesc/odom"
        assert pubs[pose] == [f"/{name}/racecar_state"] and me in subs[pose]
        assert types[pose] == "geometry_msgs/PoseStamped"
        assert pubs[odom] == [f"/{name}/vesc/vesc_to_odom"] and me in subs[odom]
        assert types[odom] == "nav_msgs/Odometry"
        assert {r["frame"] for r in chain.rows("pose", name)} == {"/map"}  # racecar_state's frame
    # units: during the push, the odometry's speed (m/s) is the commanded speed (m/s); medians,
    # since the controller's start kick (0.4 m/s for a moment) is shorter than the throttle ramp
    pushing = [r["v"] for r in chain.rows("odom", "car0", after=t0) if r["v"] > 0.2]
    sent = [c.speed for c in chain.commands if c.car == 0 and c.speed > 0.2]
    assert pushing and sent
    measured, commanded = statistics.median(pushing), statistics.median(sent)
    assert abs(measured - commanded) < 0.05, (measured, commanded)


FAULTS = ["estop", "coordinator_kill", "adapter_kill", "link_cut"]


@pytest.mark.parametrize("fault", FAULTS)
def test_a_fault_mid_push_brings_every_car_to_rest(chain: Chain, fault: str) -> None:
    if fault == "link_cut" and chain.relay.cut_at is not None:
        pytest.skip("the relay was already cut")
    chain.push()
    t_fault = time.monotonic()
    if fault == "estop":
        r = carpush(
            "estop",
            "--fleet",
            FLEET,
            "--mode",
            "client",
            "--connect",
            chain.endpoint,
            "--reason",
            "test",
        )
        assert r.returncode == 0, r.stderr
        # the fault is the operator's stop reaching the router (not the CLI's start-up)
        t_fault = next(t for t, e in chain.estops if t > t_fault and e.source != "coordinator")
    elif fault == "coordinator_kill":
        chain.graph.stop("coordinator", signal.SIGKILL)
    elif fault == "adapter_kill":
        chain.graph.stop("mushr1", signal.SIGKILL)
    else:
        chain.relay.cut()
    figures = chain.after_fault(t_fault)
    line = ", ".join(
        f"{k} at rest after {t * 1e3:.0f} ms, {d * 100:.1f} cm" for k, (t, d) in figures.items()
    )
    print(f"FAULT {fault}: {line}")
    with open(chain.tmp.parent / "faults.jsonl", "a") as f:
        f.write(json.dumps({"fault": fault, **{k: list(v) for k, v in figures.items()}}) + "\n")
    for t, d in figures.values():
        assert t < 1.0 and d < 0.3, figures  # generous bounds; the figures are the measurement
    # back to a whole fleet for the next test
    if fault == "coordinator_kill":
        chain.spawn_coordinator()
    elif fault == "adapter_kill":
        chain.spawn_adapter(1)
    elif fault == "link_cut":
        chain.relay = Relay(int(chain.endpoint.rsplit(":", 1)[1]))
        for name in ("mushr1", "controller1"):
            chain.graph.stop(name)
        chain.spawn_adapter(1)
        chain.graph.spawn(
            "controller1",
            [
                sys.executable,
                "-m",
                "services.cli",
                "car",
                str(SCENARIO),
                "--id",
                "1",
                *chain.zflags(1),
            ],
            python=False,
        )


def test_the_deadman_released_on_one_car_stops_the_whole_team(chain: Chain) -> None:
    chain.push()
    t_release = time.monotonic()
    chain.control({"car0": [RB], "car1": []})
    wait_until(chain.finished, 10.0, lambda: chain.statuses()[-1:])
    final = chain.finished()
    assert final is not None
    assert final.state == "failed" and final.reason.startswith("car_not_following: car/1 "), (
        chain.logs(),
        final.state,
        final.reason,
    )
    figures = chain.after_fault(t_release)
    line = ", ".join(
        f"{k} at rest after {t * 1e3:.0f} ms, {d * 100:.1f} cm" for k, (t, d) in figures.items()
    )
    print(f"FAULT deadman (RB released on car1): {line}; {final.reason}")
    with open(chain.tmp.parent / "faults.jsonl", "a") as f:
        f.write(json.dumps({"fault": "deadman", **{k: list(v) for k, v in figures.items()}}) + "\n")
    for t, d in figures.values():
        assert t < 1.0 and d < 0.3, figures


def joystick_holds(chain: Chain, buttons: list[int]) -> bool:
    """Whether car0's simulated joystick holds ``buttons`` now (the probe's last change)."""
    return bool(chain.rows("joy", "car0")[-1]["buttons"] == buttons)


def test_the_dry_run_says_when_the_joystick_blocks_navigation(chain: Chain) -> None:
    def dry_run() -> str:
        r = subprocess.run(
            [
                str(ROS1_PYTHON),
                "-m",
                "services.mushr_adapter",
                str(SCENARIO),
                "--id",
                "0",
                "--backend",
                "ros1",
                "--car-name",
                "car0",
                "--rear-axle-offset",
                "0",
                "--check",
                "--node-name",
                "carpush_check_0",
                *chain.zflags(),
            ],
            cwd=ROOT,
            env=chain.graph.env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        return r.stdout + r.stderr

    for buttons, verdict in (([], "FAIL  joystick"), ([RB], "PASS  joystick")):
        chain.control({"car0": buttons, "car1": [RB]})
        wait_until(partial(joystick_holds, chain, buttons), 5.0)
        out = dry_run()
        line = next((x for x in out.splitlines() if "joystick" in x), out)
        assert line.startswith(verdict), out
        if not buttons:
            assert "/car0/teleop/joy_teleop sends" in line and "blocks navigation" in line, line
        print(f"dry run, car0 buttons {buttons}: {line}")
