"""deploy/rehearse-car.sh and its dry run (``carpush mushr --id N --check``) against the stand-in
car in a real ROS 1 graph (slow; skipped without ROS). With the car, a router and the world bridge's
clock up, the rehearsal passes; with the car's ROS stack down, and with no router, the dry run
fails and names what is missing. Neither run drives the car: the stand-in's mux sees nothing on
navigation, only zeros on safety.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from ros1_graph import ROOT, ROS1_PYTHON, RosGraph, ros_graph

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from services import transport
from tests.support import wait_until

FLEET = "rehearsal"


def rehearsal_env(graph: RosGraph) -> dict[str, str]:
    env = dict(
        graph.env,
        CARPUSH_FLEET=FLEET,
        CARPUSH_BACKEND="ros1",
        CARPUSH_ONBOARD_PYTHON=str(ROS1_PYTHON),
        CARPUSH_NO_CONTROLLER="1",
    )
    env.pop("CARPUSH_ZENOH_CONFIG", None)
    return env


def rehearse(graph: RosGraph, endpoint: str, tmp: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", "deploy/rehearse-car.sh", "0", "scenarios/case1.toml", endpoint],
        cwd=ROOT,
        env=rehearsal_env(graph),
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.slow
def test_rehearsal_passes_with_the_standin_car_and_fails_without_it(tmp_path: Path) -> None:
    port = transport.free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    with (
        ros_graph(tmp_path) as graph,
        zenoh.open(transport.build_config("router", listen=[ep])) as router,
    ):
        log = tmp_path / "car.jsonl"
        graph.spawn("car", ["-m", "services.mushr_standin", "car", "--log", str(log)])
        graph.spawn(
            "world",
            [
                sys.executable,
                "-m",
                "services.cli",
                "mushr",
                "--world",
                "--backend",
                "loopback",
                "--fleet",
                FLEET,
                "--mode",
                "client",
                "--connect",
                ep,
            ],
            python=False,
        )
        assert graph.wait_log("car", "READY") and graph.wait_log("world", "READY")
        ok = rehearse(graph, ep, tmp_path)
        assert ok.returncode == 0, ok.stdout + ok.stderr
        for step in ("1. install", "2. certificates", "3. systemd units", "4. dry run"):
            assert step in ok.stdout
        for name in (
            "pose",
            "mux navigation input",
            "mux safety input",
            "car at rest",
            "mux passes safety zeros",
            "router",
            "fleet clock",
            "car id free",
        ):
            line = next(x for x in ok.stdout.splitlines() if x[6:].startswith(name))
            assert line.startswith("PASS"), line
        assert "car 0 PASSED: it may move" in ok.stdout
        steps = [json.loads(x) for x in log.read_text().splitlines() if x.strip()]
        assert {s["source"] for s in steps} <= {"none", "safety"}  # never navigation
        assert any(s["source"] == "safety" for s in steps) and max(abs(s["v"]) for s in steps) == 0

        # deploy/onboard.sh: the dry run passes, the adapter starts on the ROS Python and reports
        states: list[msg.CarState] = []
        sub = router.declare_subscriber(
            keys.car_state(FLEET, 0),
            lambda s: states.append(msg.CarState.decode(transport.payload_bytes(s))),
        )
        onboard = subprocess.Popen(
            ["bash", "deploy/onboard.sh", "0", "scenarios/case1.toml", ep],
            cwd=ROOT,
            env=dict(rehearsal_env(graph), CARPUSH_RESTART_DELAY="0.2"),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        try:
            wait_until(lambda: len(states) >= 3, 30.0, what=lambda: onboard.poll())
            assert max(abs(v) for v in states[-1].pose) < 1e-3  # the stand-in starts at 0, 0, 0
        finally:
            os.killpg(onboard.pid, signal.SIGTERM)
            _, err = onboard.communicate(timeout=20.0)
            sub.undeclare()
        assert onboard.returncode == 0, err
        assert "dry run passed" not in err and "onboard: stopped" in err, err

        # the car's ROS stack goes down: the pose and the mux are missing
        graph.stop("car")
        bad = rehearse(graph, ep, tmp_path)
        assert bad.returncode == 1, bad.stdout + bad.stderr
        fails = [x for x in bad.stdout.splitlines() if x.startswith("FAIL")]
        assert any("pose" in x for x in fails) and any("mux navigation input" in x for x in fails)
        assert "FAILED the dry run" in bad.stderr

        # no router: the dry run says so at once rather than hanging
        dead = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
        r = dry_run(graph, dead)
        assert r.returncode == 1, r.stdout + r.stderr
        assert any(x.startswith("FAIL  router") for x in r.stdout.splitlines()), r.stdout

    # no ROS master: named, not waited for
    r = dry_run(graph, ep)
    assert r.returncode == 1, r.stdout + r.stderr
    assert any(x.startswith("FAIL  ROS") and "no ROS master" in x for x in r.stdout.splitlines())


def dry_run(graph: RosGraph, endpoint: str) -> subprocess.CompletedProcess[str]:
    """The dry run alone, for half a second."""
    return subprocess.run(
        [
            str(ROS1_PYTHON),
            "-m",
            "services.mushr_adapter",
            "--id",
            "0",
            "--backend",
            "ros1",
            "--check",
            "--check-seconds",
            "0.5",
            "--fleet",
            FLEET,
            "--mode",
            "client",
            "--connect",
            endpoint,
        ],
        cwd=ROOT,
        env=graph.env,
        capture_output=True,
        text=True,
        timeout=120,
    )
