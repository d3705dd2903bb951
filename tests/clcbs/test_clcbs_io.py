"""Benchmark file formats, the validator on good and bad solutions (ours and reference-style),
car configuration files, and the two commands' exit codes (real subprocesses)."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from carpush_common.clcbs import (
    BENCHMARK,
    ClcbsSearchParams,
    car_config_from_dict,
    solve,
    validate_paths,
)
from carpush_common.clcbs.collision import Footprint, Obstacles, pose_clearance
from carpush_common.clcbs.formats import (
    instance_from_dict,
    schedule_from_dict,
    solution_to_text,
    theta_to_yaw,
    yaw_to_theta,
)
from carpush_common.clcbs.model import Instance
from carpush_common.clcbs.static_map import StaticMap
from carpush_common.clcbs.validate import reconstruct_motion
from carpush_common.errors import ScenarioError
from services.cli.clcbs import check_main, clcbs_main
from tests.support import carpush

ROOT = Path(__file__).resolve().parents[2]
FP = Footprint(2.0, 1.0, 2.0)
INSTANCE: dict[str, Any] = {  # the YAML instance format: nested plain data
    "agents": [
        {"start": [5, 10, 0], "name": "agent0", "goal": [25, 10, 0]},
        {"start": [25, 20, 3.14159265], "name": "agent1", "goal": [5, 20, 3.14159265]},
        {"start": [15, 3, -1.5707963], "name": "agent2", "goal": [15, 27, -1.5707963]},
    ],
    "map": {"dimensions": [30, 30], "obstacles": [[-1, -1], [10.0, 15.0]]},
}


def _write(tmp: Path, name: str, data: object) -> Path:
    p = tmp / name
    p.write_text(yaml.safe_dump(data))
    return p


def test_yaw_is_clockwise_positive_in_files() -> None:
    inst = instance_from_dict(INSTANCE, BENCHMARK)
    # file yaw -pi/2 points along +y: heading vector (cos(-yaw), sin(-yaw)) = (0, 1)
    th = inst.starts[2][2]
    assert (math.cos(th), math.sin(th)) == pytest.approx((0.0, 1.0), abs=1e-6)
    assert yaw_to_theta(theta_to_yaw(0.7)) == pytest.approx(0.7)
    assert 0.0 <= theta_to_yaw(0.7) < 2 * math.pi and theta_to_yaw(0.7) == pytest.approx(
        2 * math.pi - 0.7
    )
    assert inst.discs.shape == (2, 3) and inst.discs[1, 2] == BENCHMARK.obstacle_radius
    assert inst.bounds == (0.0, 0.0, 30.0, 30.0)


def test_solution_round_trips_through_the_file_format() -> None:
    inst = instance_from_dict(INSTANCE, BENCHMARK)
    sol = solve(inst, BENCHMARK, ClcbsSearchParams(time_limit=20))
    data = yaml.safe_load(solution_to_text(sol, inst, BENCHMARK))
    assert set(data["statistics"]) == {
        "cost",
        "makespan",
        "flowtime",
        "runtime",
        "lower_bound",
        "focal_weight",
        "high_level_expanded",
        "cpu_time",
    }
    stats = data["statistics"]
    assert (
        stats["lower_bound"] <= stats["cost"] <= stats["focal_weight"] * stats["lower_bound"] + 1e-6
    )
    assert data["statistics"]["cost"] == pytest.approx(sol.cost)
    poses, times, _ = schedule_from_dict(data, inst)
    for got, path in zip(poses, sol.paths, strict=True):
        assert len(got) == len(path.poses)
        for a, b in zip(got, path.poses, strict=True):
            assert a[:2] == pytest.approx(b[:2], abs=1e-12)
            assert math.remainder(a[2] - b[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    assert all(t == list(range(len(t))) for t in times)
    assert validate_paths(inst, BENCHMARK, poses, times) == []


def _reference_style(sol_text: str) -> dict:
    """Our solution printed the way the reference's C++ does: 6 significant digits."""
    data = yaml.safe_load(sol_text)
    for states in data["schedule"].values():
        for s in states:
            for k in ("x", "y", "yaw"):
                s[k] = float(f"{s[k]:.6g}")
    return data


def test_validator_accepts_reference_style_rounding_and_partial_steps() -> None:
    inst = instance_from_dict(INSTANCE, BENCHMARK)
    sol = solve(inst, BENCHMARK, ClcbsSearchParams(time_limit=20))
    data = _reference_style(solution_to_text(sol, inst, BENCHMARK))
    poses, times, _ = schedule_from_dict(data, inst)
    assert validate_paths(inst, BENCHMARK, poses, times) == []
    # the reference cuts an analytic segment into full steps and a shorter remainder
    start = (5.0, 10.0, 0.0)
    path = [start]
    for length in (2.118, 2.118, 0.764, *([2.118] * 7), 0.174):
        x, y, th = path[-1]
        path.append((x + length, y, th))
    assert path[-1][0] == pytest.approx(25.0)
    one = instance_from_dict({**INSTANCE, "agents": INSTANCE["agents"][:1]}, BENCHMARK)
    assert validate_paths(one, BENCHMARK, [path]) == []


