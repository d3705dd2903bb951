"""The in-process accuracy bench (benchmarks/bench_accuracy.py) as issue 20's tables use it: the
fleet's motion capture in the loop, and a csv that resumes where it stopped."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks import bench_accuracy, inprocess
from carpush_common.config import load_scenario, sensing_preset
from carpush_common.mission.metrics import goal_error

CASE1 = Path(__file__).resolve().parents[2] / "scenarios" / "case1.toml"


def test_an_in_process_trial_with_motion_capture_drives_on_measured_poses_to_the_goal() -> None:
    torch.set_num_threads(1)
    exact = inprocess.run_trial(CASE1, 0, feedback=True)
    mocap = inprocess.run_trial(CASE1, 0, feedback=True, sensing=sensing_preset("mocap"))
    goal = load_scenario(CASE1).object.goal
    assert mocap.mission.state == "done"
    assert goal_error(mocap.final_object_pose, goal).distance_m < 0.02
    # the cars filtered measurements, so they did not drive exactly as on the exact poses
    assert not np.allclose(mocap.final_object_pose, exact.final_object_pose, atol=1e-6)
    assert mocap.mission.params.object_latency == pytest.approx(0.01 + 0.5 / 100.0)


def test_the_csv_resumes_a_run_and_skips_the_trials_it_holds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv = tmp_path / "rows.csv"
    args = ["--scenarios", str(CASE1), "--headroom", "0.1", "--seeds", "1", "--csv", str(csv)]
    assert bench_accuracy.main(args) == 0
    first = bench_accuracy.read_rows(csv)
    assert len(first) == 1 and first[0]["state"] == "done" and first[0]["sensing"] == "exact"
    capsys.readouterr()
    assert bench_accuracy.main(args) == 0
    assert "0 trials to run, 1 already in" in capsys.readouterr().out
    assert len(bench_accuracy.read_rows(csv)) == 1
    # another variant of the same trial is not the same trial
    assert bench_accuracy.main([*args, "--sensing", "mocap"]) == 0
    rows = bench_accuracy.read_rows(csv)
    assert [r["sensing"] for r in rows] == ["exact", "mocap"]
