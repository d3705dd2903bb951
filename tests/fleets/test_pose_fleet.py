"""Stale poses with real processes (issue 19 item 4): a frozen pose stream, the processes all
alive, holds every car within 0.3 s of the pose going stale, with the mission status naming the
pose, and the mission goes on when the poses return.

- the real-car path: router, ``carpush mushr --world`` and loopback cars (their pose feed frozen
  by SIGUSR1, ``--loopback-pose-pause``), controllers and coordinator, all real processes;
- the simulated fleet (``carpush run``): a pause of the object's motion capture mid-push, from
  which the mission finishes; and one that never ends, which fails it after the limit.

The figures (time to rest, distance driven after the freeze) are printed; the bounds asserted
are the issue's (at rest within 0.5 s, under 0.1 m driven).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import threading
import time
from pathlib import Path

import pytest
import zenoh

from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.messages import decode_any
from services import transport
from services.recording import read_recording
from tests.support import (
    ServiceGroup,
    carpush,
    real_fleet_commands,
    request_mission,
    wait_until,
)

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "case1.toml"
AT_REST = 0.02  # m/s


class Watch:
    """Every car state (with its arrival time, monotonic s) and mission status of a fleet."""

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self.lock = threading.Lock()
        self.states: list[tuple[float, msg.CarState]] = []
        self.missions: list[msg.MissionStatus] = []

        def on_state(sample: zenoh.Sample) -> None:
            m = msg.CarState.decode(transport.payload_bytes(sample))
            with self.lock:
                self.states.append((time.monotonic(), m))

        def on_mission(sample: zenoh.Sample) -> None:
            m = msg.MissionStatus.decode(transport.payload_bytes(sample))
            with self.lock:
                self.missions.append(m)

        self.subs = [
            session.declare_subscriber(keys.car_state_all(fleet), on_state),
            session.declare_subscriber(keys.mission_status(fleet), on_mission),
        ]

    def car(self, i: int, since: float = -math.inf) -> list[tuple[float, msg.CarState]]:
        with self.lock:
            return [(at, s) for at, s in self.states if s.car == i and at >= since]

    def reasons(self) -> set[str]:
        with self.lock:
            return {m.reason for m in self.missions}

    def pushing(self) -> bool:
        with self.lock:
            return any(m.state == "pushing" for m in self.missions)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def rest_and_travel(
    states: list[tuple[float, msg.CarState]], t0: float, t1: float
) -> tuple[float, float]:
    """From ``t0``: seconds until the car was at rest for good (until ``t1``) and how far (m)
    it went meanwhile, from its states as they arrived."""
    window = [(at, s) for at, s in states if t0 <= at <= t1]
    assert window, "no state in the window"
    moving = [at for at, s in window if abs(s.speed) > AT_REST]
    rest = (moving[-1] - t0) if moving else 0.0
    before = [s for at, s in states if at <= t0]
    first = before[-1] if before else window[0][1]
    return rest, math.dist(first.pose[:2], window[-1][1].pose[:2])


def odometry_rest_and_travel(
    states: list[tuple[float, msg.CarState]], t0: float, t1: float
) -> tuple[float, float]:
    """The same for a car whose pose is frozen: from its own odometry (the measured speed its
    adapter goes on reporting), integrated over the states' arrival times from ``t0``."""
    window = [(at, s) for at, s in states if t0 <= at <= t1]
    assert window, "no state in the window"
    moving = [at for at, s in window if abs(s.speed) > AT_REST]
    rest = (moving[-1] - t0) if moving else 0.0
    seq = [(at, s) for at, s in states if at < t0][-1:] + window
    travel = sum(abs(s.speed) * (b - max(a, t0)) for (a, s), (b, _) in itertools.pairwise(seq))
    return rest, travel


