"""Accuracy on scenarios nobody tuned for (issue 20), in process: planned path length against final
error for a few ``planner.turn_headroom`` values, on a folder of scenarios, with feedback, and
with imperfect cars, contacts and sensing (a lagging car, slippery bumpers, an unknown latency).

    python benchmarks/generate_scenarios.py --out runs/unseen --cars 2,3,4 --count 20
    nice -n 5 python -m benchmarks.bench_accuracy --scenarios runs/unseen --headroom 0,0.1,0.2 \\
        --seeds 2 --jobs 2 [--speed-scale 0.7] [--mu-contact-scale 0.5] [--csv runs/headroom.csv]

Each trial is benchmarks/inprocess.py's lockstep loop (the simulator with ``carpush run``'s
default trial noise for the seed, the coordinator's Mission with feedback and CL-CBS
positioning, one MPPI car agent per car) on the simulator's exact poses: no sensing model, so
this isolates the plan's radius. Printed per trial: the mission's end state, the planned length
(m, the object centre's) and the signed errors of the final object pose in the goal frame; then
per team size and headroom: planned length relative to headroom 0 on the same scenarios, mean
final distance, |mean lateral|, worst distance and success (within 5 cm and 0.1 rad, ``done``).
``--speed-scale K``: car 0 drives K of its commanded speed (a car that lags);
``--mu-contact-scale K``: the bumpers' friction in the simulator is K times the planner's
(``--mass-scale``, ``--mu-ground-scale``: the object's mass and floor friction);
``--object-delay S``: the mission sees the object's pose S s late, stamped with its sample time
(the fleet's ObjectState.pose_t) or, ``--unstamped``, not; it is told no latency either way.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from carpush_common.config import load_scenario
from carpush_common.errors import CarpushError
from carpush_common.mission.metrics import SuccessTolerance, goal_error

TOLERANCE = SuccessTolerance()


def trial(
    path: str,
    seed: int,
    headroom: float,
    speed_scale: float,
    mu_contact_scale: float,
    object_delay: float = 0.0,
    stamped: bool = True,
    mass_scale: float = 1.0,
    mu_ground_scale: float = 1.0,
    sensing: str = "exact",
) -> dict[str, object]:
    """One in-process feedback trial of the scenario at ``path`` planned with ``headroom``;
    ``sensing`` "exact" (the simulator's poses) or a preset of ``carpush_common.config``."""
    import torch

    from benchmarks import inprocess
    from carpush_common.config import sensing_preset

    torch.set_num_threads(1)
    scenario = load_scenario(Path(path))
    scale = tuple([speed_scale] + [1.0] * (scenario.robots.count - 1))
    row: dict[str, object] = {
        "scenario": scenario.name,
        "cars": scenario.robots.count,
        "seed": seed,
        "headroom": headroom,
        "speed_scale": speed_scale,
        "mu_contact_scale": mu_contact_scale,
        "mass_scale": mass_scale,
        "mu_ground_scale": mu_ground_scale,
        "object_delay": object_delay,
        "stamped": stamped,
        "sensing": sensing,
    }
    sim: dict[str, object] = {
        "mu_contact_scale": mu_contact_scale,
        "object_mass_scale": mass_scale,
        "mu_ground_scale": mu_ground_scale,
    }
    if speed_scale != 1.0:
        sim["speed_scale"] = scale
    try:
        r = inprocess.run_trial(
            Path(path),
            seed,
            feedback=True,
            planner_overrides={"turn_headroom": headroom},
            sim_overrides=sim,
            object_delay=object_delay,
            object_stamped=stamped,
            sensing=None if sensing == "exact" else sensing_preset(sensing),
        )
    except CarpushError as err:
        return row | {"state": "unplanned", "reason": str(err)}
    e = goal_error(r.final_object_pose, scenario.object.goal)
    return row | {
        "state": r.mission.state,
        "reason": r.mission.reason,
        "planned_m": r.plan.path_length,
        "r_plan_m": r.plan.r_min_object,
        "along_cm": e.along_m * 100,
        "lateral_cm": e.lateral_m * 100,
        "heading_mrad": e.heading_rad * 1000,
        "distance_cm": e.distance_m * 100,
        "success": r.mission.state == "done" and e.within(TOLERANCE),
        "max_slide_cm": r.mission.max_slide * 100,
        "regrasps": len(r.mission.regrasps),
        "wall_s": r.wall_s,
    }


def summary(rows: list[dict[str, object]]) -> list[str]:
    """Markdown rows: one per team size and headroom. Distances over every trial that ran, then
    over the successful ones; "done off the goal": missions that ended ``done`` outside the
    success tolerance (on the simulator's truth); "failures" counts the failed missions' reasons
    by kind (``slip``, ``off_goal``, ...)."""
    base = {
        (r["scenario"], r["seed"]): float(r["planned_m"])  # type: ignore[arg-type]
        for r in rows
        if r["headroom"] == 0.0 and "planned_m" in r
    }
    out = [
        "| cars | headroom | trials | planned length vs 0 | mean distance (cm) "
        "| mean lateral (cm) | worst (cm) | mean distance, successful (cm) | success "
        "| done off the goal | re-grasps | failures |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for cars in sorted({int(r["cars"]) for r in rows}):  # type: ignore[call-overload]
        for h in sorted({float(r["headroom"]) for r in rows}):  # type: ignore[arg-type]
            cell = [r for r in rows if r["cars"] == cars and r["headroom"] == h]
            ran = [r for r in cell if "distance_cm" in r]
            if not ran:
                continue
            ratio = [
                float(r["planned_m"]) / base[(r["scenario"], r["seed"])]  # type: ignore[arg-type]
                for r in ran
                if (r["scenario"], r["seed"]) in base
            ]
            dist = [float(r["distance_cm"]) for r in ran]  # type: ignore[arg-type]
            lat = [float(r["lateral_cm"]) for r in ran]  # type: ignore[arg-type]
            ok = sum(bool(r.get("success", False)) for r in cell)
            good = [float(r["distance_cm"]) for r in ran if r.get("success")]  # type: ignore[arg-type]
            off = sum(r["state"] == "done" and not r.get("success") for r in cell)
            regrasps = sum(int(r.get("regrasps", 0)) for r in ran)  # type: ignore[call-overload]
            kinds: dict[str, int] = {}
            for r in cell:
                if r["state"] != "done":
                    kind = str(r["reason"]).split(":")[0] or str(r["state"])
                    kinds[kind] = kinds.get(kind, 0) + 1
            failures = ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())) or "-"
            out.append(
                f"| {cars} | {h:.2f} | {len(cell)} | "
                f"{f'{statistics.mean(ratio):.3f}' if ratio else '-'} | "
                f"{statistics.mean(dist):.2f} | {statistics.mean(lat):+.2f} | {max(dist):.2f} | "
                f"{f'{statistics.mean(good):.2f}' if good else '-'} | {ok}/{len(cell)} | {off} | "
                f"{regrasps} | {failures} |"
            )
    return out


