"""``carpush mushr`` as processes: deploy/onboard.sh starts the car adapter as a zenoh client of a
router and restarts it when it dies, ``carpush mushr --world`` gives the clock; commands in ->
states out, a malformed command dropped and counted; SIGTERM / SIGINT stop everything cleanly
(loopback backend; the controller is left out to keep the test fast)."""

from __future__ import annotations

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

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "deploy" / "onboard.sh"
CARPUSH = ROOT / ".venv" / "bin" / "carpush"
FLEET = "deploy-test"


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def cmdline(pid: int) -> str:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.skipif(not CARPUSH.exists(), reason="needs the .venv from deploy/bootstrap.sh")
def test_onboard_script_restarts_the_adapter_and_stops_on_sigterm(tmp_path: Path) -> None:
    port = transport.free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    with zenoh.open(transport.build_config("router", listen=[ep])) as router:
        events: list[tuple[float, bool]] = []
        changed = threading.Condition()

        def on_token(sample: zenoh.Sample) -> None:
            if str(sample.key_expr) == keys.alive_driver(FLEET, 1):
                with changed:
                    events.append((time.monotonic(), sample.kind == zenoh.SampleKind.PUT))
                    changed.notify_all()

        sub = router.liveliness().declare_subscriber(keys.alive_all(FLEET), on_token, history=True)

        def wait_events(n: int, timeout: float) -> bool:
            with changed:
                return changed.wait_for(lambda: len(events) >= n, timeout)

        states: list[msg.CarState] = []
        state_sub = router.declare_subscriber(
            keys.car_state(FLEET, 1),
            lambda s: states.append(msg.CarState.decode(transport.payload_bytes(s))),
        )
        env = dict(
            os.environ,
            CARPUSH_FLEET=FLEET,
            CARPUSH_BACKEND="loopback",
            CARPUSH_NO_CONTROLLER="1",
            CARPUSH_RESTART_DELAY="0.2",
            CARPUSH=str(CARPUSH),
            CARPUSH_ONBOARD_PYTHON=sys.executable,  # the loopback car needs numpy
        )
        log = open(tmp_path / "onboard.log", "wb")  # noqa: SIM115
        proc = subprocess.Popen(
            ["bash", str(SCRIPT), "1", str(ROOT / "scenarios" / "case1.toml"), ep],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            process_group=0,
        )
        client = ["--mode", "client", "--connect", ep]
        world_log = open(tmp_path / "world.log", "wb")  # noqa: SIM115
        world = subprocess.Popen(
            [str(CARPUSH), "mushr", "--world", "--backend", "loopback", "--fleet", FLEET, *client],
            stdout=world_log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            process_group=0,
        )
        try:
            assert wait_events(1, 20.0), (tmp_path / "onboard.log").read_text()
            assert events[0][1]
            # the world's clock makes the adapter report; commands make the loopback car move
            wait_until(
                lambda: len(states) >= 3, 10.0, what=lambda: (tmp_path / "world.log").read_text()
            )
            router.put(keys.car_cmd(FLEET, 1), b"not msgpack")
            end = time.monotonic() + 0.8
            seq = 0
            while time.monotonic() < end:
                # the router's session plays the coordinator (mission heartbeat) and controller
                hb = msg.MissionHeartbeat(mission="deploy", lease=1, seq=seq)
                router.put(keys.mission_heartbeat(FLEET), hb.encode())
                seq += 1
                cmd = msg.CarCommand(car=1, tick=0, speed=0.3, steer=0.0)
                router.put(keys.car_cmd(FLEET, 1), cmd.encode())
                time.sleep(0.05)
            s = states[-1]
            assert s.speed == pytest.approx(0.3, abs=0.03) and s.pose[0] > 0.1
            assert abs(s.pose[1]) < 1e-6 and abs(s.pose[2]) < 1e-6  # straight along +x
            adapters = [p for p in descendants(proc.pid) if "services.mushr_adapter" in cmdline(p)]
            assert len(adapters) == 1, [cmdline(p) for p in descendants(proc.pid)]
            os.kill(adapters[0], signal.SIGKILL)
            assert wait_events(3, 20.0), (tmp_path / "onboard.log").read_text()
            assert [alive for _, alive in events[:3]] == [True, False, True]
            restarted = [p for p in descendants(proc.pid) if "services.mushr_adapter" in cmdline(p)]
            assert restarted and restarted[0] != adapters[0]
            proc.send_signal(signal.SIGTERM)
            world.send_signal(signal.SIGINT)
            assert proc.wait(timeout=10.0) == 0
            assert world.wait(timeout=10.0) == 0
            assert wait_events(4, 5.0) and events[3][1] is False
        finally:
            for p in (proc, world):
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
            log.close()
            world_log.close()
            sub.undeclare()
            state_sub.undeclare()
        text = (tmp_path / "onboard.log").read_text()
        assert "mushr1 exited with status" in text and "onboard: stopped" in text
        # the first adapter counted the malformed command; the restarted one shut down cleanly
        # on the supervisor's SIGINT and logged its summary
        assert "dropped malformed sample #1 on carpush/deploy-test/car/1/cmd" in text
        assert "commands," in text
        assert "ticks" in (tmp_path / "world.log").read_text()