def _real_fleet(tmp_path: Path, fleet: str, pause: dict[str, float]):
    commands = real_fleet_commands(
        SCENARIO, lambda role: ["--insecure"] if role == "coordinator" else []
    )
    for name, seconds in pause.items():
        commands[name] += ["--loopback-pose-pause", str(seconds)]
    # wider member margins than the defaults: a loaded 2-core machine must not end the mission
    # by a starved process before the pose hold is seen (the hold does not depend on them)
    group = ServiceGroup(
        tmp_path,
        env={"CARPUSH_SAFETY": "lease_timeout=0.5,lost_after=0.5"},
        extra=["--fleet", fleet, "--mode", "client"],
    )
    return commands, group


@pytest.mark.parametrize("frozen", ["object", "car 1"])
def test_real_fleet_holds_for_a_frozen_pose_stream_naming_it(tmp_path: Path, frozen: str) -> None:
    fleet = f"pose-{frozen.replace(' ', '')}"
    n = load_scenario(SCENARIO).robots.count
    target, pause = ("world", 2.0) if frozen == "object" else ("mushr1", 3.0)
    ep = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    commands, group = _real_fleet(tmp_path, fleet, {target: pause})
    group.extra += ["--connect", ep]
    with zenoh.open(transport.build_config("router", listen=[ep])) as router:
        live = transport.LivelinessWatch(router, fleet)
        watch = Watch(router, fleet)
        try:
            for name, argv in commands.items():
                group.start(name, argv)
            missing = live.wait_for(["sim", "coordinator", *transport.car_services(n)], 120.0)
            assert not missing, missing
            request_mission(router, fleet, "frozen")
            wait_until(watch.pushing, 60.0, "the push to start")
            wait_until(
                lambda: any(abs(s.speed) > 0.15 for _, s in watch.car(0)[-3:]),
                20.0,
                "car 0 to push",
            )
            t0 = time.monotonic()
            os.kill(group.procs[target].pid, signal.SIGUSR1)
            wait_until(
                lambda: f"holding: {frozen} pose stale" in watch.reasons(),
                5.0,
                lambda: f"the hold; statuses: {watch.reasons()}",
            )
            wait_until(lambda: time.monotonic() > t0 + pause - 0.1, pause + 1.0, "the pause")
            t1 = time.monotonic()
            with watch.lock:
                assert not any(m.finished for m in watch.missions), watch.missions[-1]
            figures = []
            for i in range(n):
                if frozen == f"car {i}":
                    # its states show the frozen pose: how far it went is its odometry's
                    rest, moved = odometry_rest_and_travel(watch.car(i), t0, t1)
                    figures.append(f"car {i}: at rest after {rest:.2f} s, {moved:.3f} m (odometry)")
                    assert "drive: pose_stale" in group.log(target)
                else:
                    rest, moved = rest_and_travel(watch.car(i), t0, t1)
                    figures.append(f"car {i}: at rest after {rest:.2f} s, {moved:.3f} m")
                assert rest < 0.5 and moved < 0.1, figures
            print(f"{frozen} pose frozen for {pause} s: " + "; ".join(figures))
            # the poses are back: the cars drive again (into the stand-in object, which cannot
            # move, until the coordinator's deviation monitor stops them), and nobody was lost
            wait_until(
                lambda: any(abs(s.speed) > 0.1 for _, s in watch.car(0, t1)), 10.0, "the resume"
            )
            wait_until(lambda: any(m.finished for m in watch.missions), 60.0, "the end")
            final = [m for m in watch.missions if m.finished][-1]
            assert "lost" not in final.reason and "pose_" not in final.reason, final.reason
            assert f"holding: {frozen} pose stale" in group.log("coordinator")
        finally:
            codes = group.stop()
            watch.close()
            live.close()
    assert all(code == 0 for code in codes.values()), codes


def _scenario_with(tmp_path: Path, sensing: str) -> Path:
    path = tmp_path / "case1.toml"
    path.write_text(SCENARIO.read_text() + "\n[sensing]\n" + sensing)
    return path


