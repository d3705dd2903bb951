"""The onboard adapter runs on a car's ROS Python: Noetic's 3.8, Humble's 3.10.

- Statically: vermin finds no construct newer than Python 3.8 in the files that pyproject.toml's
  ``[tool.ruff.per-file-target-version]`` marks "py38" (the same globs keep ruff from asking for
  newer syntax there): whole rooms of the core, its top-level modules, a few services.
- Its import closure: importing the entry point and the ROS backends pulls in no numpy, torch,
  mujoco or scipy, and no carpush module outside that list.
- For real, where this machine has those Pythons (deploy/onboard-pythons.sh makes their onboard
  venvs with only zenoh, msgpack and tomli): the adapter on Python 3.8 / 3.10, with its zenoh
  (1.5.1 on 3.8), against a router of this .venv's zenoh: states out, commands in, e-stop.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest
import zenoh

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from services import transport
from tests.support import wait_until

ROOT = Path(__file__).resolve().parents[1]
ENTRY_POINTS = ("services.mushr_adapter", "services.mushr_ros")
HEAVY = ("numpy", "torch", "mujoco", "scipy", "proxsuite", "matplotlib")


def py38_files() -> list[str]:
    """The files that pyproject.toml's py38 globs match (folders of the core, a few services)."""
    table = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["ruff"]
    globs = [g for g, v in table["per-file-target-version"].items() if v == "py38"]
    return sorted({str(p.relative_to(ROOT)) for g in globs for p in ROOT.glob(g)})


def test_every_top_level_core_module_is_kept_python_3_8() -> None:
    top = {str(p.relative_to(ROOT)) for p in (ROOT / "carpush_common").glob("*.py")}
    assert top <= set(py38_files()), sorted(top - set(py38_files()))


