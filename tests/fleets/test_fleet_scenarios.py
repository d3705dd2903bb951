"""More than two cars and obstacle fields, end to end over Zenoh with object feedback."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from carpush_common.config import Scenario, load_scenario
from carpush_common.fleet.messages import SegmentReference, decode_any
from carpush_common.mission.feedback import push_curvatures, push_radius_limits
from carpush_common.mission.params import MissionParams
from carpush_common.mission.plan_legs import formation_frame
from carpush_common.planning.pipeline import make_plan
from services.recording import read_recording
from tests.support import carpush

# whole fleets (`carpush run`): the end-to-end tier
pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "case",
    [
        "three_cars",
        pytest.param("four_cars", marks=pytest.mark.slow),
        pytest.param("obstacles", marks=pytest.mark.slow),
    ],
)
def test_scenario_runs_end_to_end_with_feedback(case: str, tmp_path: Path) -> None:
    path = ROOT / "scenarios" / f"{case}.toml"
    scenario = load_scenario(path)
    out = tmp_path / "out"
    proc = carpush("run", str(path), "--out", str(out), "--feedback", timeout=400)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (trial,) = json.loads((out / "result.json").read_text())["trials"]
    assert trial["success"] is True
    assert trial["final_error_m"] < 0.05
    assert math.dist(trial["final_object_pose"][:2], scenario.object.goal[:2]) == pytest.approx(
        trial["final_error_m"]
    )
    assert trial["sim_stats"]["missed_commands"] == 0
    assert_push_references_within_limits(scenario, out / "run.mcap")


@pytest.mark.slow
@pytest.mark.parametrize("case", ["case2", "case4"])
def test_paper_turns_at_the_limit_keep_feedback_inside_it(case: str, tmp_path: Path) -> None:
    """The paper's cases 2 and 4 turn at their per-car r_min_object: the feedback may tighten
    the turns, to the composite contact's radius at most."""
    path = ROOT / "scenarios" / f"{case}.toml"
    out = tmp_path / "out"
    proc = carpush("run", str(path), "--out", str(out), "--feedback", timeout=400)
    (trial,) = json.loads((out / "result.json").read_text())["trials"]
    assert trial["mission_finished"], proc.stdout[-2000:] + proc.stderr[-2000:]
    assert_push_references_within_limits(load_scenario(path), out / "run.mcap")


def assert_push_references_within_limits(scenario: Scenario, recording: Path) -> None:
    """Every push reference the coordinator sent over Zenoh (as recorded) keeps every car at or
    above its limit and the formation at or above its leg's bound (``push_radius_limits`` with
    the coordinator's default ``MissionParams``: feedback inside the physics)."""
    plan = make_plan(scenario)
    car = scenario.robots.car
    stability = MissionParams().feedback_stability
    _, recorded = read_recording(recording)
    refs = [
        m
        for m in (decode_any(r.data) for r in recorded if r.encoding == "msgpack")
        if isinstance(m, SegmentReference) and m.phase == "push"
    ]
    assert refs
    for r in refs:
        contacts = plan.segments[r.segment].contacts
        contact = next(c for c in contacts if c.robot == r.car)
        r_car, r_formation = push_radius_limits(scenario, plan, contacts, stability)
        point = formation_frame(contacts, scenario.object.size, car)
        k_car, k_formation = push_curvatures(
            r.poses, r.speeds, contact.car_pose_in_object(car), point
        )
        assert np.max(np.abs(k_car)) <= 1.001 / r_car
        assert np.max(np.abs(k_formation)) <= 1.001 / r_formation
