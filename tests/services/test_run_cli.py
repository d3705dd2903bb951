"""`carpush run`, `render` and `config` on bad input: a clear message and exit 2 before any fleet
starts or anything is simulated (real processes, no fleet needed)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from carpush_common.config import load_scenario, scenario_from_dict
from tests.support import carpush

ROOT = Path(__file__).resolve().parents[2]
CASE1 = ROOT / "scenarios" / "case1.toml"

WALLED_GOAL = """name = "walled"
[object]
goal = [4.0, 0.0, 0.0]
[[obstacles]]
center = [4.0, 0.9]
size = [2.0, 0.3]
[[obstacles]]
center = [4.0, -0.9]
size = [2.0, 0.3]
[[obstacles]]
center = [3.1, 0.0]
size = [0.2, 1.5]
[[obstacles]]
center = [4.9, 0.0]
size = [0.2, 1.5]
"""
GOAL_IN_OBSTACLE = """name = "blocked"
[object]
goal = [4.0, 0.0, 0.0]
[[obstacles]]
center = [4.0, 0.0]
size = [0.6, 0.6]
"""


@pytest.mark.e2e  # seconds each on 2 cores: `carpush` subprocesses that plan (docs/testing.md)
@pytest.mark.parametrize(
    ("text", "reason"),
    [(GOAL_IN_OBSTACLE, "goal_in_collision"), (WALLED_GOAL, "unreachable")],
    ids=["goal-in-obstacle", "walled-in-goal"],
)
def test_run_checks_the_plan_before_starting_a_fleet(
    tmp_path: Path, text: str, reason: str
) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text(text)
    out = tmp_path / "out"
    run = carpush("run", str(scenario), "--out", str(out))
    plan = carpush("plan", str(scenario), "--out", str(tmp_path / "plan"))
    config = carpush("config", str(scenario))
    assert run.returncode == plan.returncode == config.returncode == 2, run.stderr
    assert reason in run.stderr and reason in plan.stderr and reason in config.stderr
    if reason == "goal_in_collision":  # inside the box: no advice about the clearance
        assert "overlaps an obstacle; move the goal" in run.stderr
        assert "clearance" not in run.stderr
    assert "Traceback" not in run.stderr
    assert not (out / "logs").exists()  # no fleet was started
    assert "starting" not in run.stdout


def test_a_bad_scenario_is_exit_2_for_plan_run_render_and_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from services.cli import config as config_cmd
    from services.cli import plan as plan_cmd
    from services.cli import render as render_push
    from services.cli import run

    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[robots]\ncount = 0\n')
    for main, args in (
        (plan_cmd.main, [str(bad), "--out", str(tmp_path / "p")]),
        (run.main, [str(bad), "--out", str(tmp_path / "r")]),
        (render_push.main, [str(bad), "--no-video"]),
        (config_cmd.main, [str(bad)]),
    ):
        assert main(args) == 2, main.__module__
        assert "robots.count" in capsys.readouterr().err, main.__module__


@pytest.mark.parametrize("where", ["below-a-file", "proc"])
def test_run_out_that_cannot_be_written_is_a_clear_error(tmp_path: Path, where: str) -> None:
    if where == "below-a-file":
        taken = tmp_path / "taken"
        taken.write_text("a file")
        out = taken / "sub"
    else:
        out = Path("/proc/carpush-test-out")
    proc = carpush("run", str(CASE1), "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    assert "cannot write to output folder" in proc.stderr and "Traceback" not in proc.stderr


def test_render_checks_its_output_before_simulating(tmp_path: Path) -> None:
    taken = tmp_path / "taken"
    taken.write_text("a file")
    proc = carpush("render", str(CASE1), "--out", str(taken / "push.mp4"))
    assert proc.returncode == 2, proc.stderr
    assert "cannot write" in proc.stderr and "Traceback" not in proc.stderr
    assert "simulated" not in proc.stdout  # failed before the push, not after it


def test_render_needs_a_scenario() -> None:
    proc = carpush("render", "--no-video")
    assert proc.returncode == 2
    assert "scenario is required" in proc.stderr


def test_config_prints_a_loadable_scenario_with_every_default(tmp_path: Path) -> None:
    source = ROOT / "scenarios" / "obstacles.toml"
    proc = carpush("config", str(source))
    assert proc.returncode == 0, proc.stderr
    data = tomllib.loads(proc.stdout)
    assert scenario_from_dict(data) == load_scenario(source)
    # defaults the file leaves out are there, and so are the other parameter sets, as comments
    assert data["robots"]["wheelbase"] == pytest.approx(0.29)
    assert data["sensing"]["preset"] == "mocap" and data["sensing"]["rate"] > 0  # the sensor too
    assert "heuristic_weight" in data["planner"] and "grid_step" in data["allocation"]
    for table in ("# [mppi]", "# [sim]", "# [mission]", "# [trial_noise]"):
        assert table in proc.stdout
