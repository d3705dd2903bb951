"""A whole "real" fleet on one machine, unchanged services around the onboard adapters:
router, ``carpush mushr --world`` (clock, a fixed object pose standing in for motion capture),
two ``carpush mushr --id i --backend loopback`` cars, two ``carpush car`` controllers and the
coordinator, all zenoh clients of the router. A mission is accepted and the controllers drive
the loopback cars into the push (the car processes cannot tell these cars from the simulator's);
the stand-in object cannot move, so the coordinator's deviation monitor raises the emergency stop
and the adapters hold the cars at zero. This checks the plumbing and the stop chain, not pushing.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from carpush_common import keys
from carpush_common import messages as msg
from carpush_common.config import load_scenario
from carpush_common.mission import initial_car_poses
from carpush_common.pipeline import make_plan
from services import transport
from tests.support import wait_until

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "case1.toml"
FLEET = "real-e2e"


@pytest.mark.slow
def test_real_fleet_with_loopback_cars_pushes_and_stops_on_the_coordinators_estop(
    tmp_path: Path,
) -> None:
    scenario = load_scenario(SCENARIO)
    n = scenario.robots.count
    starts = initial_car_poses(make_plan(scenario), scenario.robots.car)
    port = transport.free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    client = ["--fleet", FLEET, "--mode", "client", "--connect", ep]
    obj = scenario.object.start
    commands = {
        "world": [
            "mushr",
            "--world",
            "--backend",
            "loopback",
            "--object-pose=" + ",".join(map(str, obj)),
        ],
        "coordinator": [
            "coordinator",
            str(SCENARIO),
            "--world",
            "real",
            "--lead-time",
            "0.1",
            "--insecure",
        ],
    }
    for i in range(n):
        pose = ",".join(f"{v:.6f}" for v in starts[i])
        commands[f"mushr{i}"] = [
            "mushr",
            str(SCENARIO),
            "--id",
            str(i),
            "--backend",
            "loopback",
            f"--start={pose}",
        ]
        commands[f"car{i}"] = ["car", str(SCENARIO), "--id", str(i)]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    with zenoh.open(transport.build_config("router", listen=[ep])) as router:
        watch = transport.LivelinessWatch(router, FLEET)
        drivers: set[str] = set()
        tok = router.liveliness().declare_subscriber(
            keys.alive_all(FLEET),
            lambda s: drivers.add(str(s.key_expr)) if s.kind == zenoh.SampleKind.PUT else None,
            history=True,
        )
        states: dict[int, list[msg.CarState]] = {i: [] for i in range(n)}
        statuses: list[msg.CarStatus] = []
        lock = threading.Lock()

        def on_state(sample: zenoh.Sample) -> None:
            m = msg.CarState.decode(transport.payload_bytes(sample))
            with lock:
                states[m.car].append(m)

        def on_status(sample: zenoh.Sample) -> None:
            with lock:
                statuses.append(msg.CarStatus.decode(transport.payload_bytes(sample)))

        missions: list[msg.MissionStatus] = []
        stops: list[msg.EmergencyStop] = []

        def on_mission(sample: zenoh.Sample) -> None:
            with lock:
                missions.append(msg.MissionStatus.decode(transport.payload_bytes(sample)))

        def on_estop(sample: zenoh.Sample) -> None:
            with lock:
                stops.append(msg.EmergencyStop.decode(transport.payload_bytes(sample)))

        subs = [
            router.declare_subscriber(keys.mission_status(FLEET), on_mission),
            router.declare_subscriber(keys.estop(FLEET), on_estop),
            router.declare_subscriber(keys.car_state_all(FLEET), on_state),
            router.declare_subscriber(keys.car_status_all(FLEET), on_status),
        ]
        procs: dict[str, subprocess.Popen[bytes]] = {}
        files = []
        pgid: int | None = None
        try:
            for name, args in commands.items():
                f = open(tmp_path / f"{name}.log", "wb")  # noqa: SIM115
                files.append(f)
                p = subprocess.Popen(
                    [sys.executable, "-m", "services.cli", *args, *client],
                    cwd=ROOT,
                    stdout=f,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    env=env,
                    process_group=0 if pgid is None else pgid,
                )
                pgid = pgid or p.pid
                procs[name] = p
            need = ["sim", "coordinator", *transport.car_services(n)]
            missing = watch.wait_for(need, 120.0)
            assert not missing, missing
            assert all(keys.alive_driver(FLEET, i) in drivers for i in range(n))
            replies = list(
                router.get(
                    keys.mission(FLEET),
                    payload=msg.MissionRequest(mission="bench").encode(),
                    timeout=60.0,
                )
            )
            assert replies and replies[0].ok is not None
            st = msg.MissionStatus.decode(bytes(replies[0].ok.payload.to_bytes()))
            assert st.state == "accepted", st.reason
            t_accept = time.monotonic()
            # the controllers drive the cars into the push; the stand-in object cannot move, so
            # the coordinator's deviation monitor stops the fleet and the adapters latch it
            wait_until(lambda: any(m.finished for m in missions), 60.0)
            final = [m for m in missions if m.finished][-1]
            assert final.state == "failed" and "object_deviation" in final.reason, final.reason
            assert stops and stops[-1].engaged and stops[-1].source == "coordinator"
            t_stop = time.monotonic()
            time.sleep(1.0)
            with lock:
                snap = {i: list(v) for i, v in states.items()}
                tracking = [s for s in statuses if s.state == "tracking"]
            assert tracking, "no controller reported tracking"
            for i in range(n):
                first, last = snap[i][0], snap[i][-1]
                moved = (last.pose[0] - first.pose[0]) * math.cos(first.pose[2]) + (
                    last.pose[1] - first.pose[1]
                ) * math.sin(first.pose[2])
                assert moved > 0.2, (i, first, last)  # pushed forward along its heading
                assert last.speed == 0.0 and last.steer == 0.0, last  # stopped by the e-stop
            assert all(p.poll() is None for p in procs.values()), {
                k: p.poll() for k, p in procs.items()
            }
            print(f"e-stop {t_stop - t_accept:.1f} s after the mission was accepted")
        finally:
            if pgid is not None:
                os.killpg(pgid, signal.SIGINT)
            for p in procs.values():
                try:
                    p.wait(timeout=15.0)
                except subprocess.TimeoutExpired:
                    p.kill()
            for f in files:
                f.close()
            for s in subs:
                s.undeclare()
            tok.undeclare()
            watch.close()
        assert all(p.returncode == 0 for p in procs.values()), {
            k: p.returncode for k, p in procs.items()
        }
