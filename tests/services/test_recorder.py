"""MCAP recording and replay over real zenoh sessions on loopback."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from carpush_common.fleet import keys
from carpush_common.fleet.messages import CarCommand
from services import foxglove_channels, transport
from services.recorder import record_fleet
from services.recording import read_recording
from services.replay import replay, retarget
from tests.support import carpush, open_hub, open_peer, wait_routed, wait_until

ROOT = Path(__file__).resolve().parents[2]


def hub_and_peer() -> tuple[zenoh.Session, zenoh.Session]:
    hub, endpoint = open_hub()
    return hub, open_peer(endpoint)


def test_record_keeps_wire_bytes_and_replay_republishes_them(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    payloads = [CarCommand(car=i % 2, tick=i, speed=0.1 * i, steer=0.0).encode() for i in range(20)]
    payloads.insert(5, b"\xc1 not msgpack")
    hub, peer = hub_and_peer()
    try:
        with record_fleet(hub, "rec", path, {"scenario": "test"}, decoded_json=True) as rec:
            token = peer.liveliness().declare_token(keys.alive_car("rec", 0))
            pubs = {k: peer.declare_publisher(keys.car_cmd("rec", k)) for k in (0, 1)}
            # Wait for the route to exist, then publish the real sequence.
            wait_routed(hub, peer)
            for i, data in enumerate(payloads):
                pubs[0 if i % 2 == 0 else 1].put(data)
            # samples, not messages: each sample is written with its decodings
            # and the token's appearance (a liveliness sample), then its end
            wait_until(lambda: rec.counts["samples"] >= len(payloads) + 1)
            token.undeclare()
            wait_until(lambda: rec.counts["samples"] >= len(payloads) + 2)
    finally:
        peer.close()
        hub.close()

    metadata, messages = read_recording(path)
    assert metadata["carpush"]["fleet"] == "rec" and metadata["carpush"]["scenario"] == "test"
    cmd_topics = {keys.car_cmd("rec", 0), keys.car_cmd("rec", 1)}
    recorded = [m.data for m in messages if m.topic in cmd_topics and m.encoding == "msgpack"]
    assert recorded == payloads
    decoded = [
        json.loads(m.data) for m in messages if m.encoding == "json" and m.topic.endswith("#json")
    ]
    assert [d["tick"] for d in decoded if d["type"] == "CarCommand"] == list(range(20))
    tokens = [json.loads(m.data)["alive"] for m in messages if m.topic == keys.alive_car("rec", 0)]
    assert tokens == [True, False]

    # Replay onto another fleet name; a subscriber there sees the same bytes in the same order.
    received: list[bytes] = []
    hub, peer = hub_and_peer()
    try:
        sub = hub.declare_subscriber(
            keys.car_cmd_all("copy"), lambda s: received.append(transport.payload_bytes(s))
        )
        probe = peer.declare_publisher(keys.car_cmd("copy", 9))
        wait_until(lambda: (probe.put(b"probe"), bool(received))[1])
        received.clear()
        sent = replay(peer, [m for m in messages if m.topic in cmd_topics], "rec", "copy", rate=0.0)
        assert sent == len(payloads)
        replayed = lambda: [r for r in received if r != b"probe"]  # noqa: E731
        wait_until(lambda: len(replayed()) >= len(payloads))
        assert replayed() == payloads
        sub.undeclare()
    finally:
        peer.close()
        hub.close()


def test_retarget_moves_only_the_fleet_root() -> None:
    assert retarget("carpush/a/car/0/cmd", "a", "b") == "carpush/b/car/0/cmd"
    assert retarget("carpush/ab/car/0/cmd", "a", "b") == "carpush/ab/car/0/cmd"
    assert retarget("carpush-alive/a/sim", "a", "b") == "carpush-alive/a/sim"


def test_replay_cli_rejects_a_damaged_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "replay", str(bad), "--info"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2  # bad input
    for tool in ("replay", "recover"):
        missing = carpush(tool, str(tmp_path / "missing.mcap"))
        assert missing.returncode == 2, missing.stderr
        assert missing.stderr.count(str(tmp_path / "missing.mcap")) == 1  # the path once
    assert "not a readable MCAP file" in proc.stderr


def test_replay_info_lists_channels(tmp_path: Path) -> None:
    path = tmp_path / "one.mcap"
    hub, peer = hub_and_peer()
    try:
        with record_fleet(hub, "info", path) as rec:
            pub = peer.declare_publisher(keys.car_cmd("info", 3))
            data = CarCommand(car=3, tick=1, speed=0.2, steer=0.1).encode()
            wait_until(lambda: (pub.put(data), rec.counts["messages"] > 2)[1])
    finally:
        peer.close()
        hub.close()
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "replay", str(path), "--info"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert keys.car_cmd("info", 3) in proc.stdout
    bad_fleet = subprocess.run(
        [sys.executable, "-m", "services.cli", "replay", str(path), "--to-fleet", "no such"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad_fleet.returncode == 2, bad_fleet.stderr
    assert "fleet name 'no such'" in bad_fleet.stderr and "Traceback" not in bad_fleet.stderr


def test_a_full_disk_is_counted_not_fatal() -> None:
    from services.recording import McapRecorder

    # /dev/full accepts the open and fails every flushed write with ENOSPC, like a full disk.
    rec = McapRecorder(Path("/dev/full"), {"fleet": "x"})
    for i in range(3000):  # 3 MB: more than one MCAP chunk, so writes fail mid-recording
        rec.put("carpush/x/clock", "msgpack", bytes(1000) + i.to_bytes(4, "little"))
    rec.close()
    rec.close()  # safe twice
    assert rec.failed is not None and "No space left" in rec.failed
    assert rec.counts["write_errors"] > 0
    assert rec.counts["messages"] + rec.counts["write_errors"] == 3000


def test_record_and_view_of_a_silent_fleet_exit_1_unless_empty_is_allowed(tmp_path: Path) -> None:
    hub, endpoint = open_hub()
    try:
        common = ["--fleet", "nobody-here", "--connect", endpoint, "--duration", "0.5"]
        for tool, extra in (
            ("record", ["--out", str(tmp_path / "empty.mcap")]),
            ("view", ["--port", "0"]),
        ):
            refused = carpush(tool, *common, *extra, timeout=60)
            assert refused.returncode == 1, refused.stderr
            assert "nothing of fleet 'nobody-here' arrived" in refused.stderr
            allowed = carpush(tool, *common, *extra, "--allow-empty", timeout=60)
            assert allowed.returncode == 0, allowed.stderr
    finally:
        hub.close()


def test_the_watch_tools_warn_when_nothing_arrives(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(foxglove_channels, "NOTHING_ARRIVED_WARNING_S", 0.05)
    stop = threading.Event()
    with caplog.at_level(logging.WARNING):
        foxglove_channels.watch_fleet_traffic(stop, 0.3, lambda: 0, "record", "f")
    assert [r.getMessage() for r in caplog.records if "nothing from fleet 'f'" in r.getMessage()]
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        foxglove_channels.watch_fleet_traffic(stop, 0.3, lambda: 3, "record", "f")
    assert not caplog.records  # traffic arrived: no warning
