"""Time per MPPI control step: the horizon-vectorised rollout versus pytorch_mppi's stock rollout.

One torch thread (as every controller process runs), float32, the default MppiParams except the
sample count; horizon 30 steps of 0.05 s = 1.5 s. Each step is one ``CarController.command`` call
while tracking a circle (reference sampling, cost targets and the MPPI update included) with a
formation partner. Prints median and p90 per K and the ratio of each median to the vectorised one.

Rows: "vectorised" (the controller's default), "stock" (pytorch_mppi's per-step rollout loop,
same model, cost and smooth noise), "stock-white" (the same with pytorch_mppi's white noise
per step, noise_knots = 0: the closest to an unmodified pytorch_mppi).

    python benchmarks/bench_mppi.py [--samples 512 1024 2048] [--steps 200]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

from carpush_common.config import CarModel
from carpush_common.control import CarController, circle_reference
from carpush_common.control.params import MppiParams
from carpush_common.geometry import integrate_twist


def time_steps(params: MppiParams, stock: bool, steps: int, warmup: int = 10) -> np.ndarray:
    """Seconds per command (steps,), with the car driven by its own commands (exact kinematics)."""
    car = CarModel()
    ref = circle_reference((0.0, 0.0), 1.0, 0.3, 600.0)
    ctl = CarController(car, params, seed=0, stock_rollout=stock)
    ctl.set_reference(ref, {1: (0.0, -0.4, 0.0)})
    pose = tuple(ref.sample(np.array([0.0])).poses[0])
    out = []
    for k in range(warmup + steps):
        t = k * params.dt
        partner = ref.sample(np.array([t])).poses[0]
        t0 = time.perf_counter()
        v, phi = ctl.command(pose, t, {1: partner})
        dt = time.perf_counter() - t0
        pose = integrate_twist(pose, (v, 0.0, v * math.tan(phi) / car.wheelbase), params.dt)
        if k >= warmup:
            out.append(dt)
    return np.array(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, nargs="+", default=[512, 1024, 2048])
    parser.add_argument("--steps", type=int, default=200, help="timed control steps per case")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    base = MppiParams()
    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, horizon {base.horizon} x "
        f"{base.dt} s = {base.horizon_time:.2f} s, {args.steps} steps per case"
    )
    print(f"{'K':>6} {'rollout':>11} {'median ms':>10} {'p90 ms':>8} {'ratio':>7}")
    for k in args.samples:
        params = dataclasses.replace(base, num_samples=k)
        vec = time_steps(params, stock=False, steps=args.steps)
        stock = time_steps(params, stock=True, steps=args.steps)
        white = time_steps(dataclasses.replace(params, noise_knots=0), stock=True, steps=args.steps)
        for name, t in (("vectorised", vec), ("stock", stock), ("stock-white", white)):
            print(
                f"{k:>6} {name:>11} {np.median(t) * 1e3:>10.2f} {np.percentile(t, 90) * 1e3:>8.2f} "
                f"{np.median(t) / np.median(vec):>7.2f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
