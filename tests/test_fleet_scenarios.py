"""More than two cars and obstacle fields, end to end over Zenoh with object feedback."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from carpush_common.config import load_scenario

ROOT = Path(__file__).resolve().parents[1]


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
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "run", str(path), "--out", str(out), "--feedback"],
        capture_output=True,
        text=True,
        timeout=400,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (trial,) = json.loads((out / "result.json").read_text())["trials"]
    assert trial["success"] is True
    assert trial["final_error_m"] < 0.05
    assert math.dist(trial["final_object_pose"][:2], scenario.object.goal[:2]) == pytest.approx(
        trial["final_error_m"]
    )
    assert trial["sim_stats"]["missed_commands"] == 0
