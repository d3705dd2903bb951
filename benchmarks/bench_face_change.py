"""Changes of face (issue 12): CL-CBS's repositioning of 2, 3 and 4 cars from the rear to the
front face of their object, against the lower bound the planner charges for it.

    python benchmarks/bench_face_change.py [--poses 10] [--seed 0] [--time-limit 30]

For each team (0.8 m bar, 1.2 m plank, 1.8 m beam; cars spread over the face, as the planner
assumes) and seeded random object poses in an obstacle-free room (12 x 12 m; the object at least
``face_change_room`` from the walls), ``repositioning.plan_team_repositioning`` plans the change
of face (one joint CL-CBS problem for 2 cars, waves for more). Printed: solved share, median
makespan (s), the bound (s, ``repositioning_time_bound``), their ratio (median, min, max; the
planner's default ``face_change_weight`` 1.3 should sit near it), median CL-CBS wall time (s),
and every plan's CL-CBS validator violations (must be 0).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import numpy as np

from carpush_common.clcbs import Instance, mushr_config, validate_paths
from carpush_common.clcbs.model import obstacles_to_arrays
from carpush_common.config import CarModel, Obstacle, PlannerParams
from carpush_common.errors import ClcbsError
from carpush_common.geometry import centered_rectangle, transform_points
from carpush_common.planning.mechanics import max_lateral_offset, spread_positions
from carpush_common.planning.plan import Contact
from carpush_common.planning.repositioning import (
    plan_team_repositioning,
    repositioning_time_bound,
    steps_of,
)

TEAMS = {2: (0.1, 0.8, 0.1), 3: (0.12, 1.2, 0.1), 4: (0.2, 1.8, 0.1)}
HALF = 6.0


def random_pose(rng: np.random.Generator, size, room: float) -> tuple[float, float, float]:
    while True:
        pose = (
            float(rng.uniform(-HALF, HALF)),
            float(rng.uniform(-HALF, HALF)),
            float(rng.uniform(-math.pi, math.pi)),
        )
        grown = centered_rectangle(size[0] + 2 * room, size[1] + 2 * room)
        corners = transform_points(pose, grown)
        if np.all(np.abs(corners) <= HALF - 0.05):
            return pose


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=30.0, help="wall s per CL-CBS problem")
    args = ap.parse_args(argv)
    car = CarModel()
    cfg = mushr_config(car)
    room = PlannerParams().face_change_room
    bounds = (-HALF, -HALF, HALF, HALF)
    print(
        "| cars | solved | median makespan (s) | bound (s) | makespan / bound (median, min-max) "
        "| median CL-CBS wall (s) | validator violations |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for count, size in TEAMS.items():
        rng = np.random.default_rng(args.seed)
        off = max_lateral_offset(size[1], car.bumper_width)
        lateral = spread_positions(size[1], count, car.bumper_width, off)
        spans, bounds_s, ratios, walls = [], [], [], []
        violations = 0
        for _ in range(args.poses):
            obj = random_pose(rng, size, room)
            rear = [
                Contact(i, (-size[0] / 2, float(y)), (1.0, 0.0), 0.0, 0.0)
                for i, y in enumerate(lateral)
            ]
            front = [
                Contact(i, (size[0] / 2, float(y)), (-1.0, 0.0), 0.0, 0.0)
                for i, y in enumerate(lateral)
            ]
            starts = np.array([c.car_pose(obj, car) for c in rear])
            goals = np.array([c.car_pose(obj, car) for c in front])
            bound = repositioning_time_bound(obj, size, starts, goals, car)
            t0 = time.perf_counter()
            try:
                plan = plan_team_repositioning(
                    obj, size, (), bounds, starts, goals, car, time_limit=args.time_limit
                )
            except ClcbsError as err:
                print(f"  {count} cars at {np.round(obj, 2)}: {err}", file=sys.stderr)
                continue
            walls.append(time.perf_counter() - t0)
            spans.append(plan.duration)
            bounds_s.append(bound)
            ratios.append(plan.duration / bound)
            discs, boxes = obstacles_to_arrays([Obstacle("box", obj[:2], size[:2], obj[2])])
            inst = Instance(
                starts=tuple(tuple(p) for p in starts),
                goals=tuple(tuple(p) for p in goals),
                bounds=bounds,
                discs=discs,
                boxes=boxes,
                touchable=np.array([True]),
            )
            violations += len(
                validate_paths(inst, cfg, [[tuple(p) for p in s] for s in steps_of(plan)])
            )
        if not spans:
            print(f"| {count} | 0/{args.poses} | | | | | |")
            continue
        print(
            f"| {count} | {len(spans)}/{args.poses} | {statistics.median(spans):.1f} | "
            f"{statistics.median(bounds_s):.1f} | {statistics.median(ratios):.2f} "
            f"({min(ratios):.2f}-{max(ratios):.2f}) | {statistics.median(walls):.2f} | "
            f"{violations} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
