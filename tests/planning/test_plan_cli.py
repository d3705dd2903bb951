"""`carpush plan` end to end: real planner, real proxsuite, files on disk."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from carpush_common.config import PlannerParams, load_scenario
from carpush_common.errors import PlanningError
from carpush_common.geometry import integrate_twist
from carpush_common.planning.pipeline import make_plan
from tests.support import carpush

ROOT = Path(__file__).resolve().parents[2]
PAPER_LENGTHS = {"case1": 4.00, "case2": 3.92, "case3": 9.84, "case4": 7.84}


@pytest.mark.e2e  # seconds each on 2 cores: `carpush` subprocesses that plan (docs/testing.md)
def test_plan_command_writes_json_and_figure(tmp_path: Path) -> None:
    proc = carpush("plan", str(ROOT / "scenarios" / "case2.toml"), "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "plan.json").read_text())
    assert data["scenario"] == "case2"
    assert (tmp_path / "plan.png").stat().st_size > 10_000
    assert "left" in proc.stdout or "right" in proc.stdout
    for seg in data["segments"]:
        assert len(seg["contacts"]) == 2
        for c in seg["contacts"]:
            assert 0.0 <= c["f_normal"] <= 4.0 + 1e-6


def test_plan_command_reports_bad_scenario(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[robots]\ncount = 0\n')
    proc = carpush("plan", str(bad), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2  # bad input, as for carpush run and carpush render
    assert "robots.count" in proc.stderr
    assert not (tmp_path / "out" / "plan.json").exists()


def test_plan_command_reports_an_unwritable_output(tmp_path: Path) -> None:
    taken = tmp_path / "taken"
    taken.write_text("a file, not a folder")
    proc = carpush("plan", str(ROOT / "scenarios" / "case1.toml"), "--out", str(taken))
    assert proc.returncode == 2
    assert "cannot write" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


@pytest.mark.parametrize("case", sorted(PAPER_LENGTHS))
def test_paper_cases_match_lengths_and_chain(case: str) -> None:
    """The case files pin the paper's planner (per-car bound, rear face only) and plan to the
    paper's lengths; under the project's default (composite-contact bound, either face) they are
    never longer."""
    scenario = load_scenario(ROOT / "scenarios" / f"{case}.toml")
    plan = make_plan(scenario)
    assert plan.stability == "per_car" and plan.face_changes == ()
    assert abs(plan.path_length - PAPER_LENGTHS[case]) <= 0.03 * PAPER_LENGTHS[case]
    default = dataclasses.replace(scenario, planner=PlannerParams())
    new = make_plan(default)
    assert new.stability == "composite" and new.r_min_object < plan.r_min_object
    assert new.path_length <= plan.path_length + 1e-6
    pose = scenario.object.start
    for seg in plan.segments:
        assert math.dist(seg.start_pose[:2], pose[:2]) < 1e-6
        pose = integrate_twist(seg.start_pose, seg.twist, seg.duration)
        assert math.dist(pose[:2], seg.end_pose[:2]) < 1e-6
    goal = scenario.object.goal
    assert math.dist(pose[:2], goal[:2]) < scenario.planner.goal_tolerance_xy + 1e-6
    kinds = [s.kind for s in plan.segments]
    if case == "case1":
        assert kinds == ["straight"]
    if case == "case3":
        assert "left" in kinds and "right" in kinds


def test_start_at_the_goal_is_a_clear_planning_error(tmp_path: Path) -> None:
    # the mission needs at least one segment: an empty plan used to crash it with an IndexError
    scenario = load_scenario(ROOT / "scenarios" / "case1.toml")
    at_goal = dataclasses.replace(
        scenario, object=dataclasses.replace(scenario.object, goal=scenario.object.start)
    )
    with pytest.raises(PlanningError) as err:
        make_plan(at_goal)
    assert err.value.reason == "at_goal"
    toml = tmp_path / "at_goal.toml"
    toml.write_text('name = "g"\n[object]\nstart = [1.0, 0.0, 0.0]\ngoal = [1.0, 0.0, 0.0]\n')
    proc = carpush("plan", str(toml), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2 and "at_goal" in proc.stderr, proc.stderr
    assert not (tmp_path / "out" / "plan.json").exists()


def test_core_imports_neither_mujoco_nor_zenoh() -> None:
    code = (
        "import sys, carpush_common.planning.pipeline, carpush_common.planning.plan, carpush_common.config;"
        "bad = [m for m in ('mujoco', 'zenoh') if m in sys.modules]; print(bad); sys.exit(bool(bad))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.e2e  # seconds each on 2 cores: `carpush` subprocesses that plan (docs/testing.md)
@pytest.mark.parametrize("case", ["obstacles", "three_cars", "four_cars"])
def test_obstacle_and_larger_team_scenarios_plan(case: str, tmp_path: Path) -> None:
    proc = carpush("plan", str(ROOT / "scenarios" / f"{case}.toml"), "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    scenario = load_scenario(ROOT / "scenarios" / f"{case}.toml")
    data = json.loads((tmp_path / "plan.json").read_text())
    half_face = scenario.object.size[1] / 2
    half_bumper = scenario.robots.car.bumper_width / 2
    for seg in data["segments"]:
        contacts = seg["contacts"]
        assert sorted(c["robot"] for c in contacts) == list(range(scenario.robots.count))
        ys = sorted(c["point"][1] for c in contacts)
        assert all(abs(y) <= half_face - half_bumper + 1e-9 for y in ys)
        assert all(b - a >= 2 * half_bumper for a, b in itertools.pairwise(ys))
        for c in contacts:
            assert 0.0 <= c["f_normal"] <= scenario.robots.max_push_force + 1e-6
            assert abs(c["f_tangent"]) <= scenario.robots.mu_contact * c["f_normal"] + 1e-6
        # The contact forces add up to the segment's limit-surface wrench.
        fx = sum(c["normal"][0] * c["f_normal"] - c["normal"][1] * c["f_tangent"] for c in contacts)
        fy = sum(c["normal"][1] * c["f_normal"] + c["normal"][0] * c["f_tangent"] for c in contacts)
        assert math.isclose(fx, seg["wrench"][0], abs_tol=1e-4)
        assert math.isclose(fy, seg["wrench"][1], abs_tol=1e-4)
