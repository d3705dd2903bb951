"""Planning for teams of 3 and 4 cars over random goals (issue 12): success rate within the time
limit and path lengths, for the paper's per-car bound pushing forwards only ("before") and for
the composite-contact bound with changes of face ("after"), and the two ideas alone.

    python benchmarks/bench_team_planner.py [--goals 200] [--seed 0] [--time-limit 2]

Setups (the issue's): 3 cars with a 1.2 x 0.12 m object of 2.5 kg in a 12 x 12 m obstacle-free
arena, and 4 cars with a 1.8 x 0.2 m object of 4 kg in a 16 x 16 m arena; the object starts at the
arena's centre heading +x. Goals are drawn uniformly over the arena and headings, and kept when the
formation's footprint fits there for at least one face (``planner.footprint_fits``). A goal counts
as planned when ``plan_object_path`` returns a path within ``--time-limit`` s (its own budget).
Path lengths are the object centre's, as ratios to the unbounded forward-only path (the per-car
bound's Dubins path without arena walls), median over the goals both variants planned. The time
of the changes of face (the planner's estimate) is printed as well.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import time

from carpush_common.config import ObjectSpec, PlannerParams, RobotsSpec, Scenario, StabilityMode
from carpush_common.errors import PlanningError
from carpush_common.planning.mechanics import team_radii
from carpush_common.planning.planner import plan_object_path, random_goals

SETUPS = {
    "3 cars, 1.2 m, 12 x 12 m": ((0.12, 1.2, 0.1), 2.5, 3, 6.0),
    "4 cars, 1.8 m, 16 x 16 m": ((0.2, 1.8, 0.1), 4.0, 4, 8.0),
}
VARIANTS: dict[str, tuple[StabilityMode, bool]] = {
    "before: per-car, forward only": ("per_car", False),
    "per-car, face changes": ("per_car", True),
    "composite, forward only": ("composite", False),
    "after: composite, face changes": ("composite", True),
}


def team_scenario(
    size: tuple[float, float, float], mass: float, count: int, half: float
) -> Scenario:
    return Scenario(
        name=f"{count}-cars",
        object=ObjectSpec(size=size, mass=mass, start=(0.0, 0.0, 0.0), goal=(0.0, 0.0, 0.0)),
        robots=RobotsSpec(count=count),
        bounds=(-half, -half, half, half),
    )


def plan_length(
    scenario: Scenario,
    goal: tuple[float, float, float],
    stability: StabilityMode,
    flips: bool,
    limit: float,
) -> tuple[float, float, int, float] | None:
    """(length m, plan time s, face changes, their estimated time s), or None when not planned."""
    planner = dataclasses.replace(
        scenario.planner, stability=stability, face_changes=flips, time_limit=limit
    )
    s = dataclasses.replace(
        scenario, object=dataclasses.replace(scenario.object, goal=goal), planner=planner
    )
    radius = team_radii(s).r_min_object
    t0 = time.perf_counter()
    try:
        path = plan_object_path(s, radius)
    except PlanningError:
        return None
    dt = time.perf_counter() - t0
    return (
        path.length,
        dt,
        len(path.face_changes),
        sum(f.estimated_duration for f in path.face_changes),
    )


def unbounded_length(scenario: Scenario, goal: tuple[float, float, float]) -> float:
    """The per-car bound's forward-only path without walls (the obstacle-free Dubins path)."""
    big = dataclasses.replace(
        scenario,
        bounds=(-1e3, -1e3, 1e3, 1e3),
        object=dataclasses.replace(scenario.object, goal=goal),
        planner=PlannerParams(stability="per_car", face_changes=False),
    )
    return plan_object_path(big, team_radii(big).r_min_object).length


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--goals", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=2.0)
    args = ap.parse_args(argv)
    for name, (size, mass, count, half) in SETUPS.items():
        scenario = team_scenario(size, mass, count, half)
        goals = random_goals(scenario, args.goals, args.seed)
        radii = team_radii(scenario)
        print(
            f"\n{name}: {len(goals)} goals, r_min_object per-car {radii.r_min_per_car:.2f} m, "
            f"composite {radii.r_min_composite:.2f} m",
            flush=True,
        )
        ref = [unbounded_length(scenario, g) for g in goals]
        results = {}
        for vname, (stability, flips) in VARIANTS.items():
            rows = []
            for i, g in enumerate(goals):
                rows.append(plan_length(scenario, g, stability, flips, args.time_limit))
                if (i + 1) % 50 == 0:
                    print(f"  {vname}: {i + 1}/{len(goals)}", file=sys.stderr, flush=True)
            results[vname] = rows
        print(
            "| variant | planned | median time | p95 time | median length / unbounded forward-only "
            "| goals with face changes | median face-change time |"
        )
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for vname, rows in results.items():
            ok = [r for r in rows if r is not None]
            times = sorted(r[1] for r in ok)
            ratios = [r[0] / u for r, u in zip(rows, ref, strict=True) if r is not None and u > 0]
            flipped = [r for r in ok if r[2] > 0]
            p95 = times[min(len(times) - 1, int(0.95 * len(times)))] if times else math.nan
            print(
                f"| {vname} | {len(ok)}/{len(rows)} ({100 * len(ok) / len(rows):.1f} %) | "
                f"{statistics.median(times) * 1e3 if times else math.nan:.0f} ms | {p95 * 1e3:.0f} ms | "
                f"{statistics.median(ratios) if ratios else math.nan:.2f} | {len(flipped)} | "
                f"{statistics.median([r[3] for r in flipped]) if flipped else 0.0:.1f} s |"
            )
        both = [
            (b[0], a[0], u)
            for b, a, u in zip(
                results["before: per-car, forward only"],
                results["after: composite, face changes"],
                ref,
                strict=True,
            )
            if a is not None and b is not None
        ]
        if both:
            print(
                f"goals planned both before and after: {len(both)}; median length after / before "
                f"{statistics.median(a / b for b, a, _ in both):.2f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
