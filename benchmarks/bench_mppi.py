"""Time per MPPI control step: the horizon-vectorised rollout versus pytorch_mppi's stock rollout.

One torch thread (as every controller process runs), float32, the default MppiParams except the
sample count; horizon 30 steps of 0.05 s = 1.5 s. Each step is one ``CarController.command`` call
while tracking a circle (reference sampling, cost targets and the MPPI update included) with a
formation partner. The four rows take turns every 10 steps (paired under the same load on a shared
machine). Prints the median and p90 wall time per K and the ratio of each median to the
vectorised one, the same for the thread's CPU time (which a busy machine inflates less), and the
load average.

Rows: "vectorised" (the controller's default, planar), "horizon" (the previous default: the (K, T)
rollout inside pytorch_mppi's update, ``planar=False``), "stock" (pytorch_mppi's per-step rollout loop,
same model, cost and smooth noise), "stock-white" (the same with pytorch_mppi's white noise
per step, noise_knots = 0: the closest to an unmodified pytorch_mppi).

    python -m benchmarks.bench_mppi [--samples 512 1024 2048] [--steps 200]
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


class Drive:
    """One controller tracking the circle, the car driven by its own commands (exact kinematics)."""

    def __init__(self, params: MppiParams, stock: bool, planar: bool = True) -> None:
        self.params = params
        self.car = CarModel()
        self.ref = circle_reference((0.0, 0.0), 1.0, 0.3, 600.0)
        self.ctl = CarController(self.car, params, seed=0, stock_rollout=stock, planar=planar)
        self.ctl.set_reference(self.ref, {1: (0.0, -0.4, 0.0)})
        self.pose = tuple(self.ref.sample(np.array([0.0])).poses[0])
        self.k = 0

    def step(self) -> tuple[float, float]:
        """Wall and CPU seconds of one command."""
        t = self.k * self.params.dt
        partner = self.ref.sample(np.array([t])).poses[0]
        c0 = time.thread_time()
        t0 = time.perf_counter()
        v, phi = self.ctl.command(self.pose, t, {1: partner})
        dt = (time.perf_counter() - t0, time.thread_time() - c0)
        twist = (v, 0.0, v * math.tan(phi) / self.car.wheelbase)
        self.pose = integrate_twist(self.pose, twist, self.params.dt)
        self.k += 1
        return dt


def time_interleaved(
    drives: list[Drive], steps: int, warmup: int = 10, block: int = 10
) -> list[np.ndarray]:
    """Wall and CPU seconds per command (steps, 2) of each drive, the drives taking turns every
    ``block`` steps, so a change of load on a shared machine falls on all of them alike (turns of
    one step would time each drive with the caches the others left)."""
    for drive in drives:
        for _ in range(warmup):
            drive.step()
    out: list[list[tuple[float, float]]] = [[] for _ in drives]
    while len(out[0]) < steps:
        for row, drive in zip(out, drives, strict=True):
            row.extend(drive.step() for _ in range(min(block, steps - len(row))))
    return [np.array(row) for row in out]


def time_steps(params: MppiParams, stock: bool, steps: int, warmup: int = 10) -> np.ndarray:
    """Wall seconds per command (steps,) of one drive alone."""
    return time_interleaved([Drive(params, stock)], steps, warmup)[0][:, 0]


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
    print(f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(
        f"{'K':>6} {'rollout':>11} {'median ms':>10} {'p90 ms':>8} {'ratio':>7} "
        f"{'CPU ms':>7} {'CPU ratio':>9}"
    )
    for k in args.samples:
        params = dataclasses.replace(base, num_samples=k)
        white = dataclasses.replace(params, noise_knots=0)
        vec, horizon, stock, stock_white = time_interleaved(
            [
                Drive(params, False),
                Drive(params, False, planar=False),
                Drive(params, True),
                Drive(white, True),
            ],
            args.steps,
        )
        rows = (
            ("vectorised", vec),
            ("horizon", horizon),
            ("stock", stock),
            ("stock-white", stock_white),
        )
        for name, t in rows:
            wall, cpu = np.median(t, axis=0)
            base_wall, base_cpu = np.median(vec, axis=0)
            print(
                f"{k:>6} {name:>11} {wall * 1e3:>10.2f} {np.percentile(t[:, 0], 90) * 1e3:>8.2f} "
                f"{wall / base_wall:>7.2f} {cpu * 1e3:>7.2f} {cpu / base_cpu:>9.2f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