def test_validator_reports_every_kind_of_violation() -> None:
    inst = instance_from_dict(INSTANCE, BENCHMARK)
    sol = solve(inst, BENCHMARK, ClcbsSearchParams(time_limit=20))
    good = [list(p.poses) for p in sol.paths]

    def kinds(paths: list) -> set[str]:
        return {v.kind for v in validate_paths(inst, BENCHMARK, paths)}

    jump = [list(p) for p in good]
    jump[0][2] = (jump[0][2][0] + 1.5, jump[0][2][1] + 0.7, jump[0][2][2])  # slides sideways
    assert "motion" in kinds(jump)
    late = [list(p) for p in good]
    late[1] = late[1][:-1]  # stops short of its goal
    assert "goal" in kinds(late)
    crash = [list(p) for p in good]
    crash[2] = [crash[0][0]] * 2  # sits on agent0's start: a collision (and wrong start/goal)
    ks = kinds(crash)
    assert {"collision", "start", "goal"} <= ks
    # a car that drives out of the map (its rear axle crosses x = 0 mid-step), and one that stops
    # just inside it
    edge = Instance(
        starts=((1.5, 10.0, math.pi), (1.5, 20.0, math.pi)),
        goals=((-0.5, 10.0, math.pi), (0.2, 20.0, math.pi)),
        bounds=(0.0, 0.0, 30.0, 30.0),
    )
    bad = validate_paths(edge, BENCHMARK, [[edge.starts[i], edge.goals[i]] for i in (0, 1)])
    assert [(v.agent, v.kind) for v in bad] == [("agent0", "bounds")]
    # one left turn whose listed poses both clear a disc that the body cuts mid-step (the
    # reference's step-only check passes such paths)
    start = (5.0, 10.0, 0.0)
    k = 1 / 3
    end_pose = (5.0 + math.sin(2.118 * k) / k, 10.0 + (1 - math.cos(2.118 * k)) / k, 2.118 * k)
    one = Instance(
        starts=(start,),
        goals=(end_pose,),
        bounds=(0.0, 0.0, 30.0, 30.0),
        discs=np.array([[8.15, 9.35, 0.8]]),
    )
    obs = Obstacles(one.discs, np.zeros((0, 5)))
    assert min(pose_clearance(FP, p, obs) for p in (start, end_pose)) > 0.02
    bad = validate_paths(one, BENCHMARK, [[start, end_pose]])
    assert [(v.kind, v.step) for v in bad] == [("obstacle", 1)]
    depth = float(bad[0].detail.split("penetrated ")[1].split(" m")[0])
    assert depth == pytest.approx(0.45, abs=5e-3)


def test_reconstruct_motion_inverts_arcs() -> None:
    for kappa, length in ((1 / 3, 2.118), (-1 / 3, -2.118), (0.0, -1.0), (1 / 3, 0.5)):
        th1 = 0.3 + kappa * length
        a = (1.0, 2.0, 0.3)
        b = (
            1.0 + (math.sin(th1) - math.sin(0.3)) / kappa
            if kappa
            else 1.0 + length * math.cos(0.3),
            2.0 - (math.cos(th1) - math.cos(0.3)) / kappa
            if kappa
            else 2.0 + length * math.sin(0.3),
            th1,
        )
        k, ll, slip = reconstruct_motion(a, b)
        assert (k, ll) == pytest.approx((kappa, length), abs=1e-9) and slip < 1e-9


def test_car_config_reads_our_fields_and_the_references_keys() -> None:
    ref = car_config_from_dict(
        {
            "r": 3,
            "deltat": 0.706,
            "LF": 2.0,
            "LB": 1.0,
            "carWidth": 2.0,
            "obsRadius": 0.8,
            "constraintWaitTime": 2,
            "mapResolution": 2.0,
        }
    )
    assert ref.step == pytest.approx(2.118) and ref.constraint_extra_steps == 2
    ours = car_config_from_dict({"turning_radius": 1.0, "step": 0.5, "allow_reverse": False})
    assert ours.turning_radius == 1.0 and not ours.allow_reverse
    with pytest.raises(ScenarioError, match="unknown"):
        car_config_from_dict({"wheels": 4})
    with pytest.raises(ScenarioError, match="turning_radius"):
        car_config_from_dict({"turning_radius": -1.0})
    with pytest.raises(ScenarioError, match="bounds_mode"):
        car_config_from_dict({"bounds_mode": "walls"})


