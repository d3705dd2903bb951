"""Zenoh transport: configuration precedence, loopback peers, the router, liveliness, drops."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from services import transport
from tests.support import wait_until


def test_defaults_are_loopback_peer_without_multicast() -> None:
    cfg = transport.build_config()
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == transport.LEASE_MS
    client = transport.build_config("client", connect=["tcp/127.0.0.1:7447"])
    assert json.loads(client.get_json("mode")) == "client"
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_file_overrides_defaults_and_flags_override_file(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text(
        "{ // json5 comments are fine\n"
        "  mode: 'client',\n"
        "  connect: { endpoints: ['tcp/127.0.0.1:9999'] },\n"
        "  transport: { link: { tx: { lease: 5000 } } },\n"
        "}\n"
    )
    cfg = transport.build_config(config_file=f)
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 5000
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    cfg = transport.build_config(connect=["tcp/127.0.0.1:1234"], config_file=f)
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1234"]
    with pytest.raises(Exception, match="cannot load zenoh config"):
        bad = tmp_path / "bad.json5"
        bad.write_text("{ mode: ")
        transport.build_config(config_file=bad)


def _peer(hub_port: int | None) -> zenoh.Session:
    if hub_port is None:
        return zenoh.open(transport.build_config(listen=["tcp/127.0.0.1:0"]))
    return zenoh.open(transport.build_config(connect=[f"tcp/127.0.0.1:{hub_port}"]))


def test_two_peers_behind_a_hub_exchange_messages_and_drops_are_counted(caplog) -> None:
    port = transport.free_tcp_port()
    with (
        zenoh.open(transport.build_config(listen=[f"tcp/127.0.0.1:{port}"])),
        _peer(port) as a,
        _peer(port) as b,
    ):
        got: list[msg.CarCommand] = []
        drops = transport.DropCounter(logging.getLogger("test"))

        def on_cmd(sample: zenoh.Sample) -> None:
            m = drops.decode(msg.CarCommand, sample)
            if m is not None:
                got.append(m)

        sub = b.declare_subscriber(keys.car_cmd_all("t1"), on_cmd)
        good = msg.CarCommand(car=1, tick=3, speed=0.2, steer=0.0)
        # discovery is asynchronous: repeat until the first sample arrives, bounded
        wait_until(lambda: (a.put(keys.car_cmd("t1", 1), good.encode()), bool(got))[1])
        with caplog.at_level(logging.WARNING):
            a.put(keys.car_cmd("t1", 2), b"\x81\xa1v\x63")
            a.put(keys.car_cmd("t1", 2), msg.Ack(ok=True).encode())
            wait_until(lambda: drops.total == 2)
        assert drops.by_key() == {keys.car_cmd("t1", 2): 2}
        assert got[0] == good
        assert "carpush/t1/car/2/cmd" in caplog.text
        sub.undeclare()


def _spawn(code: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def test_killed_process_token_disappears_quickly() -> None:
    port = transport.free_tcp_port()
    code = (
        "import sys, time, zenoh\n"
        "from services import transport\n"
        "from carpush_common.fleet import keys\n"
        f"s = zenoh.open(transport.build_config(connect=['tcp/127.0.0.1:{port}']))\n"
        "tok = s.liveliness().declare_token(keys.alive_car('t2', 0))\n"
        "print('READY', flush=True)\n"
        "time.sleep(60)\n"
    )
    with zenoh.open(transport.build_config(listen=[f"tcp/127.0.0.1:{port}"])) as hub:
        changes: list[tuple[str, bool, float]] = []
        gone = threading.Event()

        def on_change(service: str, alive: bool) -> None:
            changes.append((service, alive, time.monotonic()))
            if not alive:
                gone.set()

        watch = transport.LivelinessWatch(hub, "t2", on_change)
        proc = _spawn(code)
        try:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "READY"
            assert watch.wait_for(["car/0"], timeout=10.0) == set()
            t_kill = time.monotonic()
            os.killpg(proc.pid, signal.SIGKILL)
            assert gone.wait(5.0)
            assert changes[-1][:2] == ("car/0", False)
            assert changes[-1][2] - t_kill < 0.5
            assert watch.alive() == set()
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
            watch.close()


def test_router_command_relays_between_clients() -> None:
    port = transport.free_tcp_port()
    router = subprocess.Popen(
        [sys.executable, "-m", "services.router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert router.stdout is not None and router.stdout.readline().strip() == "READY"
        ep = [f"tcp/127.0.0.1:{port}"]
        with (
            zenoh.open(transport.build_config("client", connect=ep)) as a,
            zenoh.open(transport.build_config("client", connect=ep)) as b,
        ):
            got: list[bytes] = []
            sub = b.declare_subscriber(keys.clock("t3"), lambda s: got.append(s.payload.to_bytes()))
            tick = msg.ClockTick(tick=1, t=0.05, period=0.05, mode="realtime").encode()
            wait_until(lambda: (a.put(keys.clock("t3"), tick), bool(got))[1])
            assert msg.ClockTick.decode(got[0]).tick == 1
            sub.undeclare()
        os.killpg(router.pid, signal.SIGINT)
        assert router.wait(10) == 0
    finally:
        if router.poll() is None:
            os.killpg(router.pid, signal.SIGKILL)
            router.wait(10)
