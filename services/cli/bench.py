"""carpush bench --out DIR: the paper's experiment (Table I) in one command, at any scale.

Runs --trials trials of each case (default: the paper's four cases, 100 trials each) on fleets
kept alive across the trials they run, and writes DIR/table.md and DIR/table.csv in the layout
of the paper's Table I (mean error, standard error, path length) with the paper's figures
beside ours, the settings used, and figures: DIR/paths.png (planned and driven paths of every
case, like the paper's Fig. 6) and DIR/errors.png (error distributions).

Resumable: every finished trial is kept in DIR/cells/CELL/trials/seed-N.json, and a second call
with the same settings runs only the trials still missing (more --trials or --cases extend it).

A sweep is one call: --grid KEY=V1,V2 (repeatable) runs every case at every combination, e.g.
--grid object.mass=1.0,1.5,2.0 --grid object.mu_ground=0.3,0.4; KEY is a scenario field
(section.field, as in the scenario TOML) or one of the fleet settings "feedback" or "sensing".

--executor ray spreads the fleets over a Ray cluster (--address ADDR, default a local instance).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import importlib.util
import itertools
import json
import math
import os
import re
import sys
import threading
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from carpush_common import __version__
from carpush_common.config import Scenario, load_scenario, scenario_from_dict
from carpush_common.errors import CarpushError
from carpush_common.mission.trial import TrialResult
from services import report, transport
from services.cli.run import (
    EXIT_BAD_INPUT,
    EXIT_ERROR,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_TRIALS_FAILED,
    InterruptFlag,
    fleet_options,
    sensing_of,
)
from services.executors import FleetSpec, LocalExecutor, RayExecutor, TrialOutcome
from services.flags import add_fleet_args
from services.launcher import FleetOptions

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"

# The paper's Table I (100 trials per case): mean error (m), standard error (m), path length (m).
PAPER_TABLE_I: dict[str, tuple[float, float, float]] = {
    "case1": (0.004, 0.0016, 4.0),
    "case2": (-0.057, 0.009, 3.92),
    "case3": (0.129, 0.0045, 9.84),
    "case4": (-0.086, 0.0039, 7.84),
}
FLEET_KEYS = ("feedback", "sensing")
SETTINGS_THAT_MUST_MATCH = ("mode", "noise", "samples", "seed", "grid_keys")


@dataclass(frozen=True)
class Cell:
    """One row of the table: a case at one point of the grid."""

    case: str
    scenario_toml: str
    scenario: Scenario
    point: tuple[tuple[str, str], ...]  # (key, value text) of the grid, in --grid order
    options: FleetOptions

    @property
    def id(self) -> str:
        parts = [self.case] + [f"{k}={v}" for k, v in self.point]
        return re.sub(r"[^A-Za-z0-9_.=+-]", "_", "-".join(parts))


@dataclass(frozen=True)
class BenchOptions:
    cases: tuple[Path, ...]
    out: Path
    trials: int = 100
    seed: int = 0
    jobs: int = 1
    fleet: FleetOptions = field(default_factory=FleetOptions)
    grid: tuple[tuple[str, tuple[str, ...]], ...] = ()
    executor: str = "local"
    address: str | None = None
    record: bool = False

    def __post_init__(self) -> None:
        if self.trials < 1 or self.jobs < 1:
            raise CarpushError("--trials and --jobs must be >= 1")
        if self.executor not in ("local", "ray"):
            raise CarpushError(f"--executor must be local or ray, got {self.executor!r}")
        if self.address is not None and self.executor != "ray":
            raise CarpushError("--address needs --executor ray")
        if self.executor == "ray" and importlib.util.find_spec("ray") is None:
            raise CarpushError(
                "--executor ray needs Ray, an optional extra: .venv/bin/pip install -e '.[ray]'"
            )
        if (
            self.executor == "ray"
            and (self.address or "").startswith("ray://")
            and importlib.util.find_spec("grpc") is None
        ):
            raise CarpushError(
                "--address ray://... connects through the Ray Client, which needs grpcio: "
                ".venv/bin/pip install -e '.[ray]' (the extra brings ray[client])"
            )

    @property
    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.trials)]


# ------------------------------------------------------------------------------------------------
# options


def bench_cases(cases: str | None, folder: Path | None) -> tuple[Path, ...]:
    """The scenario files of ``--cases`` (default 1,2,3,4 without ``--scenarios``) and every
    ``*.toml`` of the ``--scenarios`` folder, in name order; CarpushError for an empty folder."""
    text = cases if cases is not None else ("" if folder is not None else "1,2,3,4")
    out = [case_path(c) for c in text.split(",") if c.strip()]
    if folder is not None:
        found = sorted(folder.glob("*.toml"))
        if not found:
            raise CarpushError(f"--scenarios {folder}: no scenario files (*.toml) there")
        out += found
    if not out:
        raise CarpushError("no case to run: give --cases or --scenarios")
    return tuple(out)


def case_path(text: str) -> Path:
    """``1`` -> the bundled scenarios/case1.toml; ``obstacles`` -> scenarios/obstacles.toml;
    anything else is a path to a scenario file."""
    text = text.strip()
    if text.isdigit():
        return SCENARIOS / f"case{text}.toml"
    if (SCENARIOS / f"{text}.toml").is_file():
        return SCENARIOS / f"{text}.toml"
    return Path(text)


def parse_grid(items: Sequence[str]) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """``["object.mass=1,2", "sensing=a,b"]`` -> ``(("object.mass", ("1", "2")), ...)``."""
    grid: list[tuple[str, tuple[str, ...]]] = []
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        vals = tuple(v.strip() for v in values.split(",") if v.strip())
        if not sep or not key or not vals:
            raise CarpushError(f"--grid {item!r}: expected KEY=V1,V2,...")
        if key not in FLEET_KEYS and key.count(".") != 1:
            raise CarpushError(
                f"--grid {item!r}: KEY is a scenario field section.field (e.g. object.mass) "
                f"or one of {', '.join(FLEET_KEYS)}"
            )
        if key in dict(grid):
            raise CarpushError(f"--grid: {key} given twice")
        grid.append((key, vals))
    return tuple(grid)


def _toml_value(text: str) -> Any:
    """A grid value as TOML would read it (number, boolean, string or array)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _bool(key: str, text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise CarpushError(f"--grid {key}: expected true or false, got {text!r}")


def make_cells(opts: BenchOptions) -> list[Cell]:
    """Every case at every grid point, each scenario checked (loaded and planned) up front."""
    from carpush_common.planning.pipeline import make_plan
    from services.cli.config import dump_toml

    keys = [k for k, _ in opts.grid]
    cells = []
    for path in opts.cases:
        try:
            base = tomllib.loads(path.read_text())
        except OSError as err:
            raise CarpushError(f"{path}: cannot read: {err.strerror}") from None
        except tomllib.TOMLDecodeError as err:
            raise CarpushError(f"{path}: not valid TOML: {err}") from None
        for values in itertools.product(*(v for _, v in opts.grid)):
            data = json.loads(json.dumps(base))  # a deep copy of plain TOML data
            options = opts.fleet
            for key, text in zip(keys, values, strict=True):
                if key == "feedback":
                    options = options.replace(feedback=_bool(key, text))
                elif key == "sensing":
                    options = options.replace(sensing=text)
                else:
                    section, name = key.split(".")
                    table = data.setdefault(section, {})
                    if not isinstance(table, dict):
                        raise CarpushError(f"--grid {key}: {section} is not a table")
                    table[name] = _toml_value(text)
            try:
                scenario = scenario_from_dict(data)
                make_plan(scenario)
            except CarpushError as err:
                where = ", ".join(f"{k}={v}" for k, v in zip(keys, values, strict=True))
                raise CarpushError(f"{path}{' at ' + where if where else ''}: {err}") from None
            cells.append(
                Cell(
                    case=scenario.name,
                    scenario_toml=dump_toml(data),
                    scenario=scenario,
                    point=tuple(zip(keys, values, strict=True)),
                    options=options,
                )
            )
    ids = [c.id for c in cells]
    if len(set(ids)) != len(ids):
        raise CarpushError("two cases have the same scenario name: give each its own name")
    return cells


def settings(opts: BenchOptions) -> dict[str, Any]:
    fo = opts.fleet
    return {
        "carpush": __version__,
        "mode": "realtime" if fo.realtime else "lockstep",
        "feedback": fo.feedback,
        "sensing": fo.sensing,
        "sensing_latency": fo.sensing_latency,
        "mismatch": fo.mismatch_record(),
        "drive_adapt": fo.drive_adapt,
        "success_tolerance": [fo.tolerance.position, fo.tolerance.heading],
        "noise": None if fo.noise is None else fo.noise.as_dict(),
        "samples": fo.samples,
        "seed": opts.seed,
        "trials": opts.trials,
        "cases": [report.shown_path(p) for p in opts.cases],
        # what each case's simulator measures with: the --sensing preset or the scenario's own
        "sensing_model": {
            p.stem: dataclasses.asdict(sensing_of(fo, load_scenario(p))) for p in opts.cases
        },
        "code": report.code_version(),
        "grid": {k: list(v) for k, v in opts.grid},
        "grid_keys": [k for k, _ in opts.grid],
        "jobs": opts.jobs,
        "executor": opts.executor,
    }


def check_settings(out: Path, new: dict[str, Any]) -> None:
    """Refuse to resume a bench folder whose trials were run with other settings."""
    path = out / "settings.json"
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return
    # runs written before the real-car flags: no actuation overrides, the learned drive
    if isinstance(old.get("mismatch"), dict):
        old["mismatch"].setdefault("actuation", {})
    old.setdefault("drive_adapt", True)
    keys = (*SETTINGS_THAT_MUST_MATCH, "feedback", "sensing", "sensing_latency", "mismatch")
    for key in (*keys, "drive_adapt"):
        if old.get(key) != new.get(key):
            raise CarpushError(
                f"{out} holds a bench run with {key} = {old.get(key)!r}, not {new.get(key)!r}: "
                "resume it with the same settings or choose another --out"
            )


# ------------------------------------------------------------------------------------------------
# trials on disk


def cell_dir(out: Path, cell: Cell) -> Path:
    return out / "cells" / cell.id


def load_done(out: Path, cell: Cell) -> dict[int, TrialResult]:
    """The trials of ``cell`` already in ``out`` by seed (a damaged file, or one that is not a
    trial result, counts as not run: its trial runs again)."""
    done: dict[int, TrialResult] = {}
    for p in sorted((cell_dir(out, cell) / "trials").glob("seed-*.json")):
        try:
            trial = TrialResult.from_dict(json.loads(p.read_text()))
        except (OSError, ValueError, msgspec.ValidationError):
            continue
        done[trial.seed] = trial
    return done


def save_trial(out: Path, cell: Cell, outcome: TrialOutcome) -> None:
    folder = cell_dir(out, cell)
    (folder / "trials").mkdir(parents=True, exist_ok=True)
    report.save_paths(folder / "paths", [outcome.record])
    report.write_json(folder / "trials" / f"seed-{outcome.seed}.json", outcome.result.to_dict())


# ------------------------------------------------------------------------------------------------
# the table


def table_rows(cells: list[Cell], trials: dict[str, list[TrialResult]]) -> list[dict[str, Any]]:
    rows = []
    for cell in cells:
        got = trials.get(cell.id, [])
        s = report.summarise(got)
        paper = PAPER_TABLE_I.get(cell.case)
        row: dict[str, Any] = {"case": cell.case}
        row.update({k: v for k, v in cell.point})
        row.update(
            {
                "trials": len(got),
                "success_rate": s["success_rate"],
                "mean_error_m": s["mean_error_m"],
                "std_error_m": s["std_error_m"],
                "mean_lateral_error_m": s["mean_lateral_error_m"],
                "sem_lateral_error_m": s["sem_lateral_error_m"],
                "mean_along_error_m": s["mean_along_error_m"],
                "mission_finished_rate": s["mission_finished_rate"],
                "path_length_m": s["mean_path_length_m"],
                "planned_length_m": (
                    sum(t.planned_path_length_m for t in got) / len(got) if got else None
                ),
                "paper_mean_error_m": paper[0] if paper else None,
                "paper_std_error_m": paper[1] if paper else None,
                "paper_path_length_m": paper[2] if paper else None,
            }
        )
        rows.append(row)
    return rows


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}" if math.isfinite(v) else str(v)
    return str(v)


