"""The real-car path with mutual TLS and access control, as a lab would run it (real processes):
``carpush router`` with the generated router.json5, ``carpush mushr --world`` and two
``carpush mushr --id i --backend loopback`` cars, two ``carpush car`` controllers and
``carpush coordinator --world real`` (no ``--insecure``), each with its role's configuration
from ``carpush zenoh-config`` and certificate from ``deploy/make-certs.sh``; the test's session
is the operator. A process holding car 1's controller certificate tries to drive car 0 and
gets nowhere; then a mission drives both cars through the router's access control.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from services import transport
from services.zenoh_config import write_configs
from tests.support import (
    ServiceGroup,
    forward_travel,
    real_fleet_commands,
    request_mission,
    wait_until,
)

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "case1.toml"
STRANGER = ROOT / "tests" / "zenoh_stranger.py"
FLEET = "secure-e2e"


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_secure_real_fleet_keeps_a_member_off_another_cars_keys_and_pushes(
    tmp_path: Path,
) -> None:
    scenario = load_scenario(SCENARIO)
    n = scenario.robots.count
    certs, configs = tmp_path / "certs", tmp_path / "zenoh"
    subprocess.run(
        ["bash", str(ROOT / "deploy" / "make-certs.sh"), "-o", str(certs), "--cars", str(n)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    port = transport.free_tcp_port()
    write_configs(
        configs, FLEET, n, str(certs), [f"tls/localhost:{port}"], [f"tls/127.0.0.1:{port}"]
    )

    def role(r: str) -> list[str]:
        return ["--fleet", FLEET, "--zenoh-config", str(configs / f"{r}.json5")]

    commands = real_fleet_commands(SCENARIO, role)
    fleet = ServiceGroup(tmp_path)
    try:
        fleet.start("router", ["router", "--zenoh-config", str(configs / "router.json5")])
        wait_until(lambda: "READY" in fleet.log("router"), 30)
        for name, args in commands.items():
            fleet.start(name, args)
        operator = zenoh.Config.from_file(str(configs / "operator.json5"))
        with zenoh.open(operator) as session:
            watch = transport.LivelinessWatch(session, FLEET)
            states: dict[int, list[tuple[float, msg.CarState]]] = {i: [] for i in range(n)}
            missions: list[msg.MissionStatus] = []
            lock = threading.Lock()

            def on_state(sample: zenoh.Sample) -> None:
                m = msg.CarState.decode(transport.payload_bytes(sample))
                with lock:
                    states[m.car].append((time.monotonic(), m))

            def on_mission(sample: zenoh.Sample) -> None:
                with lock:
                    missions.append(msg.MissionStatus.decode(transport.payload_bytes(sample)))

            subs = [
                session.declare_subscriber(keys.car_state_all(FLEET), on_state),
                session.declare_subscriber(keys.mission_status(FLEET), on_mission),
            ]
            try:
                need = [
                    "sim",
                    "coordinator",
                    *transport.car_services(n),
                    *transport.driver_services(n),
                ]
                missing = watch.wait_for(need, 120.0)
                assert not missing, missing
                wait_until(lambda: all(states[i] for i in range(n)), 30)

                # car 1's controller certificate, in another process, tries to drive car 0
                t0 = time.monotonic()
                attack = subprocess.run(
                    [sys.executable, str(STRANGER), FLEET, "2.0", "--config", str(configs / "car1-controller.json5")],
                    capture_output=True, text=True, timeout=60, cwd=ROOT, env=fleet.env,
                )  # fmt: skip
                t1 = time.monotonic()
                assert attack.returncode == 0, attack.stderr
                result = json.loads(attack.stdout.strip().splitlines()[-1])
                assert result["sent"] > 100 and result["replies"] == 0, result
                with lock:
                    during = [m for t, m in states[0] if t0 <= t <= t1 + 0.3]
                assert len(during) > 10  # car 0 kept reporting through the attack
                assert all(m.speed == 0.0 for m in during), [m.speed for m in during]
                assert math.dist(during[0].pose[:2], during[-1].pose[:2]) < 1e-3

                # the operator may ask for a mission; the fleet drives through the access control
                request_mission(session, FLEET, "secure")
                wait_until(lambda: any(m.finished for m in missions), 90.0)
                with lock:
                    snap = {i: [m for _, m in v] for i, v in states.items()}
                for i in range(n):
                    first, last = snap[i][0], snap[i][-1]
                    # its own controller drove it
                    assert forward_travel(first, last) > 0.2, (i, first, last)
            finally:
                for s in subs:
                    s.undeclare()
                watch.close()
        assert all(code is None for code in fleet.running().values()), fleet.running()
        coord_log = fleet.log("coordinator")
        assert "carpush coordinator --world real: mutual TLS on" in coord_log
        assert "INSECURE" not in coord_log
    finally:
        fleet.stop()
