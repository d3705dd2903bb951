"""An operator's mission with ``carpush mission`` alone, on the loopback real-car path: start,
follow, abort, status; and the watch's view of a mission (pure, beside it)."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from carpush_common.config import load_scenario
from carpush_common.errors import CarpushError
from carpush_common.fleet import messages as msg
from services import transport
from services.mission_ops import MissionView, parse_goal
from tests.support import ServiceGroup, carpush, real_fleet_commands

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "case1.toml"


def _status(state: str, segment: int = 0, path: np.ndarray | None = None) -> msg.MissionStatus:
    return msg.MissionStatus(
        mission="m1",
        state=state,  # type: ignore[arg-type]
        reason="",
        segment=segment,
        n_segments=2,
        tick=0,
        t=0.0,
        object_pose=(1.0, 0.0, 0.0),
        planned_path=np.zeros((0, 3)) if path is None else path,
    )


def test_the_watch_shows_state_segment_distance_cars_and_lease() -> None:
    view = MissionView()
    path = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]])
    assert view.on_status(_status("pushing", 0, path))  # the first status is news
    assert not view.on_status(_status("pushing", 0))  # the same leg: no new line
    assert view.on_status(_status("pushing", 1))  # the next segment is
    other = msg.replace(_status("done"), mission="m2")
    assert not view.on_status(other) and not view.final  # another mission is not watched
    view.cars[0] = msg.CarStatus(
        car=0, state="tracking", ref_id=1, tick=1, tracking_error_m=0.0, decode_errors=0, commands=1
    )
    view.on_heartbeat(msg.MissionHeartbeat(mission="m1", lease=7, seq=1, live=True), at=10.0)
    line = view.line(now=10.2)
    assert "mission m1: pushing" in line and "segment 2/2" in line
    assert "3.000 m to goal" in line and "car0 tracking" in line and "lease 7 live" in line
    assert "no live lease" in view.line(now=11.0)
    assert view.bar(10) == "[#####     ]"
    view.on_status(_status("done", 1))
    assert view.final and view.bar(10) == "[##########]" and "lease" not in view.line(12.0)


def test_a_goal_must_be_three_finite_numbers() -> None:
    assert parse_goal("1,2,0.5") == (1.0, 2.0, 0.5)
    assert parse_goal(None) is None
    for bad in ("1,2", "1,2,nan", "a,b,c"):
        with pytest.raises(CarpushError, match="--goal"):
            parse_goal(bad)


@pytest.mark.e2e
def test_a_newcomer_starts_follows_and_aborts_a_mission_with_carpush_mission(
    tmp_path: Path,
) -> None:
    # case 1 in a longer room, the cars waiting 4 m behind their contacts: the mission drives
    # them there first, which leaves the operator seconds to abort it (the loopback world's
    # object cannot move, so a push would soon fail on its own)
    scenario = tmp_path / "case1-long.toml"
    scenario.write_text(
        SCENARIO.read_text().replace("bounds = [-1.5, -1.5, 5.5, 1.5]", "bounds = [-6, -2, 5.5, 2]")
    )
    n = load_scenario(scenario).robots.count
    ep = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    fleet_name = "newcomer"
    link = ["--fleet", fleet_name, "--mode", "client", "--connect", ep]
    commands = real_fleet_commands(
        scenario, lambda role: ["--insecure"] if role == "coordinator" else []
    )
    for i in range(n):
        start = next(a for a in commands[f"mushr{i}"] if a.startswith("--start="))
        x, y, th = (float(v) for v in start.removeprefix("--start=").split(","))
        back = f"--start={x - 4 * math.cos(th):.6f},{y - 4 * math.sin(th):.6f},{th:.6f}"
        commands[f"mushr{i}"] = [back if a == start else a for a in commands[f"mushr{i}"]]
    with zenoh.open(transport.build_config("router", listen=[ep])) as router:
        watch = transport.LivelinessWatch(router, fleet_name)
        fleet = ServiceGroup(tmp_path, extra=link)
        follower: subprocess.Popen[str] | None = None
        try:
            for name, args in commands.items():
                fleet.start(name, args)
            missing = watch.wait_for(["sim", "coordinator", *transport.car_services(n)], 120.0)
            assert not missing, missing
            # nothing heard of a mission yet: the watch gives up after --wait, exit 1
            idle = carpush("mission", "watch", "--wait", "1", *link, timeout=60)
            assert idle.returncode == 1 and "nothing heard" in idle.stderr, idle.stderr
            follower = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "mission", "watch", "--mission", "op1",
                 "--every", "0.2", "--wait", "120", *link],
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            )  # fmt: skip
            assert follower.stdout is not None and follower.stderr is not None
            said = [follower.stderr.readline() for _ in range(1)]  # it listens before the start
            while not said[-1].startswith("watching") and said[-1] and len(said) < 50:
                said.append(follower.stderr.readline())
            assert said[-1].startswith("watching mission op1 of fleet newcomer"), said
            started = carpush("mission", "start", "--mission", "op1", *link, timeout=60)
            assert started.returncode == 0, started.stderr
            assert "mission op1 accepted" in started.stdout
            first = follower.stdout.readline()  # a line as soon as it hears the mission
            assert first.startswith("mission op1: "), first
            assert "failed" not in first and "done" not in first, first  # still running
            aborted = carpush(
                "mission", "abort", "--reason", "newcomer stops it", *link, timeout=60
            )
            assert aborted.returncode == 0, aborted.stdout + aborted.stderr
            rest, err = follower.communicate(timeout=60)
            assert follower.returncode == 3, err  # the watched mission failed
            last = (first + rest).strip().splitlines()[-1]
            assert last.startswith("mission op1: failed") and "newcomer stops it" in last, last
            deadline = time.monotonic() + 30
            while True:
                status = carpush("mission", "status", "--live", *link, timeout=60)
                if status.returncode == 0 or time.monotonic() > deadline:
                    break
            assert status.returncode == 0 and "mission op1: failed" in status.stdout, status
        finally:
            if follower is not None and follower.poll() is None:
                follower.kill()
            codes = fleet.stop()
            watch.close()
        assert all(code == 0 for code in codes.values()), codes