def write_tables(out: Path, rows: list[dict[str, Any]], sett: dict[str, Any], wall: float) -> None:
    columns = list(rows[0]) if rows else []
    with (out / "table.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    grid_cols = sett["grid_keys"]
    # signed beside signed (the paper's figure is the lateral error), the distance apart
    head = ["case", *grid_cols, "trials", "success", "signed lateral (m)", "lateral s.e. (m)"]
    head += ["paper: signed error (m)", "paper: s.e. (m)", "along (m)"]
    head += ["distance to goal (m)", "distance s.e. (m)", "path length (m)", "paper: path length"]
    lines = [
        "# carpush bench: Table I",
        "",
        "Signed lateral: mean signed offset of the object's final centre left of the goal "
        "heading, the paper's sign convention, beside the paper's signed mean error (100 trials "
        "per case) and its standard error; along: mean signed offset along the goal heading; "
        "distance to goal: mean unsigned distance from the final centre to the goal's, with its "
        "standard error of the mean; success: finished within 0.05 m and 0.1 rad; path length: "
        "mean driven length of the object's centre.",
        "",
        "| " + " | ".join(head) + " |",
        "| " + " | ".join("---" for _ in head) + " |",
    ]
    for r in rows:
        cells = [r["case"], *(str(r[k]) for k in grid_cols), str(r["trials"])]
        cells += [
            _fmt(r["success_rate"], 2),
            _fmt(r["mean_lateral_error_m"]),
            _fmt(r["sem_lateral_error_m"]),
            _fmt(r["paper_mean_error_m"], 3),
            _fmt(r["paper_std_error_m"]),
            _fmt(r["mean_along_error_m"]),
            _fmt(r["mean_error_m"]),
            _fmt(r["std_error_m"]),
            _fmt(r["path_length_m"], 2),
            _fmt(r["paper_path_length_m"], 2),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    shown = {k: v for k, v in sett.items() if k != "grid_keys"}
    lines += [
        "",
        "## Settings",
        "",
        *(f"- {k}: {json.dumps(v)}" for k, v in shown.items()),
        f"- wall time of the last call: {wall:.0f} s",
        "",
        "Figures: paths.png (planned and driven paths), errors.png (error distributions).",
        "",
    ]
    (out / "table.md").write_text("\n".join(lines))


def draw_figures(out: Path, cells: list[Cell], trials: dict[str, list[TrialResult]]) -> None:
    """DIR/paths.png (one panel per cell: planned path, every driven path, start and goal) and
    DIR/errors.png (final and lateral errors of every trial, per cell)."""
    import numpy as np

    from services.figures import draw_arena, object_polygon, plt

    shown = [c for c in cells if trials.get(c.id)]
    if not shown:
        return
    ncol = min(2, len(shown))
    nrow = math.ceil(len(shown) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(6 * ncol, 4.5 * nrow), squeeze=False)
    for ax, cell in zip(axes.flat, shown, strict=False):
        sc = cell.scenario
        draw_arena(ax, sc)
        folder = cell_dir(out, cell) / "paths"
        planned_drawn = False
        for t in trials[cell.id]:
            p = folder / f"seed-{t.seed}.npz"
            if not p.is_file():
                continue
            with np.load(p) as z:
                if not planned_drawn and len(z["planned"]):
                    ax.plot(*z["planned"][:, :2].T, "--", color="0.35", lw=1.0, label="planned")
                    planned_drawn = True
                if len(z["object"]):  # over the plan: the driven paths are what is looked at
                    ax.plot(
                        z["object"][:, 1],
                        z["object"][:, 2],
                        color="tab:red",
                        lw=0.8,
                        alpha=0.5,
                        zorder=3,
                    )
        for pose, colour, label in (
            (sc.object.start, "tab:blue", "start"),
            (sc.object.goal, "tab:green", "goal"),
        ):
            ax.add_patch(
                plt.Polygon(
                    object_polygon(sc, pose), fill=False, ec=colour, lw=1.5, label=label, zorder=4
                )
            )
        ax.plot([], [], color="tab:red", lw=1, label=f"driven ({len(trials[cell.id])} trials)")
        ax.set_title(cell.id, fontsize=9)
        ax.legend(loc="best", fontsize=7)
    for ax in axes.flat[len(shown) :]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(out / "paths.png", dpi=110)
    plt.close(fig)

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(max(6.0, 1.2 * len(shown) + 3), 4))
    labels = [c.id for c in shown]
    err = [[t.final_error_m for t in trials[c.id]] for c in shown]
    lat = [[t.lateral_error_m for t in trials[c.id]] for c in shown]
    for ax, data, title in ((ax1, err, "final error (m)"), (ax2, lat, "lateral error (m, signed)")):
        ax.boxplot(data, tick_labels=labels, showfliers=False)
        for k, d in enumerate(data, start=1):
            jitter = np.random.default_rng(k).uniform(-0.15, 0.15, len(d))
            ax.scatter(k + jitter, d, s=6, alpha=0.5, color="tab:red")
        ax.set_title(title)
        ax.tick_params(axis="x", labelrotation=30, labelsize=7)
        ax.grid(alpha=0.3)
    for k, c in enumerate(shown, start=1):
        paper = PAPER_TABLE_I.get(c.case)
        if paper is not None and not c.point:
            ax2.plot([k - 0.3, k + 0.3], [paper[0]] * 2, color="tab:blue", lw=2)
    ax2.plot([], [], color="tab:blue", lw=2, label="paper's mean (signed)")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------
# running


class Bar:
    """A progress bar (tqdm) with trials done, failures so far and time left; silent when
    stderr is not a terminal."""

    def __init__(self, total: int, done: int) -> None:
        from tqdm import tqdm

        self.failures = 0
        self._bar = tqdm(total=total, initial=done, unit="trial", disable=None, dynamic_ncols=True)
        self._lock = threading.Lock()

    def update(self, cell: str, success: bool) -> None:
        with self._lock:
            self.failures += not success
            self._bar.set_postfix_str(f"{cell}, failed {self.failures}")
            self._bar.update(1)

    def close(self) -> None:
        self._bar.close()


def run_bench(opts: BenchOptions) -> int:
    t0 = time.monotonic()
    try:
        cells = make_cells(opts)
        report.ensure_writable(opts.out)
        sett = settings(opts)
        check_settings(opts.out, sett)
    except CarpushError as err:
        print(f"carpush bench: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    report.write_json(opts.out / "settings.json", sett)
    seeds = opts.seeds
    trials: dict[str, list[TrialResult]] = {c.id: [] for c in cells}
    pending: dict[str, list[int]] = {}
    for c in cells:
        done = load_done(opts.out, c)
        trials[c.id] = [done[s] for s in seeds if s in done]
        pending[c.id] = [s for s in seeds if s not in done]
    total = len(cells) * len(seeds)
    todo = sum(len(v) for v in pending.values())
    if todo < total:
        print(f"carpush bench: resuming {opts.out}: {total - todo} of {total} trials already there")
    errors: list[str] = []
    bar = Bar(total, total - todo)
    log_path = opts.out / "bench.log"
    executor = RayExecutor(opts.address) if opts.executor == "ray" else LocalExecutor()
    with InterruptFlag() as flag, log_path.open("a") as log, contextlib.closing(executor):
        for k, cell in enumerate(cells):
            if flag.stop.is_set() or not pending[cell.id]:
                continue
            folder = cell_dir(opts.out, cell)
            jobs = min(opts.jobs, len(pending[cell.id]))
            specs = [
                FleetSpec(
                    name=f"bench{os.getpid()}c{k}j{j}",
                    scenario_toml=cell.scenario_toml,
                    options=cell.options,
                    log_dir=folder / "logs" / f"job{j}",
                    record=folder / f"run-job{j}.mcap" if opts.record else None,
                    metadata={"scenario": cell.case, "scenario_toml": cell.scenario_toml},
                )
                for j in range(jobs)
            ]
            executor.errors.clear()
            got: dict[int, TrialResult] = {t.seed: t for t in trials[cell.id]}
            try:
                for outcome in executor.run(specs, pending[cell.id], flag.stop, lambda s, t: None):
                    save_trial(opts.out, cell, outcome)
                    got[outcome.seed] = outcome.result
                    r = outcome.result
                    log.write(
                        f"{time.strftime('%H:%M:%S')} {cell.id} seed {outcome.seed}: "
                        f"{'success' if r.success else 'FAILED ' + r.reason}, error "
                        f"{r.final_error_m:.4f} m, {r.wall_time_s:.1f} wall s\n"
                    )
                    log.flush()
                    bar.update(cell.id, r.success)
            except CarpushError as err:
                executor.errors.append(str(err))
            trials[cell.id] = [got[s] for s in seeds if s in got]
            errors += [f"{cell.id}: {e}" for e in executor.errors]
            if executor.errors:
                break
    bar.close()
    wall = time.monotonic() - t0
    rows = table_rows(cells, trials)
    write_tables(opts.out, rows, sett, wall)
    draw_figures(opts.out, cells, trials)
    done_n = sum(len(v) for v in trials.values())
    failed = sum(not t.success for v in trials.values() for t in v)
    print(
        f"carpush bench: {done_n}/{total} trials ({failed} failed) in {wall:.0f} s; wrote "
        f"{opts.out / 'table.md'}, {opts.out / 'table.csv'}, {opts.out / 'paths.png'}, "
        f"{opts.out / 'errors.png'}"
    )
    for e in errors:
        print(f"carpush bench: {e}", file=sys.stderr)
    if flag.interrupted:
        print(f"carpush bench: interrupted after {done_n} of {total} trials", file=sys.stderr)
        return EXIT_INTERRUPTED
    if errors or done_n < total:
        return EXIT_ERROR
    return EXIT_OK if failed == 0 else EXIT_TRIALS_FAILED


def parser() -> argparse.ArgumentParser:
    p = transport.cli_parser("carpush bench", __doc__, full=True)
    p.add_argument("--out", type=Path, required=True, help="bench folder (resumed if it exists)")
    p.add_argument(
        "--cases",
        default=None,
        help="comma-separated cases: a number N (scenarios/caseN.toml), a bundled scenario name "
        "or a scenario file (default: 1,2,3,4, or none with --scenarios)",
    )
    p.add_argument(
        "--scenarios",
        type=Path,
        default=None,
        metavar="DIR",
        help="also every scenario file (*.toml) in DIR as a case, e.g. generated ones "
        "(benchmarks/generate_scenarios.py)",
    )
    p.add_argument("--trials", type=int, default=100, help="trials per case and grid point")
    p.add_argument("--seed", type=int, default=0, help="first trial's seed")
    p.add_argument("--jobs", type=int, default=1, help="fleets run side by side")
    add_fleet_args(p)  # with --sensing, --sensing-latency, the mismatch and tolerance flags
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2",
        help="sweep KEY over these values (repeatable; every combination is run)",
    )
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="where fleets run")
    p.add_argument("--address", default=None, help="Ray cluster address (default: local instance)")
    p.add_argument(
        "--record",
        action="store_true",
        help="record each fleet's traffic (DIR/cells/*/run-job*.mcap)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        opts = BenchOptions(
            cases=bench_cases(args.cases, args.scenarios),
            out=args.out,
            trials=args.trials,
            seed=args.seed,
            jobs=args.jobs,
            fleet=fleet_options(args),
            grid=parse_grid(args.grid),
            executor=args.executor,
            address=args.address,
            record=args.record,
        )
        if not opts.cases:
            raise CarpushError("--cases is empty")
        if args.sensing is not None or any(k == "sensing" for k, _ in opts.grid):
            check_sensing_available()
    except CarpushError as err:
        print(f"carpush bench: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return run_bench(opts)


def check_sensing_available() -> None:
    """--sensing needs the simulator's sensing model (carpush_common.sim.sensing)."""
    try:
        import carpush_common.sim.sensing  # noqa: F401
    except ImportError:
        raise CarpushError(
            "--sensing: this version of carpush has no sensing model yet (carpush_common.sim.sensing)"
        ) from None


if __name__ == "__main__":
    sys.exit(main())
