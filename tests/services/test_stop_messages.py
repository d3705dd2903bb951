"""Emergency stops on the wrong key are counted drops in every member that obeys stops
(services.fleet_link.stop_message); the onboard adapter used to ignore an engage on the release
key without counting it. Mission heartbeats reach every lease through one helper
(services.fleet_link.hear_heartbeat), which logs a mission's start and end."""

from __future__ import annotations

import logging
import time

import pytest
import zenoh

from carpush_common.config import CarModel
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.safety import DriveGate, LapseNotice
from carpush_common.onboard.driver import OnboardParams
from services import transport
from services.fleet_link import Received, hear_heartbeat, stop_message
from services.mushr_adapter import MushrAdapter
from services.mushr_loopback import LoopbackCar

FLEET = "stops-test"
LOG = logging.getLogger("test_stop_messages")
ENGAGE = msg.EmergencyStop(source="operator", reason="test", t=0.0).encode()
RELEASE = msg.EmergencyStop(source="coordinator", reason="", t=0.0, engaged=False, lease=3)


def _rx(key: str, payload: bytes) -> Received:
    return Received(key=key, payload=payload, role=None, at=time.monotonic())


@pytest.mark.parametrize(
    ("key", "payload", "engage", "kept"),
    [
        (keys.estop(FLEET), ENGAGE, True, True),
        (keys.estop_release(FLEET), RELEASE.encode(), False, True),
        (keys.estop(FLEET), RELEASE.encode(), True, False),  # a release on the engage key
        (keys.estop_release(FLEET), ENGAGE, False, False),  # an engage on the release key
        (keys.estop(FLEET), b"\xc1", True, False),  # malformed
    ],
)
def test_stop_message_keeps_the_right_kind_and_counts_the_rest(
    key: str, payload: bytes, engage: bool, kept: bool
) -> None:
    drops = transport.DropCounter(LOG)
    m = stop_message(drops, _rx(key, payload), engage)
    assert (m is not None) == kept
    assert drops.total == (0 if kept else 1)
    if m is not None:
        assert m.engaged == engage


def test_heartbeats_reach_the_lease_and_a_start_and_an_end_are_logged(
    caplog: pytest.LogCaptureFixture,
) -> None:
    drops, gate, notice = transport.DropCounter(LOG), DriveGate(), LapseNotice()
    key = keys.mission_heartbeat(FLEET)

    def hear(payload: bytes, at: float) -> str | None:
        rx = Received(key=key, payload=payload, role=None, at=at)
        heard = hear_heartbeat(drops, rx, gate.heartbeat, notice)
        if heard is None:
            return None
        heard.log_change(LOG, gate.lease.longest_gap)
        return heard.verdict

    def beat(live: bool, seq: int) -> bytes:
        return msg.MissionHeartbeat(mission="m1", lease=4, seq=seq, live=live).encode()

    with caplog.at_level(logging.INFO, logger=LOG.name):
        assert hear(beat(True, 0), 10.0) == "started"
        assert hear(beat(True, 1), 10.05) == "renewed"
        assert hear(b"\xc1", 10.1) is None and drops.total == 1
        assert hear(beat(True, 2), 10.2) == "renewed"
        assert gate.lease.longest_gap == pytest.approx(0.15)
        assert hear(beat(False, 3), 10.25) == "ended"
    logged = [r.getMessage() for r in caplog.records if r.getMessage().startswith("mission m1")]
    assert logged[0] == "mission m1 (lease 4) started; longest heartbeat gap 0.000 s"
    assert logged[-1].startswith("mission m1 (lease 4) ended")
    assert len(logged) == 2  # renewals are not logged


def test_the_adapter_counts_an_engage_on_the_release_key() -> None:
    with zenoh.open(transport.build_config(listen=["tcp/127.0.0.1:0"])) as session:
        car_model = CarModel()
        adapter = MushrAdapter(
            session, FLEET, 0, car_model, OnboardParams(), LoopbackCar(car_model), LOG
        )
        try:
            adapter._on_release(_rx(keys.estop_release(FLEET), ENGAGE))
            assert adapter.drops.total == 1 and not adapter.driver.estopped
            adapter._on_estop(_rx(keys.estop(FLEET), ENGAGE))
            assert adapter.driver.estopped and adapter.drops.total == 1
        finally:
            adapter.close()
