"""Emergency stops on the wrong key are counted drops in every member that obeys stops
(services.fleet_link.stop_message); the onboard adapter used to ignore an engage on the release
key without counting it."""

from __future__ import annotations

import logging
import time

import pytest
import zenoh

from carpush_common import keys
from carpush_common import messages as msg
from carpush_common.config import CarModel, OnboardParams
from services import transport
from services.fleet_link import Received, stop_message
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
