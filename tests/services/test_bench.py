"""carpush bench: grid cells, the table, resuming (units here; the fleet runs are slow-marked)."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from carpush_common.errors import CarpushError
from carpush_common.mission.trial import TrialResult
from services.cli import bench
from services.executors import FleetSpec, RayExecutor
from services.launcher import FleetOptions
from tests.support import a_trial_result

ROOT = Path(__file__).resolve().parents[2]


def _opts(tmp_path: Path, **kw: object) -> bench.BenchOptions:
    base: dict[str, object] = {"cases": (bench.case_path("1"),), "out": tmp_path, "trials": 2}
    base.update(kw)
    return bench.BenchOptions(**base)  # type: ignore[arg-type]


def test_a_grid_makes_one_cell_per_combination_with_the_scenario_changed(tmp_path: Path) -> None:
    grid = bench.parse_grid(["object.mass=1.0,2.0", "feedback=false,true"])
    cells = bench.make_cells(
        _opts(tmp_path, cases=(bench.case_path("1"), bench.case_path("2")), grid=grid)
    )
    assert len(cells) == 8
    assert len({c.id for c in cells}) == 8
    masses = {(c.case, c.scenario.object.mass, c.options.feedback) for c in cells}
    assert ("case2", 2.0, True) in masses and ("case1", 1.0, False) in masses
    # the cell's scenario text is what its fleet loads
    heavy = next(c for c in cells if c.scenario.object.mass == 2.0)
    assert "mass = 2.0" in heavy.scenario_toml


@pytest.mark.parametrize(
    ("item", "message"),
    [("object.mass", "KEY=V1,V2"), ("mass=1,2", "section.field"), ("object.mass=", "KEY=V1")],
)
def test_a_malformed_grid_is_refused(item: str, message: str) -> None:
    with pytest.raises(CarpushError, match=message):
        bench.parse_grid([item])


def test_a_grid_value_the_scenario_rejects_names_the_cell(tmp_path: Path) -> None:
    with pytest.raises(CarpushError, match=r"object.mass=-1.*object.mass"):
        bench.make_cells(_opts(tmp_path, grid=bench.parse_grid(["object.mass=-1"])))


def test_the_ray_executor_without_ray_says_how_to_install_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a)
    )
    with pytest.raises(CarpushError, match=r"optional extra: .*pip install -e '\.\[ray\]'"):
        _opts(tmp_path, executor="ray")
    _opts(tmp_path)  # the local executor needs nothing more


def test_the_ray_client_address_without_grpc_says_how_to_install_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "grpc" else real(name, *a)
    )
    if real("ray") is None:
        pytest.skip("Ray is not installed here")
    with pytest.raises(CarpushError, match=r"Ray Client, which needs grpcio: .*'\.\[ray\]'"):
        _opts(tmp_path, executor="ray", address="ray://127.0.0.1:10001")
    _opts(tmp_path, executor="ray", address="auto")  # a driver on the head needs no client


def test_settings_are_complete_and_portable(tmp_path: Path) -> None:
    sett = bench.settings(_opts(tmp_path))
    assert sett["cases"] == ["scenarios/case1.toml"]  # no machine's absolute path
    assert sett["sensing"] is None  # no --sensing: the scenario's own sensing, written out
    assert sett["sensing_model"]["case1"]["preset"] == "mocap"
    assert sett["sensing_model"]["case1"]["rate"] > 0
    assert sett["code"]["carpush"] and len(sett["code"]["commit"] or "x" * 40) == 40
    json.dumps(sett)  # it is written as JSON


def test_resuming_with_other_settings_is_refused(tmp_path: Path) -> None:
    first = bench.settings(_opts(tmp_path))
    (tmp_path / "settings.json").write_text(json.dumps(first))
    bench.check_settings(tmp_path, bench.settings(_opts(tmp_path, trials=10)))  # more trials: ok
    other = bench.settings(_opts(tmp_path, fleet=FleetOptions(feedback=True)))
    with pytest.raises(CarpushError, match="feedback"):
        bench.check_settings(tmp_path, other)


def _trial(seed: int, err: float, lat: float, ok: bool = True) -> TrialResult:
    return a_trial_result(
        seed,
        ok,
        reason="" if ok else "goal_missed",
        final_error_m=err,
        lateral_error_m=lat,
        wall_time_s=1.0,
    )


def test_table_has_table_i_columns_and_the_papers_figures(tmp_path: Path) -> None:
    cells = bench.make_cells(_opts(tmp_path))
    trials = {cells[0].id: [_trial(0, 0.01, -0.01), _trial(1, 0.03, 0.02, ok=False)]}
    rows = bench.table_rows(cells, trials)
    bench.write_tables(tmp_path, rows, bench.settings(_opts(tmp_path)), wall=12.0)
    md = (tmp_path / "table.md").read_text()
    # the signed lateral beside the paper's signed figure; the unsigned distance apart
    assert "| case | trials | success | signed lateral (m) | lateral s.e. (m) | paper: signed" in md
    assert "| distance to goal (m) | distance s.e. (m) |" in md
    assert "| 0.0200 | 0.0100 | 4.00 |" in md  # distance: std error of the mean of 0.01, 0.03
    assert "0.004" in md and "0.0016" in md  # the paper's case 1 beside ours
    assert "## Settings" in md and '"noise"' not in md.split("## Settings")[0]
    (row,) = list(csv.DictReader((tmp_path / "table.csv").open()))
    assert row["case"] == "case1" and float(row["mean_error_m"]) == pytest.approx(0.02)
    assert float(row["paper_path_length_m"]) == pytest.approx(4.0)


def test_damaged_trial_files_count_as_not_run(tmp_path: Path) -> None:
    (cell,) = bench.make_cells(_opts(tmp_path))
    folder = bench.cell_dir(tmp_path, cell) / "trials"
    folder.mkdir(parents=True)
    (folder / "seed-0.json").write_text(json.dumps(_trial(0, 0.01, 0.0).to_dict()))
    (folder / "seed-1.json").write_text('{"seed": 1, "succ')  # cut short
    (folder / "seed-2.json").write_text('{"seed": 2, "success": true}')  # not a trial result
    done = bench.load_done(tmp_path, cell)
    assert sorted(done) == [0] and done[0] == _trial(0, 0.01, 0.0)


# these tests are about the bench, not the safety margins: two lockstep fleets side by side on
# 2 loaded cores once lapsed the 0.8 s lockstep lease (a trial stopped safely, 3.3 m off); wider
# margins, as benchmarks/robustness.py uses (lockstep results do not depend on wall time)
BENCH_SAFETY = "lease_timeout_lockstep=2.0,lost_after_lockstep=2.0"


def _bench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", "bench", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "PYTHONPATH": str(ROOT), "CARPUSH_SAFETY": BENCH_SAFETY},
    )


@pytest.mark.slow
def test_bench_runs_a_grid_and_resumes_without_rerunning(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    common = [
        "--cases",
        "1",
        "--grid",
        "object.mass=1.5,2.0",
        "--out",
        str(out),
        "--samples",
        "128",
    ]
    first = _bench(*common, "--trials", "1")
    assert first.returncode in (0, 3), first.stdout + first.stderr
    assert "2/2 trials" in first.stdout
    assert "trial/s" not in first.stderr and "%|" not in first.stderr  # no bar off a terminal
    log_lines = (out / "bench.log").read_text().splitlines()
    assert len(log_lines) == 2
    second = _bench(*common, "--trials", "2")
    assert second.returncode in (0, 3), second.stdout + second.stderr
    assert "resuming" in second.stdout and "2 of 4 trials already there" in second.stdout
    lines = (out / "bench.log").read_text().splitlines()
    assert len(lines) == 4 and all("seed 1:" in line for line in lines[2:])  # only the new seed
    rows = list(csv.DictReader((out / "table.csv").open()))
    assert [(r["object.mass"], r["trials"]) for r in rows] == [("1.5", "2"), ("2.0", "2")]
    for name in ("table.md", "paths.png", "errors.png", "settings.json"):
        assert (out / name).stat().st_size > 0
    # a third call with other settings is refused, and changes nothing
    third = _bench(*common, "--trials", "2", "--feedback")
    assert third.returncode == 2 and "feedback" in third.stderr


@pytest.mark.slow
def test_bench_on_a_local_ray_instance(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    proc = _bench(
        *("--cases", "1,2", "--trials", "2", "--jobs", "2", "--executor", "ray"),
        *("--samples", "128", "--out", str(out)),
    )
    assert proc.returncode in (0, 3), proc.stdout + proc.stderr
    for case in ("case1", "case2"):  # two cells, one Ray instance
        trials = sorted((out / "cells" / case / "trials").glob("seed-*.json"))
        assert [p.name for p in trials] == ["seed-0.json", "seed-1.json"]
        results = [json.loads(p.read_text()) for p in trials]
        assert all(r["final_error_m"] < 0.2 for r in results)
        # two fleets, one per Ray actor: each left its own logs
        assert {p.name for p in (out / "cells" / case / "logs").iterdir()} == {"job0", "job1"}


@pytest.mark.slow
def test_a_ray_fleet_that_does_not_start_leaves_the_trials_to_the_others(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    scenario = bench.case_path("1").read_text()
    good = FleetSpec("raygood", scenario, FleetOptions(samples=128), tmp_path / "good")
    bad = FleetSpec("raybad", "object = [ not a scenario", FleetOptions(), tmp_path / "bad")
    ex = RayExecutor()
    try:
        outcomes = list(ex.run([good, bad], [0, 1], threading.Event(), lambda s, t: None))
    finally:
        ex.close()
    assert not ex.errors
    assert sorted(o.seed for o in outcomes) == [0, 1]
    assert {o.fleet for o in outcomes} == {"raygood"}
    assert all(o.result.final_error_m < 0.2 for o in outcomes)


def test_scenarios_from_a_folder_are_cases(tmp_path: Path) -> None:
    from carpush_common.scenario_gen import unseen_scenario
    from services.cli.config import dump_toml

    folder = tmp_path / "unseen"
    folder.mkdir()
    for seed in (0, 1):
        data, scenario = unseen_scenario(seed, 2)
        assert scenario.robots.count == 2 and "goal" in data["object"]
        (folder / f"{scenario.name}.toml").write_text(dump_toml(data))
    assert unseen_scenario(0, 2)[0] == unseen_scenario(0, 2)[0]  # seeded
    cases = bench.bench_cases(None, folder)  # without --cases: the folder alone
    assert [c.name for c in cases] == ["unseen-2cars-0.toml", "unseen-2cars-1.toml"]
    cells = bench.make_cells(_opts(tmp_path, cases=cases))
    assert {c.case for c in cells} == {"unseen-2cars-0", "unseen-2cars-1"}
    assert bench.bench_cases("1", folder)[0].name == "case1.toml"  # --cases first, then DIR
    assert len(bench.bench_cases(None, None)) == 4  # the paper's four
    (tmp_path / "empty").mkdir()
    with pytest.raises(CarpushError, match="no scenario files"):
        bench.bench_cases(None, tmp_path / "empty")
