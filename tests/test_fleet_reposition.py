"""A mission whose contacts change between segments: the cars reposition with CL-CBS, over Zenoh."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from carpush_common.config import load_scenario
from carpush_common.geometry import (
    centered_rectangle,
    polygons_overlap,
    rectangle,
    transform_points,
)
from carpush_common.messages import (
    CarState,
    MissionStatus,
    ObjectState,
    SegmentReference,
    decode_any,
)
from carpush_common.pipeline import make_plan
from services.recorder import read_recording

# whole fleets (`carpush run`): the end-to-end tier
pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "reposition.toml"


def test_reposition_between_segments_succeeds_without_collisions(tmp_path: Path) -> None:
    scenario = load_scenario(SCENARIO)
    plan = make_plan(scenario)
    first, second = (tuple(c.point for c in s.contacts) for s in plan.segments)
    assert first != second, "the scenario must need a repositioning"

    out = tmp_path / "out"
    proc = subprocess.run(
        # open loop, this scenario ends 6-7 cm off its goal: success within 15 cm
        [
            sys.executable,
            "-m",
            "services.cli",
            "run",
            str(SCENARIO),
            "--out",
            str(out),
            "--success-tolerance",
            "0.15",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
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
    car = scenario.robots.car
    body = rectangle(
        -car.chassis_rear, car.bumper_front, -car.chassis_width / 2, car.chassis_width / 2
    )
    obj = centered_rectangle(scenario.object.size[0], scenario.object.size[1])
    t_start = min(float(m.times[0]) for m in moves)
    t_end = max(float(m.times[-1]) for m in moves)
    by_tick: dict[int, dict[int, tuple[float, float, float]]] = {}
    object_at: dict[int, tuple[float, float, float]] = {}
    for m in decoded:
        if isinstance(m, CarState) and t_start + 0.2 < m.t < t_end - 0.2:
            by_tick.setdefault(m.tick, {})[m.car] = m.pose
        elif isinstance(m, ObjectState):
            object_at[m.tick] = m.pose
    checked = 0
    for tick, poses in by_tick.items():
        if len(poses) != 2 or tick not in object_at:
            continue
        a, b = (transform_points(poses[i], body) for i in (0, 1))
        # Bumpers may touch the object: shrink the car bodies' fronts by 1 cm for that test.
        front_trimmed = rectangle(
            -car.chassis_rear,
            car.bumper_front - 0.01,
            -car.chassis_width / 2,
            car.chassis_width / 2,
        )
        o = transform_points(object_at[tick], obj)
        assert not polygons_overlap(a, b), f"cars overlap at tick {tick}"
        for i in (0, 1):
            assert not polygons_overlap(transform_points(poses[i], front_trimmed), o), (
                f"car {i} inside the object at tick {tick}"
            )
        checked += 1
    assert checked > 10
