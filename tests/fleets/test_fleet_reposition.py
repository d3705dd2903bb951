"""A mission whose contacts change between segments: the cars reposition with CL-CBS, over Zenoh."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from carpush_common.config import load_scenario
from carpush_common.fleet.messages import MissionStatus, SegmentReference, decode_any
from carpush_common.mission.contact_audit import audit_repositioning
from carpush_common.planning.pipeline import make_plan
from services.recording import read_recording
from tests.support import carpush

# whole fleets (`carpush run`): the end-to-end tier
pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "reposition.toml"


def test_reposition_between_segments_succeeds_without_collisions(tmp_path: Path) -> None:
    scenario = load_scenario(SCENARIO)
    plan = make_plan(scenario)
    first, second = (tuple(c.point for c in s.contacts) for s in plan.segments)
    assert first != second, "the scenario must need a repositioning"

    out = tmp_path / "out"
    # open loop, this scenario ends 6-7 cm off its goal: success within 15 cm
    proc = carpush(
        "run", str(SCENARIO), "--out", str(out), "--success-tolerance", "0.15", timeout=300
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (trial,) = json.loads((out / "result.json").read_text())["trials"]
    assert trial["success"] is True and trial["mission_finished"] is True
    assert trial["final_error_m"] < 0.15

    _, recorded = read_recording(out / "run.mcap")
    decoded = [decode_any(m.data) for m in recorded if m.encoding == "msgpack"]
    states = [m.state for m in decoded if isinstance(m, MissionStatus)]
    assert "repositioning" in states and states[-1] == "done"
    moves = [m for m in decoded if isinstance(m, SegmentReference) and m.phase == "reposition"]
    assert {m.car for m in moves} == {0, 1}

    # While repositioning the cars' bodies never overlap each other or the object.
    audit = audit_repositioning(scenario, decoded)
    assert not audit.car_overlaps and not audit.object_overlaps, audit
    assert audit.checked > 10
