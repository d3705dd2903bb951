"""Real-time factor of the MuJoCo world: 2 and 4 cars pushing the object, single thread.

Usage: python benchmarks/bench_sim.py [--seconds 20] [--repeats 3] [--planar]

Prints, per configuration, simulated seconds per wall-clock second and per CPU second of this
process (the CPU figure is steadier on a shared machine). Target: >= 20x real time for 2 cars.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time

import numpy as np

from carpush_common.config import ObjectSpec, RobotsSpec, Scenario
from carpush_common.sim import Simulator, car_poses_for_contacts, rear_face_contacts
from carpush_common.sim.params import SimParams

# Face long enough for four 0.22 m bumpers with gaps.
_SETUPS = {
    2: ((0.1, 0.8, 0.1), (-0.2, 0.2)),
    4: ((0.1, 1.2, 0.1), (-0.45, -0.15, 0.15, 0.45)),
}


def run(n_cars: int, params: SimParams, seconds: float) -> tuple[float, float, Simulator]:
    size, offsets = _SETUPS[n_cars]
    base = Scenario(name=f"bench-{n_cars}")
    sc = dataclasses.replace(
        base,
        object=dataclasses.replace(ObjectSpec(), size=size),
        robots=dataclasses.replace(RobotsSpec(), count=n_cars),
    )
    sim = Simulator(sc, params)
    car = sc.robots.car
    sim.reset(0, car_poses_for_contacts(rear_face_contacts(sc, offsets), sc.object.start, car))
    # A gentle left arc of the rigid formation (radius 3 m about the rear-axle line).
    radius, speed = 3.0, car.push_speed
    cmds = np.array(
        [[speed * (radius - y) / radius, np.arctan(car.wheelbase / (radius - y))] for y in offsets]
    )
    steps = round(seconds / params.control_period)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        sim.step(cmds)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    return sim.time / wall, sim.time / cpu, sim


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--planar", action="store_true", help="also time the planar car model")
    args = parser.parse_args(argv)
    models = [("wheeled", SimParams())]
    if args.planar:
        models.append(("planar", SimParams(planar_cars=True)))
    print(
        f"timestep {SimParams().timestep} s, control period {SimParams().control_period} s, "
        f"{args.seconds} s simulated per run, median of {args.repeats}"
    )
    for name, params in models:
        for n in (2, 4):
            walls, cpus = [], []
            for _ in range(args.repeats):
                w, c, sim = run(n, params, args.seconds)
                walls.append(w)
                cpus.append(c)
            m = sim.model
            print(
                f"{name:8s} {n} cars: {statistics.median(walls):6.1f}x real time (wall), "
                f"{statistics.median(cpus):6.1f}x (CPU)  [nv={m.nv}, contacts={sim.data.ncon}]"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
