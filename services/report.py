r"""What ``carpush run`` writes: result.json (its trial entries are
:class:`carpush_common.mission.trial.TrialResult`\ s; the summary is made here), the per-trial
paths (DIR/paths/seed-N.npz) and the paths figure (DIR/paths.png)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from carpush_common import __version__
from carpush_common.config import Scenario
from carpush_common.errors import CarpushError
from carpush_common.mission import metrics
from carpush_common.mission.metrics import SuccessTolerance
from carpush_common.mission.trial import TrialRecord, TrialResult

# car colours: none of them the start (blue) or goal (green) outline
CAR_COLOURS = ("tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


def summarise(
    trials: Sequence[TrialResult], tolerance: SuccessTolerance | None = None
) -> dict[str, Any]:
    """result.json's ``summary`` over ``trials`` (``std_error_m``: standard error of the mean),
    with the signed goal-frame errors of ``carpush_common.mission.metrics`` beside the older fields."""
    tol = SuccessTolerance() if tolerance is None else tolerance
    outcomes = [
        metrics.TrialOutcome(
            metrics.GoalError(
                t.longitudinal_error_m, t.lateral_error_m, t.heading_error_rad, t.final_error_m
            ),
            t.mission_finished,
            t.success,
        )
        for t in trials
    ]
    signed = metrics.summarise(outcomes, tol).to_dict()
    apart = outcomes_apart(trials, outcomes, tol)
    n = len(trials)
    if n == 0:
        return {
            "success_rate": 0.0,
            "mean_error_m": None,
            "std_error_m": None,
            "mean_lateral_error_m": None,
            "mean_path_length_m": None,
            "trials": 0,
            **signed,
            **apart,
        }
    err = np.array([t.final_error_m for t in trials])
    lat = np.array([t.lateral_error_m for t in trials])
    length = np.array([t.path_length_m for t in trials])
    # one trial has no standard error (None in result.json, "n/a" on the console)
    sem = float(err.std(ddof=1) / math.sqrt(n)) if n > 1 else None
    lat_sem = float(lat.std(ddof=1) / math.sqrt(n)) if n > 1 else None
    planned = [t.planned_path_length_m for t in trials]
    return {
        "success_rate": float(np.mean([t.success for t in trials])),
        "mean_error_m": float(err.mean()),
        "std_error_m": sem,
        "mean_lateral_error_m": float(lat.mean()),
        "mean_path_length_m": float(length.mean()),
        "trials": n,
        "std_lateral_error_m": lat_sem,
        "mean_abs_heading_error_rad": float(np.mean([abs(t.heading_error_rad) for t in trials])),
        "mean_planned_path_length_m": float(np.mean(planned)) if planned else None,
        **signed,
        **apart,
    }


# the fields of a group of outcomes_apart: the signed means and standard errors over its trials
GROUP_FIELDS = (
    "mean_along_error_m",
    "sem_along_error_m",
    "mean_lateral_error_m",
    "sem_lateral_error_m",
    "mean_heading_error_rad",
    "sem_heading_error_rad",
    "mean_distance_m",
    "sem_distance_m",
)


def outcomes_apart(
    trials: Sequence[TrialResult],
    outcomes: Sequence[metrics.TrialOutcome],
    tolerance: SuccessTolerance,
) -> dict[str, Any]:
    """The summary's finished and failed missions apart (the means over all trials beside them
    mix the two): how many trials succeeded, finished ("done") and failed, the reasons of the
    trials that did not succeed by kind (the reason up to its first colon) with their counts, and
    the signed means over the ``finished`` missions and over the ``successful`` trials only."""
    finished = [o for o in outcomes if o.finished]
    successful = [o for o in outcomes if o.success]
    kinds: dict[str, int] = {}
    for t, o in zip(trials, outcomes, strict=True):
        if not o.success:
            kind = (t.reason or "unknown").split(":", 1)[0]
            kinds[kind] = kinds.get(kind, 0) + 1

    def group(subset: Sequence[metrics.TrialOutcome]) -> dict[str, Any]:
        means = metrics.summarise(subset, tolerance).to_dict()
        return {"trials": len(subset), **{k: means[k] for k in GROUP_FIELDS}}

    return {
        "successful_trials": len(successful),
        "finished_trials": len(finished),
        "failed_trials": len(outcomes) - len(finished),
        "failure_reasons": dict(sorted(kinds.items(), key=lambda kv: (-kv[1], kv[0]))),
        "finished": group(finished),
        "successful": group(successful),
    }


REPO_ROOT = Path(__file__).resolve().parents[1]


def code_version() -> dict[str, Any]:
    """Which code made a result: carpush's version, the git commit of its checkout and whether
    tracked files differed from it (both None outside a git checkout)."""
    commit: str | None = None
    dirty: bool | None = None
    try:
        head = subprocess.run(
            ["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        if head.returncode == 0:
            commit = head.stdout.strip()
            status = subprocess.run(
                ["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=10,
            )
            dirty = bool(status.stdout.strip()) if status.returncode == 0 else None
    except (OSError, subprocess.TimeoutExpired):
        pass
    return {"carpush": __version__, "commit": commit, "dirty": dirty}


def shown_path(path: Path) -> str:
    """``path`` relative to the repository when it lies inside it (a bundled scenario), as
    given otherwise: results name files the same on every machine."""
    try:
        return str(path.resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def ensure_writable(folder: Path) -> None:
    """Create ``folder`` and write a file in it, so that output that cannot be written fails
    before the work, not after; CarpushError with the reason otherwise."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".carpush-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise CarpushError(
            f"cannot write to output folder {folder}: {err.strerror or err}"
        ) from None


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON, whole or not at all (a temporary file, fsync'd, then a
    rename; on an error, OSError, the temporary file is removed and ``path`` is untouched)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w") as f:
            f.write(json.dumps(data, indent=2) + "\n")
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def save_paths(folder: Path, records: list[TrialRecord]) -> None:
    """DIR/paths/seed-<s>.npz per trial: ``object`` (K, 4) rows (t, x, y, theta), ``planned``
    (M, 3), ``car<i>`` (K, 3) rear-axle poses."""
    folder.mkdir(parents=True, exist_ok=True)
    for rec in records:
        np.savez_compressed(folder / f"seed-{rec.seed}.npz", **path_arrays(rec))  # type: ignore[arg-type]


