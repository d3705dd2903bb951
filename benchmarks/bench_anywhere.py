"""The first positioning of a mission from wherever the cars are: CL-CBS from seeded starts 2-3 m
from the object (carpush_common.planning.starts) to the first leg's contact poses.

For each scenario and seed it plans the team's way in as the coordinator does
(``repositioning.plan_team_repositioning``: one car at a time for cars arriving from away) and,
with ``--joint``, as one joint CL-CBS problem of every car (``clcbs.plan_repositioning``, the
default search), and prints whether each found a plan, its planning time and its makespan.

    nice -n 5 .venv/bin/python benchmarks/bench_anywhere.py --scenarios case2,obstacles \
        --seeds 0-9 --joint
    nice -n 5 .venv/bin/python benchmarks/bench_anywhere.py --scenarios three_cars_turn \
        --seeds 0-11 --joint

Whole missions from such starts: ``carpush run SCENARIO.toml --out DIR --scatter 2,3 --trials N``.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from carpush_common.clcbs import RepositioningPlan, plan_repositioning
from carpush_common.config import load_scenario
from carpush_common.errors import ClcbsError
from carpush_common.mission.plan_legs import split_legs
from carpush_common.planning.pipeline import make_plan
from carpush_common.planning.repositioning import plan_team_repositioning
from carpush_common.planning.starts import scattered_car_starts

ROOT = Path(__file__).resolve().parents[1]


def _seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(v) for v in text.split(",")]


def _timed(plan: Callable[[], RepositioningPlan]) -> tuple[str, float, float | None]:
    t0 = time.monotonic()
    try:
        result = plan()
    except ClcbsError as err:
        return f"failed ({err.reason})", time.monotonic() - t0, None
    return "planned", time.monotonic() - t0, float(result.duration)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", default="case2,obstacles,three_cars_turn")
    p.add_argument("--seeds", default="0-4", help="e.g. 0-9 or 0,3,5")
    p.add_argument("--distance", default="2,3", help="MIN,MAX m from the object")
    p.add_argument("--time-limit", type=float, default=10.0, help="s per CL-CBS problem")
    p.add_argument("--joint", action="store_true", help="also plan every car in one problem")
    args = p.parse_args(argv)
    lo, hi = (float(v) for v in args.distance.split(","))
    print("| scenario | seed | cars | one at a time | s | makespan s | joint | s | makespan s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    totals: dict[str, list[int]] = {}
    for name in args.scenarios.split(","):
        scenario = load_scenario(ROOT / "scenarios" / f"{name}.toml")
        obj, size, car = scenario.object.start, scenario.object.size, scenario.robots.car
        leg = split_legs(make_plan(scenario))[0]
        goals = np.array(
            [c.car_pose(obj, car) for c in sorted(leg.contacts, key=lambda c: c.robot)]
        )
        for seed in _seeds(args.seeds):
            starts = scattered_car_starts(scenario, seed, (lo, hi))

            where = (obj, size, scenario.obstacles, scenario.bounds, starts, goals, car)
            team = functools.partial(plan_team_repositioning, *where, args.time_limit)
            joint = functools.partial(plan_repositioning, *where, time_limit=args.time_limit)
            rows = [_timed(team)] + ([_timed(joint)] if args.joint else [])
            count = totals.setdefault(name, [0, 0, 0])
            count[0] += 1
            count[1] += rows[0][0] == "planned"
            count[2] += len(rows) > 1 and rows[1][0] == "planned"
            cells = []
            for outcome, wall, makespan in rows:
                span = "" if makespan is None else f"{makespan:.1f}"
                cells += [outcome, f"{wall:.2f}", span]
            if not args.joint:
                cells += ["", "", ""]
            print(f"| {name} | {seed} | {len(goals)} | " + " | ".join(cells) + " |", flush=True)
    for name, (n, team_ok, joint_ok) in totals.items():
        joint_text = f", joint {joint_ok}/{n}" if args.joint else ""
        print(f"{name}: one at a time {team_ok}/{n}{joint_text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
