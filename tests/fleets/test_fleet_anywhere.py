"""A mission from wherever the cars are: `carpush run --scatter 2,3` starts them 2-3 m from the
object, anywhere collision-free, and the coordinator takes them to their first contacts (CL-CBS
from their measured poses) before the push; over Zenoh, whole fleets (issue 18 item 6)."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from carpush_common.clcbs import mushr_config
from carpush_common.clcbs.collision import Footprint, footprint_boxes
from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.messages import MissionStatus, SegmentReference, decode_any
from carpush_common.mission.contact_audit import audit_repositioning
from carpush_common.mission.plan_legs import split_legs
from carpush_common.planning.pipeline import make_plan
from carpush_common.planning.plan import Contact
from carpush_common.planning.starts import distance_to_rectangle, scattered_car_starts
from services import transport
from services.recording import read_recording
from tests.support import ServiceGroup, carpush, real_fleet_commands, request_mission, wait_until

# whole fleets (`carpush run`): the end-to-end tier
pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
CASE2 = ROOT / "scenarios" / "case2.toml"
FLEET = "anywhere-real"


@pytest.mark.parametrize(
    "case",
    [
        "case2",  # 2 cars, the paper's turn
        "obstacles",  # 2 cars among three obstacles
        "three_cars_turn",  # 3 cars
    ],
)
def test_a_mission_from_cars_scattered_2_to_3_m_away_finishes(case: str, tmp_path: Path) -> None:
    path = ROOT / "scenarios" / f"{case}.toml"
    scenario = load_scenario(path)
    out = tmp_path / "out"
    proc = carpush("run", str(path), "--out", str(out), "--scatter", "2,3", timeout=600)
    log = proc.stdout[-3000:] + proc.stderr[-2000:]
    assert proc.returncode == 0, log
    result = json.loads((out / "result.json").read_text())
    (trial,) = result["trials"]
    assert trial["success"] is True and trial["mission_finished"] is True, log
    assert trial["reason"] == "" and trial["final_error_m"] < 0.05
    assert result["scatter_m"] == [2.0, 3.0]
    # the cars started where the seed's draw put them: 2-3 m from the object, not at contacts
    starts = np.array(trial["car_starts"])
    assert np.allclose(starts, scattered_car_starts(scenario, trial["seed"], (2.0, 3.0)))
    cfg = mushr_config(scenario.robots.car)
    centres = footprint_boxes(Footprint(cfg.length_front, cfg.length_back, cfg.width), starts)
    obj = scenario.object
    for c in centres:
        assert 2.0 <= distance_to_rectangle(c[:2], obj.start, obj.size) <= 3.0

    _, recorded = read_recording(out / "run.mcap")
    decoded = [decode_any(m.data) for m in recorded if m.encoding == "msgpack"]
    states = [m.state for m in decoded if isinstance(m, MissionStatus)]
    assert states[-1] == "done" and "positioning" in states
    # positioning was planned from the measured poses (CL-CBS: no straight approach from 2 m),
    # one reference per car starting within the trial noise of its scattered start
    moves = [m for m in decoded if isinstance(m, SegmentReference) and m.phase == "position"]
    assert {m.car for m in moves} == set(range(scenario.robots.count))
    for m in moves:
        assert np.linalg.norm(m.poses[0, :2] - starts[m.car, :2]) < 0.1
        travelled = np.sum(np.hypot(*np.diff(m.poses[:, :2], axis=0).T))
        assert travelled > 1.5
    # ... and on the way there the cars' bodies kept clear of each other and of the object
    audit = audit_repositioning(scenario, decoded, phases=("position",))
    assert not audit.car_overlaps and not audit.object_overlaps, audit
    assert audit.checked > 10


def test_loopback_real_cars_scattered_2_to_3_m_away_are_taken_to_their_contacts(
    tmp_path: Path,
) -> None:
    """The real-car path (`--world real`): loopback cars started (`carpush mushr --start`) where
    the seeded draw puts them, unchanged controllers and coordinator in real time. The cars are
    driven from there to their first contact poses and the push begins; the stand-in object
    cannot move, so the mission then fails with a reason and the adapters hold the cars."""
    scenario = load_scenario(CASE2)
    n = scenario.robots.count
    starts = scattered_car_starts(scenario, 0)
    targets = [c.car_pose(scenario.object.start, scenario.robots.car) for c in _first_contacts()]
    ep = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    commands = real_fleet_commands(
        CASE2, lambda role: ["--insecure"] if role == "coordinator" else [], starts
    )
    with zenoh.open(transport.build_config("router", listen=[ep])) as router:
        watch = transport.LivelinessWatch(router, FLEET)
        states: dict[int, list[msg.CarState]] = {i: [] for i in range(n)}
        missions: list[msg.MissionStatus] = []
        at_push: dict[int, msg.CarState] = {}
        lock = threading.Lock()

        def on_state(sample: zenoh.Sample) -> None:
            m = msg.CarState.decode(transport.payload_bytes(sample))
            with lock:
                states[m.car].append(m)

        def on_mission(sample: zenoh.Sample) -> None:
            m = msg.MissionStatus.decode(transport.payload_bytes(sample))
            with lock:
                if m.state == "pushing" and not at_push:  # where the cars were as it began
                    at_push.update({i: s[-1] for i, s in states.items() if s})
                missions.append(m)

        subs = [
            router.declare_subscriber(keys.mission_status(FLEET), on_mission),
            router.declare_subscriber(keys.car_state_all(FLEET), on_state),
        ]
        fleet = ServiceGroup(
            tmp_path, extra=["--fleet", FLEET, "--mode", "client", "--connect", ep]
        )
        try:
            for name, args in commands.items():
                fleet.start(name, args)
            missing = watch.wait_for(["sim", "coordinator", *transport.car_services(n)], 120.0)
            assert not missing, missing
            wait_until(lambda: all(states.values()), 30.0, "car states")
            with lock:
                for i in range(n):  # the loopback cars report where they were started
                    assert np.allclose(states[i][-1].pose, starts[i], atol=1e-3)
            request_mission(router, FLEET, "anywhere", timeout=120.0)
            wait_until(lambda: any(m.finished for m in missions), 300.0, "mission end")
            with lock:
                seen = [m.state for m in missions]
                final = [m for m in missions if m.finished][-1]
            assert "positioning" in seen and "pushing" in seen, (seen[-5:], final.reason)
            for i, target in enumerate(targets):
                pose = at_push[i].pose
                assert math.dist(pose[:2], target[:2]) < 0.12, (i, pose, target)
                assert abs(math.remainder(pose[2] - target[2], math.tau)) < 0.24
            # the object stands still: the push cannot succeed, and says why
            assert final.state == "failed" and final.reason, final
            wait_until(lambda: all(states[i][-1].speed == 0.0 for i in range(n)), 10.0, "cars held")
        finally:
            codes = fleet.stop()
            for s in subs:
                s.undeclare()
            watch.close()
        assert all(code == 0 for code in codes.values()), codes


def _first_contacts() -> list[Contact]:
    leg = split_legs(make_plan(load_scenario(CASE2)))[0]
    return sorted(leg.contacts, key=lambda c: c.robot)