def path_arrays(rec: TrialRecord) -> dict[str, np.ndarray]:
    arrays = {
        "object": np.array(rec.object_path, dtype=float).reshape(-1, 4),
        "planned": np.asarray(rec.planned_path, dtype=float).reshape(-1, 3),
    }
    for car, path in rec.car_paths.items():
        arrays[f"car{car}"] = np.array(path, dtype=float).reshape(-1, 3)
    return arrays


TRIALS_KEYED = 8  # trials named one by one (colour, seed, final error) in the paths legend


def draw_figure(
    scenario: Scenario | None, records: list[TrialRecord], path: Path, title: str | None = None
) -> None:
    """:func:`paths_figure` saved as a PNG to ``path``."""
    from services.figures import plt

    fig = paths_figure(scenario, records, title)
    fig.savefig(path, dpi=120, bbox_inches="tight")  # the legend beside the axes included
    plt.close(fig)


def paths_figure(
    scenario: Scenario | None, records: list[TrialRecord], title: str | None = None
) -> Any:
    """The planned object path and, per trial, the driven object path (one colour per trial),
    its final outline and the cars' rear-axle paths, over the arena; the view is cropped to
    what was driven. The box gives each trial's final error."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    from services.figures import GOAL_COLOR, START_COLOR, draw_arena, object_polygon, plt

    cmap = plt.get_cmap("autumn" if len(records) > 1 else "Reds_r")
    trial_colour = [cmap(0.75 * k / max(1, len(records) - 1)) for k in range(len(records))]
    points: list[np.ndarray] = []
    fig, ax = plt.subplots(figsize=(8, 6))
    handles: list[Any] = []
    if scenario is not None:
        draw_arena(ax, scenario)
        handles.append(Patch(fill=False, edgecolor="black", label="arena"))
        if scenario.obstacles:
            handles.append(Patch(color="0.55", label="obstacle"))
        for pose, outline, label in (
            (scenario.object.start, START_COLOR, "start"),
            (scenario.object.goal, GOAL_COLOR, "goal"),
        ):
            poly = object_polygon(scenario, pose)
            points.append(poly)
            ax.add_patch(Polygon(poly, fill=False, edgecolor=outline, lw=2, ls="--"))
            handles.append(Patch(fill=False, edgecolor=outline, lw=2, ls="--", label=label))
    else:
        ax.set_aspect("equal")
    planned = next((r.planned_path for r in records if len(r.planned_path)), None)
    if planned is not None:
        ax.plot(planned[:, 0], planned[:, 1], "k--", lw=1.5, zorder=4)
        points.append(np.asarray(planned)[:, :2])
        handles.append(Line2D([], [], color="k", ls="--", lw=1.5, label="planned object path"))
    for k, rec in enumerate(records):
        colour = trial_colour[k]
        for car, cp in sorted(rec.car_paths.items()):
            c = np.array(cp)
            ax.plot(c[:, 0], c[:, 1], lw=0.7, alpha=0.5, color=CAR_COLOURS[car % len(CAR_COLOURS)])
            points.append(c[:, :2])
        if not rec.object_path:
            continue
        op = np.array(rec.object_path)
        ax.plot(op[:, 1], op[:, 2], color=colour, lw=1.3, zorder=5)
        points.append(op[:, 1:3])
        final = tuple(op[-1, 1:4])
        if scenario is not None:
            ax.add_patch(Polygon(object_polygon(scenario, final), fill=False, ec=colour, lw=1))
            gx, gy, _ = scenario.object.goal
            err = math.hypot(final[0] - gx, final[1] - gy)
            if k < TRIALS_KEYED:  # each trial's colour keyed to its seed, with its final error
                handles.append(
                    Line2D(
                        [], [], color=colour, lw=1.3, label=f"seed {rec.seed}: error {err:.3f} m"
                    )
                )
    if records and (scenario is None or len(records) > TRIALS_KEYED):
        label = "driven object path, final outline"
        if len(records) > 1:
            label += f" ({len(records)} trials, one colour each)"
        handles.append(Line2D([], [], color=trial_colour[0], lw=1.3, label=label))
    cars = sorted({c for r in records for c in r.car_paths})
    for car in cars:
        handles.append(
            Line2D([], [], color=CAR_COLOURS[car % len(CAR_COLOURS)], lw=0.9, label=f"car {car}")
        )
    if points:
        allp = np.vstack(points)
        lo, hi = allp.min(axis=0) - 0.4, allp.max(axis=0) + 0.4
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        span = hi - lo
        fig.set_size_inches(10, float(np.clip(8 * span[1] / span[0], 3.5, 10)) + 0.8)
    name = scenario.name if scenario is not None else "run"
    ax.set_title(title or f"{name}: planned and driven paths ({len(records)} trials)")
    # beside the axes, never over the goal or a path; the trials' lines give their final errors
    ax.legend(
        handles=handles,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        fontsize=7,
    )
    fig.tight_layout()
    return fig


def write_run(
    out: Path, scenario: Scenario, result: dict[str, Any], records: list[TrialRecord]
) -> tuple[list[Path], list[str]]:
    """DIR/result.json, DIR/paths/seed-N.npz and (with any trial) DIR/paths.png: the paths
    written, and what could not be (a full disk, an I/O error: each part is tried on its own,
    result.json first, so that whatever still fits is written)."""
    wrote: list[Path] = []
    errors: list[str] = []

    def attempt(path: Path, write: Callable[[], None]) -> None:
        try:
            write()
            wrote.append(path)
        except OSError as err:
            errors.append(f"cannot write {path}: {err.strerror or err}")

    attempt(out / "result.json", lambda: write_json(out / "result.json", result))
    for rec in records:
        attempt(out / "paths" / f"seed-{rec.seed}.npz", partial(save_paths, out / "paths", [rec]))
    if records:
        attempt(out / "paths.png", lambda: draw_figure(scenario, records, out / "paths.png"))
    return wrote, errors