def test_onboard_files_need_no_python_newer_than_3_8() -> None:
    files = py38_files()
    assert "services/mushr_adapter.py" in files and "carpush_common/onboard/driver.py" in files
    vermin = Path(sys.executable).with_name("vermin")
    if not vermin.exists():
        pytest.fail("vermin is missing from .venv: pip install -e '.[dev]'")
    r = subprocess.run(
        [str(vermin), "--no-tips", "--violations", "-t=3.8-", *files],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_onboard_import_closure_is_light_and_listed() -> None:
    code = (
        "import sys, json\n"
        f"for m in {ENTRY_POINTS!r}: __import__(m)\n"
        "print(json.dumps(sorted(k for k in sys.modules if k.split('.')[0] in "
        f"('carpush_common', 'services') or k in {HEAVY!r})))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert r.returncode == 0, r.stderr
    loaded = json.loads(r.stdout)
    assert not [m for m in loaded if m in HEAVY], loaded
    listed = {
        f.removesuffix(".py").removesuffix("/__init__").replace("/", ".") for f in py38_files()
    }
    packages = {"carpush_common", "services"}
    unlisted = [m for m in loaded if m not in HEAVY and m not in listed | packages]
    assert not unlisted, f"on the onboard path but not kept Python 3.8 compatible: {unlisted}"


def _old_python_adapter(python: Path, *args: str) -> subprocess.Popen[str]:
    """tests/onboard_old_python.py (the onboard adapter on a car's old Python) with ``args``;
    it prints READY once its session is open."""
    return subprocess.Popen(
        [str(python), "tests/onboard_old_python.py", *args],
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.parametrize("version", ["3.8", "3.10"])
def test_adapter_runs_on_the_cars_python(version: str, tmp_path: Path) -> None:
    python = ROOT / f".venv-onboard{version}" / "bin" / "python"
    if not python.exists():
        pytest.skip(f"no Python {version} onboard venv here (bash deploy/onboard-pythons.sh)")
    fleet = "old-python"
    port = transport.free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    base_link = (1.0, 2.0, 0.5)
    with zenoh.open(transport.build_config("router", listen=[ep])) as session:
        states: list[msg.CarState] = []
        lock = threading.Lock()

        def on_state(sample: zenoh.Sample) -> None:
            with lock:
                states.append(msg.CarState.decode(transport.payload_bytes(sample)))

        sub = session.declare_subscriber(keys.car_state(fleet, 0), on_state)
        proc = _old_python_adapter(python, ep, fleet, ",".join(map(str, base_link)))
        try:
            assert proc.stdout is not None
            assert proc.stdout.readline().strip() == "READY", proc.stderr.read()  # type: ignore[union-attr]
            tick = 0
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:
                session.put(
                    keys.clock(fleet),
                    msg.ClockTick(tick=tick, t=0.05 * tick, period=0.05, mode="realtime").encode(),
                )
                # the session plays the coordinator too: no motion without a mission's lease
                session.put(
                    keys.mission_heartbeat(fleet),
                    msg.MissionHeartbeat(mission="old", lease=1, seq=tick).encode(),
                )
                session.put(
                    keys.car_cmd(fleet, 0),
                    msg.CarCommand(car=0, tick=tick, speed=0.3, steer=0.1).encode(),
                )
                tick += 1
                time.sleep(0.05)
                with lock:
                    if len(states) >= 10:
                        break
            session.put(
                keys.estop(fleet),
                msg.EmergencyStop(source="test", reason="old python", t=0.0).encode(),
            )
            time.sleep(0.3)
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=20.0)
        finally:
            if proc.poll() is None:
                proc.kill()
            sub.undeclare()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["python"][:2] == [int(v) for v in version.split(".")], summary
    assert summary["heavy_modules"] == [], summary
    assert summary["reasons"].get("command", 0) > 0 and summary["reasons"].get("estop", 0) > 0
    assert summary["last_command"][1:3] == [0.3, 0.1] and summary["estop_on_safety"], summary
    with lock:
        s = states[-1]
    rear = (base_link[0] - 0.158 * math.cos(0.5), base_link[1] - 0.158 * math.sin(0.5))
    assert math.dist(s.pose[:2], rear) < 1e-6 and s.pose[2] == pytest.approx(0.5), s
    print(f"Python {version}: zenoh {summary['zenoh']}, {summary['states_sent']} states")


@pytest.mark.parametrize("version", ["3.8"])
def test_world_bridge_runs_on_the_cars_python(version: str) -> None:
    """The base station's world bridge on Python 3.8 without numpy: clock and object state out;
    a reset (its car poses are an array, which needs numpy) is refused with a reason, and the
    bridge keeps ticking."""
    python = ROOT / f".venv-onboard{version}" / "bin" / "python"
    if not python.exists():
        pytest.skip(f"no Python {version} onboard venv here (bash deploy/onboard-pythons.sh)")
    fleet = "old-python-world"
    ep = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    with zenoh.open(transport.build_config("router", listen=[ep])) as session:
        objects: list[msg.ObjectState] = []
        sub = session.declare_subscriber(
            keys.object_state(fleet),
            lambda s: objects.append(msg.ObjectState.decode(transport.payload_bytes(s))),
        )
        proc = _old_python_adapter(python, ep, fleet, "2.0,1.0,0.25", "--world")
        try:
            assert proc.stdout is not None
            assert proc.stdout.readline().strip() == "READY"
            deadline = time.monotonic() + 20.0
            while len(objects) < 5 and time.monotonic() < deadline:
                time.sleep(0.05)
            replies = list(
                session.get(keys.sim_reset(fleet), payload=msg.ResetRequest(seed=1).encode())
            )
            n = len(objects)
            wait_until(lambda: len(objects) > n, 5.0, "the world ticking on after the reset")
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=20.0)
        finally:
            if proc.poll() is None:
                proc.kill()
            sub.undeclare()
    assert proc.returncode == 0, err
    assert objects[-1].pose == pytest.approx((2.0, 1.0, 0.25))
    reply = replies[0].ok
    assert reply is not None
    ack = msg.Ack.decode(bytes(reply.payload.to_bytes()))
    assert not ack.ok and "numpy" in ack.reason, ack
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["epoch"] == 0 and summary["heavy_modules"] == [], summary