def test_cli_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The real entry point once (``carpush clcbs``), then the same mains in process (each
    subprocess costs seconds of imports on a 2-core machine)."""
    inst = _write(tmp_path, "inst.yaml", INSTANCE)
    out = tmp_path / "sol.yaml"
    r = carpush("clcbs", str(inst), "-o", str(out), "--time-limit", "60")
    assert r.returncode == 0, r.stderr
    assert check_main([str(inst), str(out)]) == 0
    # tamper with the solution: the validator says why and exits 1
    data = yaml.safe_load(out.read_text())
    data["schedule"]["agent0"][1]["x"] += 1.0
    bad = _write(tmp_path, "bad.yaml", data)
    capsys.readouterr()
    assert check_main([str(inst), str(bad)]) == 1
    assert "agent0 step 1" in capsys.readouterr().out
    # a goal inside an obstacle: no solution (1), reported at once
    blocked = {**INSTANCE, "map": {"dimensions": [30, 30], "obstacles": [[25.5, 10.0]]}}
    argv = [str(_write(tmp_path, "b.yaml", blocked)), "-o", str(tmp_path / "x.yaml")]
    assert clcbs_main(argv) == 1
    assert "goal" in capsys.readouterr().err and not (tmp_path / "x.yaml").exists()
    # a solvable instance with no time to solve it: time limit (3)
    rng = np.random.default_rng(0)
    many = {
        "agents": [
            {
                "start": [3 + 5 * i, 3, -1.5707963],
                "name": f"agent{i}",
                "goal": [23 - 5 * i, 27, -1.5707963],
            }
            for i in range(5)
        ],
        "map": {
            "dimensions": [30, 30],
            "obstacles": [[float(x), float(y)] for x, y in rng.uniform(8, 22, (4, 2))],
        },
    }
    argv = [str(_write(tmp_path, "m.yaml", many)), "-o", str(tmp_path / "m_sol.yaml")]
    assert clcbs_main([*argv, "--time-limit", "0.01"]) == 3
    assert "time_limit" in capsys.readouterr().err
    # bad input
    assert clcbs_main([str(tmp_path / "missing.yaml"), "-o", str(out)]) == 2
    assert clcbs_main([str(inst)]) == 2  # -o is required


def test_cli_exit_codes_for_other_bounds_and_exhausted_searches(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sol.yaml"
    # another bound first (one high-level node, while the head-on pair needs more): 4
    head_on = {
        "agents": [
            {"start": [4, 15, 0], "name": "a", "goal": [26, 15, 0]},
            {"start": [26, 15, 3.1415927], "name": "b", "goal": [4, 15, 3.1415927]},
        ],
        "map": {"dimensions": [30, 30], "obstacles": [[-1, -1]]},
    }
    inst = _write(tmp_path, "h.yaml", head_on)
    assert clcbs_main([str(inst), "-o", str(out), "--max-nodes", "1"]) == 4
    assert "budget" in capsys.readouterr().err and not out.exists()
    # a car boxed in by a ring of discs with a gap it cannot turn into: the search runs out of
    # states (5), which is not claimed as a proof
    ring = [
        [15 + 4.5 * math.cos(a), 15 + 4.5 * math.sin(a)]
        for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)
    ][2:]
    boxed = {
        "agents": [{"start": [15, 15, 0], "name": "a", "goal": [25, 25, 0]}],
        "map": {"dimensions": [30, 30], "obstacles": ring},
    }
    assert clcbs_main([str(_write(tmp_path, "r.yaml", boxed)), "-o", str(out)]) == 5
    assert "not a proof" in capsys.readouterr().err and not out.exists()


def test_cli_unwritable_output_is_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    inst = _write(tmp_path, "inst.yaml", INSTANCE)
    out = tmp_path / "no-such-dir" / "sol.yaml"
    assert clcbs_main([str(inst), "-o", str(out), "--time-limit", "20"]) == 2
    assert "cannot write" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize(
    ("where", "mp"),
    [
        ("map.dimensions", {"dimensions": ["thirty", 30], "obstacles": []}),
        ("map.dimensions", {"dimensions": [float("inf"), 30], "obstacles": []}),
        ("map.obstacles[1]", {"dimensions": [30, 30], "obstacles": [[1, 1], [float("nan"), 2]]}),
        ("map.obstacles[0]", {"dimensions": [30, 30], "obstacles": [[None, 1]]}),
    ],
)
def test_instance_numbers_must_be_finite(where: str, mp: dict) -> None:
    with pytest.raises(ScenarioError, match=re.escape(where)):
        instance_from_dict({**INSTANCE, "map": mp}, BENCHMARK)


def test_schedule_numbers_must_be_finite() -> None:
    inst = instance_from_dict(INSTANCE, BENCHMARK)
    good = {"x": 5.0, "y": 10.0, "yaw": 0.0, "t": 0}
    for bad in ({**good, "x": float("nan")}, {**good, "yaw": "north"}, {**good, "t": None}):
        with pytest.raises(ScenarioError, match=re.escape("schedule.agent0[1]")):
            schedule_from_dict({"schedule": {"agent0": [good, bad]}}, inst)


def test_cli_map_too_large_for_the_grid_is_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    huge = {**INSTANCE, "map": {"dimensions": [100_000, 100_000], "obstacles": []}}
    inst = _write(tmp_path, "huge.yaml", huge)
    assert clcbs_main([str(inst), "-o", str(tmp_path / "s.yaml"), "--time-limit", "5"]) == 2
    assert "grid cells" in capsys.readouterr().err


def test_static_map_rejects_degenerate_bounds() -> None:
    for bounds in ((0.0, 0.0, 0.0, 5.0), (0.0, 0.0, float("nan"), 5.0)):
        with pytest.raises(ScenarioError, match="bounds"):
            StaticMap(BENCHMARK, ClcbsSearchParams(), bounds, np.zeros((0, 3)), np.zeros((0, 5)))


def test_check_refuses_a_nan_tolerance(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    inst = _write(tmp_path, "inst.yaml", INSTANCE)
    # far from every goal: invalid under any finite tolerance
    sol = {"schedule": {"agent0": [{"x": 5.0, "y": 10.0, "yaw": 0.0, "t": 0}]}}
    path = _write(tmp_path, "sol.yaml", sol)
    assert check_main([str(inst), str(path)]) == 1
    for flag in ("--tolerance", "--pose-tolerance"):
        assert check_main([str(inst), str(path), flag, "nan"]) == 2
        assert f"{flag} must be a finite number" in capsys.readouterr().err


def test_an_agent_outside_the_map_is_bad_input_for_both_commands(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    agents = [dict(INSTANCE["agents"][0]), *INSTANCE["agents"][1:]]
    agents[0]["goal"] = [35, 10, 0]  # the map is 30 x 30
    inst = _write(tmp_path, "outside.yaml", {**INSTANCE, "agents": agents})
    assert (
        clcbs_main([str(inst), "-o", str(tmp_path / "s.yaml")]) == 2
    )  # bad input, not "no solution" (1)
    err = capsys.readouterr().err
    assert "agents[0].goal" in err and "outside the map" in err
    solution = _write(tmp_path, "s.yaml", {"schedule": {}})
    assert check_main([str(inst), str(solution)]) == 2  # bad input, not "INVALID"
    assert "outside the map" in capsys.readouterr().err


def test_generated_instances_are_seeded_and_pass_the_solvability_checks() -> None:
    from carpush_common.clcbs.cbs import check_solvable
    from carpush_common.clcbs.generate import random_instance

    first = random_instance(7, 50, 50, 10, 25, BENCHMARK)
    assert first == random_instance(7, 50, 50, 10, 25, BENCHMARK)
    assert first != random_instance(8, 50, 50, 10, 25, BENCHMARK)
    for seed in range(5):
        data = random_instance(seed, 50, 50, 10, 25, BENCHMARK)
        assert len(data["agents"]) == 10 and len(data["map"]["obstacles"]) == 25
        check_solvable(instance_from_dict(data, BENCHMARK), BENCHMARK, ClcbsSearchParams())
    with pytest.raises(ScenarioError, match="no free pose"):
        random_instance(0, 12, 12, 40, 0, BENCHMARK)


def test_the_shipped_examples_are_the_generators_and_the_smallest_solves(tmp_path: Path) -> None:
    from carpush_common.clcbs.generate import random_instance

    shipped = sorted((ROOT / "scenarios" / "clcbs").glob("*.yaml"))
    assert len(shipped) >= 3
    for path in shipped:
        m = re.fullmatch(r"map(\d+)x(\d+)_agents(\d+)_obst(\d+)_seed(\d+)\.yaml", path.name)
        assert m, path.name
        w, h, n, k, seed = (int(g) for g in m.groups())
        assert yaml.safe_load(path.read_text()) == random_instance(seed, w, h, n, k, BENCHMARK)
    small = ROOT / "scenarios" / "clcbs" / "map50x50_agents5_obst10_seed1.yaml"
    assert clcbs_main([str(small), "-o", str(tmp_path / "s.yaml")]) == 0
    assert check_main([str(small), str(tmp_path / "s.yaml")]) == 0


def test_clcbs_generate_cli(tmp_path: Path) -> None:
    from services.cli.clcbs import generate_main

    out = tmp_path / "i.yaml"
    assert generate_main(["-o", str(out), "--size", "30,30", "--agents", "3", "--seed", "4"]) == 0
    assert len(yaml.safe_load(out.read_text())["agents"]) == 3
    assert generate_main(["-o", str(out), "--size", "30"]) == 2