def _truth(out: Path) -> dict[int, list[msg.CarState]]:
    """Each car's exact states of the recording's last trial."""
    _, messages = read_recording(out / "run.mcap")
    cars: dict[int, list[msg.CarState]] = {}
    for m in messages:
        if m.encoding == "msgpack" and "/sim/truth/car/" in m.topic:
            s = decode_any(m.data)
            assert isinstance(s, msg.CarState)
            mine = cars.setdefault(s.car, [])
            if mine and s.t < mine[-1].t:
                mine.clear()  # a reset: the trial's states start here
            mine.append(s)
    return cars


def _sim_rest(states: list[msg.CarState], t0: float, t1: float) -> tuple[float, float]:
    """Sim seconds from ``t0`` until the car is at rest for good (until ``t1``), and m driven."""
    window = [s for s in states if t0 <= s.t <= t1]
    moving = [s.t for s in window if abs(s.speed) > AT_REST]
    first = [s for s in states if s.t <= t0][-1]
    return (moving[-1] - t0) if moving else 0.0, math.dist(first.pose[:2], window[-1].pose[:2])


@pytest.mark.parametrize("target", ["object", "car"])
def test_simulated_pose_pause_mid_push_holds_and_the_mission_finishes(
    tmp_path: Path, target: str
) -> None:
    path = _scenario_with(
        tmp_path,
        f'preset = "mocap"\npause_count = 1\npause_target = "{target}"\n'
        "pause_min = 3.0\npause_max = 3.0\nevents_from = 8.0\nevents_until = 8.0\n",
    )
    out = tmp_path / "out"
    proc = carpush("run", str(path), "--out", str(out), "--feedback", timeout=400)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (trial,) = json.loads((out / "result.json").read_text())["trials"]
    assert trial["success"] is True, trial
    log = (out / "logs" / "job0" / "coordinator.log").read_text()
    assert f"holding: {target} " in log and "poses fresh again" in log, log[-3000:]
    figures = []
    for i, states in sorted(_truth(out).items()):
        rest, moved = _sim_rest(states, 8.0, 11.0)
        figures.append(f"car {i}: at rest after {rest:.2f} s, {moved:.3f} m")
        assert rest < 0.5 and moved < 0.1, figures
    print(f"{target} pose paused 8-11 s (sim truth): " + "; ".join(figures))


def test_simulated_pose_frozen_for_good_fails_the_mission_after_the_limit(tmp_path: Path) -> None:
    path = _scenario_with(
        tmp_path,
        'preset = "mocap"\npause_count = 1\npause_target = "car"\n'
        "pause_min = 100.0\npause_max = 100.0\nevents_from = 8.0\nevents_until = 8.0\n",
    )
    out = tmp_path / "out"
    carpush("run", str(path), "--out", str(out), timeout=400)
    (trial,) = json.loads((out / "result.json").read_text())["trials"]
    assert trial["success"] is False
    log = (out / "logs" / "job0" / "coordinator.log").read_text()
    assert "pose_stale: car " in log and "pose stale for 10.0 s" in log, log[-3000:]
    for states in _truth(out).values():
        rest, moved = _sim_rest(states, 8.0, 18.0)
        assert rest < 0.5 and moved < 0.1, (rest, moved)


@pytest.mark.parametrize(
    ("faults", "reason"),
    [
        ("swap_rate = 5.0\nswap_duration = 2.0\n", "pose_swap: car 0 and car 1 swapped"),
        ("jump_rate = 3.0\njump_size = 0.4\njump_duration = 1.0\n", "pose_jump: "),
    ],
)
def test_simulated_swapped_or_jumping_poses_stop_the_fleet_naming_the_car(
    tmp_path: Path, faults: str, reason: str
) -> None:
    path = _scenario_with(
        tmp_path, f'preset = "mocap"\nevents_from = 6.0\nevents_until = 6.5\n{faults}'
    )
    out = tmp_path / "out"
    carpush("run", str(path), "--out", str(out), timeout=400)
    (trial,) = json.loads((out / "result.json").read_text())["trials"]
    assert trial["success"] is False and trial["reason"].startswith(reason), trial["reason"]
    print(trial["reason"])
    for states in _truth(out).values():
        rest, moved = _sim_rest(states, 6.0, 10.0)
        assert rest < 1.0 and moved < 0.3, (rest, moved)
