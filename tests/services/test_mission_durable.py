"""The durable mission record with real processes: a ``carpush coordinator`` SIGKILLed
mid-mission, a new one on the same record, and ``carpush mission status`` (offline and
``--live``) naming the first one's mission "aborted: coordinator restarted at ...". The test
plays the rest of the fleet (sealed as its members) on a real zenoh hub on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from services.mission_store import MissionStore
from tests.services.test_services_inprocess import (
    CASE1,
    FLEET,
    SECRET,
    Player,
    ZenohBus,
    standing_fleet,
)
from tests.support import carpush, open_hub, start_service, stop_process, wait_log, wait_until

pytestmark = pytest.mark.e2e
SAFETY_ENV = "lease_timeout=1.0,lease_timeout_lockstep=1.0,lost_after=1.0,lost_after_lockstep=1.5"


def test_a_killed_coordinators_mission_is_reported_aborted_by_its_successor(
    tmp_path: Path,
) -> None:
    secret = tmp_path / "secret"
    secret.write_text(SECRET.hex() + "\n")
    secret.chmod(0o600)
    db = tmp_path / "state" / "missions.sqlite"
    hub, endpoint = open_hub()
    net = ["--fleet", FLEET, "--connect", endpoint, "--fleet-secret-file", str(secret)]
    argv = ["coordinator", str(CASE1), *net, "--mission-db", str(db)]
    env = {"CARPUSH_SAFETY": SAFETY_ENV}
    with hub:
        bus = ZenohBus(hub, hub)
        fleet_round, _ = standing_fleet(bus)
        with Player(fleet_round):
            first = start_service(argv, tmp_path / "first.log", env)
            try:
                wait_log(tmp_path / "first.log", "READY", first, 120)
                request = msg.MissionRequest(mission="m-killed").encode()
                replies = wait_until(
                    lambda: bus.query("operator", keys.mission(FLEET), request, 60), 120
                )
                assert replies
                with MissionStore(db, readonly=True) as store:
                    wait_until(lambda: store.last() is not None, 30, "the mission recorded")
                    before = [t.state for t in store.history()]
                os.killpg(first.pid, signal.SIGKILL)
                first.wait(10)
            finally:
                stop_process(first)
            assert before[0] == "accepted" and before[-1] not in ("done", "failed"), before

            second = start_service(argv, tmp_path / "second.log", env)
            try:
                log = wait_log(tmp_path / "second.log", "READY", second, 120)
                assert "m-killed: aborted: coordinator restarted at" in log
                # it answers once it leads (it listens for another coordinator first)
                wait_log(tmp_path / "second.log", "leads fleet", second, 60)
                live = carpush("mission", "status", "--live", "--json", *net)
            finally:
                stop_process(second)
        bus.close()
    assert live.returncode == 0, live.stderr
    out = json.loads(live.stdout)
    assert (out["mission"], out["state"]) == ("m-killed", "failed"), out
    assert out["reason"].startswith("aborted: coordinator restarted at "), out
    offline = carpush("mission", "status", "--mission-db", str(db))
    assert offline.returncode == 0, offline.stderr
    assert offline.stdout.startswith("mission m-killed: failed (aborted: coordinator restarted")
