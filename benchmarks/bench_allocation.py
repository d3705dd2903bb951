"""Median force-allocation time per twist for teams of 2, 3 and 4 cars.

Run: ``python benchmarks/bench_allocation.py [--twists 200] [--seed 0]``

Each team pushes the rear face of a 0.1 m deep bar long enough for it (0.8, 1.2, 1.6 m). Twists:
straight pushes and arcs of the formation's reference point with random curvature up to
1 / r_min_object, both directions, at 0.3 m/s. The first call per team (which builds the contact
grid, the layouts and the proxsuite solver) is reported separately; the median is over the rest.
Each twist is allocated once without and once with the previous twist's layout as ``preferred``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from carpush_common.config import ObjectSpec, RobotsSpec, Scenario
from carpush_common.planning.allocation import allocate
from carpush_common.planning.mechanics import formation_radii


def team_scenario(count: int, length: float) -> Scenario:
    obj = ObjectSpec(size=(0.1, length, 0.1), mass=1.5 * max(count, 2) / 2)
    return Scenario(f"bench-{count}", object=obj, robots=RobotsSpec(count=count))


def twists(sc: Scenario, n: int, rng: np.random.Generator) -> list[tuple[float, float, float]]:
    r_obj = formation_radii(sc)[1]
    x_axle = -sc.object.size[0] / 2 - sc.robots.car.bumper_front
    out: list[tuple[float, float, float]] = [(0.3, 0.0, 0.0)]
    for k in rng.uniform(-1.0, 1.0, n - 1):
        w = 0.3 * k / r_obj
        out.append((0.3, -w * x_axle, w))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--twists", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    print(
        f"{'cars':>4} {'face m':>6} {'layouts':>8} {'first ms':>9} {'median ms':>10} "
        f"{'p90 ms':>7} {'pref med ms':>11}"
    )
    for count, length in ((2, 0.8), (3, 1.2), (4, 1.6)):
        sc = team_scenario(count, length)
        tws = twists(sc, args.twists, rng)
        t0 = time.perf_counter()
        first = allocate(tws[0], sc)
        first_ms = (time.perf_counter() - t0) * 1e3
        plain: list[float] = []
        pref: list[float] = []
        previous = first.contacts
        for tw in tws[1:] + tws[:1]:
            t0 = time.perf_counter()
            allocate(tw, sc)
            plain.append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            previous = allocate(tw, sc, preferred=previous).contacts
            pref.append((time.perf_counter() - t0) * 1e3)
        plain.sort()
        print(
            f"{count:>4} {length:>6.1f} {first.candidates:>8} {first_ms:>9.2f} "
            f"{statistics.median(plain):>10.3f} {plain[int(0.9 * len(plain))]:>7.3f} "
            f"{statistics.median(pref):>11.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