def read_rows(path: Path) -> list[dict[str, object]]:
    """The rows of a ``--csv`` file, numbers and flags as :func:`trial` gave them."""
    rows: list[dict[str, object]] = []
    with path.open(newline="") as f:
        for raw in csv.DictReader(f):
            row: dict[str, object] = {}
            for k, v in raw.items():
                if v == "" and k != "reason":
                    continue
                if v in ("True", "False"):
                    row[k] = v == "True"
                elif k in ("cars", "seed", "regrasps"):
                    row[k] = int(v)
                else:
                    try:
                        row[k] = float(v) if k not in ("scenario", "state", "reason") else v
                    except ValueError:
                        row[k] = v
            rows.append(row)
    return rows


_ROW_KEYS = (
    "scenario", "cars", "seed", "headroom", "speed_scale", "mu_contact_scale", "mass_scale",
    "mu_ground_scale", "object_delay", "stamped", "sensing", "state", "reason", "planned_m",
    "r_plan_m", "along_cm", "lateral_cm", "heading_mrad", "distance_cm", "success",
    "max_slide_cm", "regrasps", "wall_s",
)  # fmt: skip


def _key_of(
    name: str, seed: int, headroom: float, variant: tuple[object, ...]
) -> tuple[object, ...]:
    speed, mu_c, delay, stamped, mass, mu_g, sensing = (str(v) for v in variant)
    return (name, seed, float(headroom), float(speed), float(mu_c), float(delay), stamped,
            float(mass), float(mu_g), sensing)  # fmt: skip


