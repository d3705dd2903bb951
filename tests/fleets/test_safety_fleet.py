"""The core safety invariants with a real process, fast: a ``carpush mushr --id 0 --backend
loopback`` adapter whose fleet this test plays (the coordinator's heartbeat, the controller's
commands and the world's clock, each sealed with the fleet's secret) and a stranger (no secret).

No car moves without a live mission; a lapse stops it within the lease and is told to the fleet;
nothing resumes until a new mission's release and lease; a stranger's commands, heartbeats and
releases count for nothing. The full fleets' faults are in test_safety_faults.py (slow).
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Members
from services import transport
from services.fleet_link import FleetLink, Received
from tests.support import open_hub, wait_until

ROOT = Path(__file__).resolve().parents[2]
LOG = transport.setup_logging("test_safety_fleet")


@dataclass
class Play:
    """What the test's fleet sends every 0.05 s: the heartbeat of ``lease`` (0: none), a
    command at ``speed``, the clock."""

    lease: int = 0
    speed: float = 0.3
    epochs: msg.Epochs = ()  # the adapter's incarnation, which the heartbeats name


@pytest.fixture
def adapter(tmp_path: Path) -> Iterator[tuple[dict[str, FleetLink], Play, list, list, Path]]:
    fleet = f"lease{os.getpid()}"
    secret = secrets.token_bytes(32)
    log_path = tmp_path / "mushr0.log"
    session, hub = open_hub()
    with session:
        members = Members(1, drivers=True)
        links = {
            r: FleetLink(session, fleet, r, secret, members, LOG)
            for r in ("coordinator", "car/0", "sim")
        }
        states: list[tuple[float, msg.CarState]] = []
        stops: list[tuple[float, msg.EmergencyStop, str | None]] = []
        play = Play()

        def on_state(rx: Received) -> None:
            states.append((rx.at, msg.CarState.decode(rx.payload)))
            play.epochs = (("driver/0", rx.nonce),)  # as the coordinator learns it

        links["sim"].subscribe(keys.car_state(fleet, 0), on_state)

        def on_stop(rx: Received) -> None:
            stops.append((rx.at, msg.EmergencyStop.decode(rx.payload), rx.role))

        links["coordinator"].subscribe(keys.estop(fleet), on_stop)
        for link in links.values():
            link.start()
        watch = transport.LivelinessWatch(session, fleet)
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "services.cli",
                    "mushr",
                    "--id",
                    "0",
                    "--backend",
                    "loopback",
                    "--fleet",
                    fleet,
                    "--connect",
                    hub,
                    "--fleet-secret-file",
                    "-",
                ],
                cwd=ROOT,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.PIPE,
                start_new_session=True,
            )
            if proc.stdin is not None:
                proc.stdin.write(secret.hex().encode() + b"\n")
                proc.stdin.close()
            stop = threading.Event()

            def loop() -> None:
                k = 0
                pub = {
                    "hb": links["coordinator"].publisher(keys.mission_heartbeat(fleet)),
                    "cmd": links["car/0"].publisher(keys.car_cmd(fleet, 0)),
                    "clock": links["sim"].publisher(keys.clock(fleet)),
                }
                while not stop.wait(0.05):
                    if play.lease:
                        hb = msg.MissionHeartbeat(
                            mission="m", lease=play.lease, seq=k, epochs=play.epochs
                        )
                        pub["hb"].put(hb.encode())
                    cmd = msg.CarCommand(car=0, tick=k, speed=play.speed, steer=0.0)
                    pub["cmd"].put(cmd.encode())
                    clock = msg.ClockTick(tick=k, t=0.05 * k, period=0.05, mode="realtime")
                    pub["clock"].put(clock.encode())
                    k += 1

            player = threading.Thread(target=loop, daemon=True)
            try:
                assert not watch.wait_for(["driver/0"], 30.0), log_path.read_text()
                player.start()
                yield links, play, states, stops, log_path
            finally:
                stop.set()
                player.join(2)
                os.killpg(proc.pid, signal.SIGINT)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                watch.close()
                for link in links.values():
                    link.close()


def speed_since(states: list[tuple[float, msg.CarState]], t0: float) -> list[float]:
    return [s.speed for t, s in list(states) if t >= t0]


def test_no_car_moves_without_a_live_mission_and_nothing_resumes_after_a_lapse(
    adapter: tuple[dict[str, FleetLink], Play, list, list, Path],
) -> None:
    links, play, states, stops, log_path = adapter
    fleet = links["sim"].fleet
    # commands but no mission: the car does not move
    t0 = wait_until(lambda: len(states) >= 5, 10, "states")
    time.sleep(0.4)
    assert speed_since(states, t0) and max(speed_since(states, t0)) == 0.0
    # a live mission's lease: it drives
    play.lease = 10
    wait_until(lambda: states[-1][1].speed > 0.25, 5, "the car at speed")
    # a stranger commands it faster, starts its own lease and releases: nothing changes
    t_spoof = time.monotonic()
    stranger = links["sim"].session  # the hub's own puts carry no seal: a stranger's
    for k in range(10):
        stranger.put(
            keys.car_cmd(fleet, 0), msg.CarCommand(car=0, tick=k, speed=0.9, steer=0.3).encode()
        )
        stranger.put(
            keys.mission_heartbeat(fleet),
            msg.MissionHeartbeat(mission="evil", lease=99, seq=k).encode(),
        )
        stranger.put(
            keys.estop_release(fleet),
            msg.EmergencyStop(
                source="coordinator", reason="", t=0.0, engaged=False, lease=99
            ).encode(),
        )
        time.sleep(0.02)
    time.sleep(0.3)
    assert max(speed_since(states, t_spoof)) < 0.35
    # the coordinator goes silent (its commands go on): the car stops within the lease
    play.lease = 0
    t_silent = time.monotonic()
    t_zero = wait_until(lambda: states[-1][1].speed == 0.0, 3, "the car to stop")
    assert t_zero - t_silent < 1.5  # 0.2 s lease + deceleration + delivery; measured in bench
    lapse = wait_until(
        lambda: any(role == "driver/0" and e.lease == 10 for _, e, role in stops),
        2,
        "the adapter's word of the lapse",
    )
    assert lapse - t_silent < 1.5
    # the same mission's heartbeats come back: nothing resumes, the adapter says so again
    n_stops = len(stops)
    play.lease = 10
    t_back = time.monotonic()
    time.sleep(0.6)
    assert max(speed_since(states, t_back)) == 0.0
    assert len(stops) > n_stops and stops[-1][1].lease == 10
    text = log_path.read_text()
    assert "mission m lease lapsed: no heartbeat for" in text
    assert "dropped sample from a stranger" in text  # the stranger's, counted
    # a new mission: the coordinator's release for its lease, then its heartbeat
    release = msg.EmergencyStop(
        source="coordinator", reason="go", t=0.0, engaged=False, lease=11, epochs=play.epochs
    )
    links["coordinator"].publisher(keys.estop_release(fleet)).put(release.encode())
    play.lease = 11
    wait_until(lambda: states[-1][1].speed > 0.25, 5, "the car at speed again")
    play.speed = 0.0
    time.sleep(0.2)


def test_carpush_estop_arguments_and_a_fleet_that_does_not_answer() -> None:
    bad = subprocess.run(
        [sys.executable, "-m", "services.cli", "estop", "--timeout", "0"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "--timeout" in bad.stderr
    session, hub = open_hub()
    with session:
        got: list[msg.EmergencyStop] = []
        sub = session.declare_subscriber(
            keys.estop("nobody"),
            lambda s: got.append(msg.EmergencyStop.decode(s.payload.to_bytes())),
        )
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "services.cli",
                "estop",
                "--fleet",
                "nobody",
                "--connect",
                hub,
                "--timeout",
                "0.5",
                "--reason",
                "drill",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        sub.undeclare()
    assert out.returncode == 1, out.stdout + out.stderr
    assert "no coordinator confirmed" in out.stderr
    assert got and all(e.engaged and e.source == "operator" and e.reason == "drill" for e in got)
