"""A whole "real" fleet on one machine, unchanged services around the onboard adapters:
router, ``carpush mushr --world`` (clock, a fixed object pose standing in for motion capture),
two ``carpush mushr --id i --backend loopback`` cars, two ``carpush car`` controllers and the
coordinator, all zenoh clients of the router. A mission is accepted and the controllers drive
the loopback cars into the push (the car processes cannot tell these cars from the simulator's);
the stand-in object cannot move, so the coordinator's deviation monitor raises the emergency stop
and the adapters hold the cars at zero. This checks the plumbing and the stop chain, not pushing.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import zenoh

from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from services import transport
from tests.support import (
    ServiceGroup,
    forward_travel,
    real_fleet_commands,
    request_mission,
    wait_until,
)

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "case1.toml"
FLEET = "real-e2e"


@pytest.mark.slow
def test_real_fleet_with_loopback_cars_pushes_and_stops_on_the_coordinators_estop(
    tmp_path: Path,
) -> None:
    n = load_scenario(SCENARIO).robots.count
    port = transport.free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    commands = real_fleet_commands(
        SCENARIO, lambda role: ["--insecure"] if role == "coordinator" else []
    )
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
        fleet = ServiceGroup(
            tmp_path, extra=["--fleet", FLEET, "--mode", "client", "--connect", ep]
        )
        try:
            for name, args in commands.items():
                fleet.start(name, args)
            need = ["sim", "coordinator", *transport.car_services(n)]
            missing = watch.wait_for(need, 120.0)
            assert not missing, missing
            assert all(keys.alive_driver(FLEET, i) in drivers for i in range(n))
            request_mission(router, FLEET, "bench")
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
                assert forward_travel(first, last) > 0.2, (i, first, last)  # pushed ahead
                assert last.speed == 0.0 and last.steer == 0.0, last  # stopped by the e-stop
            assert all(code is None for code in fleet.running().values()), fleet.running()
            print(f"e-stop {t_stop - t_accept:.1f} s after the mission was accepted")
        finally:
            codes = fleet.stop()
            for s in subs:
                s.undeclare()
            tok.undeclare()
            watch.close()
        assert all(code == 0 for code in codes.values()), codes