def _key(row: dict[str, object]) -> tuple[object, ...]:
    """A row's trial: scenario, seed, headroom and the variant it ran (rows of an older csv
    without a sensing column ran on exact poses)."""
    v = (row["speed_scale"], row["mu_contact_scale"], row.get("object_delay", 0.0),
         row.get("stamped", True), row.get("mass_scale", 1.0), row.get("mu_ground_scale", 1.0),
         row.get("sensing", "exact"))  # fmt: skip
    return _key_of(str(row["scenario"]), int(row["seed"]), float(row["headroom"]), v)  # type: ignore[call-overload,arg-type]


def _append(path: Path, row: dict[str, object]) -> None:
    """Append ``row`` to the csv at ``path`` (its header first when new)."""
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=_ROW_KEYS, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--scenarios",
        type=Path,
        nargs="+",
        default=[],
        help="scenario TOML files, or folders of them",
    )
    ap.add_argument(
        "--sensing",
        default="exact",
        help="exact (the simulator's poses) or a sensing preset (mocap, vision)",
    )
    ap.add_argument("--headroom", default="0,0.1,0.2", help="planner.turn_headroom values")
    ap.add_argument("--seeds", type=int, default=2, help="trials per scenario (seeds 0..N-1)")
    ap.add_argument("--speed-scale", type=float, default=1.0, help="car 0's speed gain")
    ap.add_argument(
        "--mu-contact-scale", type=float, default=1.0, help="the simulator's bumper friction factor"
    )
    ap.add_argument("--mass-scale", type=float, default=1.0, help="the object's mass factor")
    ap.add_argument(
        "--mu-ground-scale", type=float, default=1.0, help="the object's floor friction factor"
    )
    ap.add_argument(
        "--object-delay",
        type=float,
        default=0.0,
        help="s the mission sees the object late (it assumes 0: a latency it is not told)",
    )
    ap.add_argument(
        "--unstamped", action="store_true", help="the late poses carry no sample time either"
    )
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument(
        "--from-csv",
        type=Path,
        default=None,
        help="print the summary of an earlier --csv, run nothing",
    )
    ap.add_argument(
        "--csv",
        type=Path,
        default=None,
        help="append every trial's row here as it ends; trials already in it are not run again",
    )
    args = ap.parse_args(argv)
    if args.from_csv is not None:
        print("\n".join(summary(read_rows(args.from_csv))))
        return 0
    files = [f for p in args.scenarios for f in (sorted(p.glob("*.toml")) if p.is_dir() else [p])]
    if not files:
        print(f"bench_accuracy: no scenario files in {args.scenarios}", file=sys.stderr)
        return 2
    headrooms = [float(v) for v in args.headroom.split(",")]
    variant = (
        args.speed_scale,
        args.mu_contact_scale,
        args.object_delay,
        not args.unstamped,
        args.mass_scale,
        args.mu_ground_scale,
        args.sensing,
    )
    rows = read_rows(args.csv) if args.csv is not None and args.csv.exists() else []
    done = {_key(r) for r in rows}
    jobs = [
        (str(f), s, h, *variant)
        for f in files
        for s in range(args.seeds)
        for h in headrooms
        if _key_of(load_scenario(f).name, s, h, variant) not in done
    ]
    print(f"bench_accuracy: {len(jobs)} trials to run, {len(rows)} already in {args.csv}")
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for row in pool.map(trial, *zip(*jobs, strict=True)) if jobs else ():
            rows.append(row)
            if args.csv is not None:
                _append(args.csv, row)
            shown = {k: (f"{v:.2f}" if isinstance(v, float) else v) for k, v in row.items()}
            print(
                " ".join(f"{k}={v}" for k, v in shown.items() if k != "reason"),
                row["reason"] or "",
                flush=True,
            )
    print("\n".join(summary(rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
