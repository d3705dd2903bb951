"""Teams of 3 and 4 cars end to end over Zenoh with object feedback (issue 12): the bundled
scenarios that turn the object by 90 degrees in 12 x 12 and 16 x 16 m rooms, one with a change of
face, succeed; every bumper stays on its face while pushing (measured from the recording with the
bounds of tests/sim/test_composite_push.py); during the change of face no car touches another car or
the object."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from carpush_common.config import load_scenario
from carpush_common.fleet.messages import MissionStatus, SegmentReference, decode_any
from carpush_common.mission.contact_audit import audit_contacts, audit_repositioning
from carpush_common.planning.pipeline import make_plan
from services.recording import read_recording
from tests.support import carpush

ROOT = Path(__file__).resolve().parents[2]
GAP_BOUND = 0.015  # m (tests/sim/test_composite_push.py)
GAP_ON_FACE = 0.005  # m
# s a bumper may stay more than GAP_ON_FACE off its face: up to 0.75 s measured over 15 fleet
# trials (docs/results.md, issue 12), while the gap itself stays under GAP_BOUND
GAP_RUN_BOUND = 1.0


def run_feedback(name: str, tmp_path: Path) -> tuple[dict, list]:
    out = tmp_path / "out"
    scenario = str(ROOT / "scenarios" / f"{name}.toml")
    proc = carpush("run", scenario, "--out", str(out), "--feedback", timeout=1500)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (trial,) = json.loads((out / "result.json").read_text())["trials"]
    _, recorded = read_recording(out / "run.mcap")
    return trial, [decode_any(m.data) for m in recorded if m.encoding == "msgpack"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["three_cars_turn", "four_cars_turn", "face_change"])
def test_team_turns_the_object_with_every_bumper_on_its_face(name: str, tmp_path: Path) -> None:
    scenario = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    plan = make_plan(scenario)
    turn = math.remainder(scenario.object.goal[2] - scenario.object.start[2], 2 * math.pi)
    assert abs(turn) >= math.pi / 2 - 1e-6
    trial, decoded = run_feedback(name, tmp_path)
    assert trial["success"] is True, trial["reason"]
    assert trial["final_error_m"] < 0.05
    # lockstep waits at most 1 s of wall time for each car's command: on a loaded machine a
    # car can miss a tick (2 of 3200 seen with 15 busy processes on 2 cores)
    stats = trial["sim_stats"]
    assert stats["missed_commands"] <= 0.002 * stats["on_time_commands"]
    audit = audit_contacts(scenario, plan, decoded)
    assert len(audit.t) > 100
    assert audit.holds.all()
    assert audit.gap.max() <= GAP_BOUND
    assert audit.longest_gap_run(GAP_ON_FACE) <= GAP_RUN_BOUND
    if name == "face_change":
        assert len(plan.face_changes) == 1
        check_face_change(scenario, plan, decoded)


def check_face_change(scenario, plan, decoded) -> None:
    """The cars went round the object (CL-CBS, in waves) without touching each other or it,
    and pushed the next leg from the other face."""
    states = [m.state for m in decoded if isinstance(m, MissionStatus)]
    assert "repositioning" in states and states[-1] == "done"
    moves = [m for m in decoded if isinstance(m, SegmentReference) and m.phase == "reposition"]
    assert {m.car for m in moves} == set(range(scenario.robots.count))
    after = plan.face_changes[0].after_segment + 1
    front = [m for m in decoded if isinstance(m, SegmentReference) and m.phase == "push"]
    assert any(m.segment == after for m in front)
    audit = audit_repositioning(scenario, decoded)
    assert not audit.car_overlaps and not audit.object_overlaps, audit
    assert audit.checked > 100
    # every car ended the repositioning behind the face the next leg pushes
    assert audit.final_object_pose is not None
    obj_pose = np.array(audit.final_object_pose)
    heading = np.array([math.cos(obj_pose[2]), math.sin(obj_pose[2])])
    sides = {
        np.sign((np.array(p[:2]) - obj_pose[:2]) @ heading) for p in audit.final_poses.values()
    }
    assert sides == {-1.0 if plan.segments[after].face == "rear" else 1.0}
