"""Median planning time of the object motion planner.

Usage:
    python benchmarks/bench_planner.py [SCENARIO.toml ...] [--repeats N] [--r-min R]
        [--arena-seed S] [--no-arena]

Plans each given scenario file ``--repeats`` times and reports the median wall time, the number of
expansions and the path length, then does the same for a generated obstacle-rich 10 x 10 m arena
(seeded random boxes and circles; seeds whose arena has no path are skipped, reported, and the next
seed is tried). ``--r-min`` is the formation's turning radius r_min_object (m); without it the
radius comes from ``carpush_common.planning.mechanics.formation_radii`` for scenario files (1.8 m if that
is missing) and is 1.8 m for the generated arena.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np

from carpush_common.config import ObjectSpec, Obstacle, Scenario, load_scenario
from carpush_common.errors import PlanningError
from carpush_common.planning.planner import PathPlan, plan_object_path

DEFAULT_R = 1.8


def obstacle_arena(seed: int, n_boxes: int = 14, n_circles: int = 10) -> Scenario:
    """A 10 x 10 m arena with seeded random boxes and circles; start and goal areas kept free."""
    rng = np.random.default_rng(seed)
    start = (1.5, 1.5, math.pi / 4)
    goal = (8.5, 8.5, math.pi / 4)
    # room to leave the start and to reach the goal: the poses and 1.2 m ahead / behind them
    ahead = 1.2 * math.sqrt(0.5)
    keep_free = [
        (1.5, 1.5),
        (1.5 + ahead, 1.5 + ahead),
        (8.5, 8.5),
        (8.5 - ahead, 8.5 - ahead),
    ]
    obstacles: list[Obstacle] = []

    def far(x: float, y: float, r: float) -> bool:
        return all(math.hypot(x - fx, y - fy) > r + 0.9 for fx, fy in keep_free)

    while len([o for o in obstacles if o.kind == "box"]) < n_boxes:
        x, y = rng.uniform(0.5, 9.5, 2)
        sx, sy = rng.uniform(0.3, 1.2, 2)
        if far(x, y, 0.5 * math.hypot(sx, sy)):
            obstacles.append(
                Obstacle(
                    kind="box",
                    center=(float(x), float(y)),
                    size=(float(sx), float(sy)),
                    yaw=float(rng.uniform(-math.pi, math.pi)),
                )
            )
    while len([o for o in obstacles if o.kind == "circle"]) < n_circles:
        x, y = rng.uniform(0.5, 9.5, 2)
        r = float(rng.uniform(0.15, 0.5))
        if far(x, y, r):
            obstacles.append(Obstacle(kind="circle", center=(float(x), float(y)), radius=r))
    return Scenario(
        name=f"arena-seed{seed}",
        object=ObjectSpec(start=start, goal=goal),
        bounds=(0.0, 0.0, 10.0, 10.0),
        obstacles=tuple(obstacles),
    )


def radius_for(scenario: Scenario, fixed: float | None) -> float:
    if fixed is not None:
        return fixed
    try:
        from carpush_common.planning import mechanics

        fn: Callable[[Scenario], tuple[float, float]] | None = getattr(
            mechanics, "formation_radii", None
        )
        if fn is not None:
            return float(fn(scenario)[1])
    except ImportError:
        pass
    return DEFAULT_R


def bench(scenario: Scenario, radius: float, repeats: int) -> tuple[float, float, PathPlan]:
    """Median wall and CPU (process) time in s over ``repeats`` runs, and the last plan."""
    times, cpu = [], []
    plan = None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        plan = plan_object_path(scenario, radius)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    if plan is None:
        raise ValueError("repeats must be 1 or more")
    return statistics.median(times), statistics.median(cpu), plan


def report(name: str, median: float, cpu: float, plan: PathPlan) -> None:
    kinds = "".join(s.kind[0].upper() for s in plan.segments)
    print(
        f"{name:28s} median {median * 1e3:8.1f} ms (cpu {cpu * 1e3:7.1f} ms)  "
        f"expansions {plan.expansions:6d}  length {plan.length:6.2f} m  segments {kinds}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenarios", nargs="*", help="scenario TOML files")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--r-min", type=float, default=None, help="r_min_object (m)")
    ap.add_argument("--arena-seed", type=int, default=0)
    ap.add_argument("--no-arena", action="store_true")
    args = ap.parse_args(argv)

    total = 0.0
    failed = 0
    for path in args.scenarios:
        sc = load_scenario(path)
        r = radius_for(sc, args.r_min)
        try:
            median, cpu, plan = bench(sc, r, args.repeats)
        except PlanningError as err:
            print(f"{sc.name:28s} FAILED: {err}")
            failed += 1
            continue
        total += median
        report(f"{sc.name} (R={r:.3f})", median, cpu, plan)
    if args.scenarios:
        print(f"{'scenario files together':28s} median sum {total * 1e3:8.1f} ms")

    if not args.no_arena:
        seed = args.arena_seed
        for _ in range(20):
            sc = obstacle_arena(seed)
            r = args.r_min if args.r_min is not None else DEFAULT_R
            try:
                median, cpu, plan = bench(sc, r, args.repeats)
            except PlanningError as err:
                print(f"arena seed {seed}: no path ({err.reason}), trying seed {seed + 1}")
                seed += 1
                continue
            report(f"{sc.name} ({len(sc.obstacles)} obst.)", median, cpu, plan)
            break
        else:
            print("no solvable arena found in 20 seeds")
            return 1
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
