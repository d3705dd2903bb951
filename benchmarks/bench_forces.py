"""Allocated pushing forces against the contact forces the simulator exerts, per paper case.

    python benchmarks/bench_forces.py [--cases 1,2,3,4] [--samples 1024] [--json OUT.json]

For each case and each force model of the allocation (the paper's ellipsoidal limit surface and
the exact limit surface of the uniformly supported rectangle, ``AllocationParams.limit_surface``)
the case is planned and allocated; then every plan segment is pushed in MuJoCo on its own (the
cars start on the segment's contacts at its start pose, one MPPI controller per car tracks its
contact riding on the planned motion, as in a fleet's push; no trial noise). Over the steady part
of the segment (from 1 s after its start to 0.5 s before its end) the bumpers' contact forces are
averaged in the object frame and compared with the allocation: per car the normal force f_n and
the tangential force f_t along the face, and the team's moment about the object's centre.

The gap per segment is the RMS over the cars of (allocated - measured) f_n and f_t (N), and the
moment gap |m_alloc - m_sim| (N m). The simulator's load split between two position-controlled
cars is not unique, so the per-car forces fluctuate (their standard deviation is printed); the
means over a segment are what the allocation is compared with. Prints a table; --json writes the
numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

from carpush_common.config import LimitSurfaceModel, Scenario, load_scenario
from carpush_common.control import (
    CarController,
    SegmentReference,
    formation_offsets,
)
from carpush_common.control.params import MppiParams
from carpush_common.planning.pipeline import make_plan
from carpush_common.planning.plan import Contact, Segment
from carpush_common.sim import Simulator, car_poses_for_contacts
from carpush_common.sim.params import SimParams

MODELS: tuple[LimitSurfaceModel, ...] = ("ellipsoid", "rectangle")
ROOT = Path(__file__).resolve().parents[1]
WARMUP = 1.0  # s after a segment's start before forces count
TAIL = 0.5  # s before its end


def push_segment(
    scenario: Scenario, seg: Segment, mppi: MppiParams, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Push ``seg`` in the simulator; per car the mean and the standard deviation of its bumper
    wrench over the steady part, each (N, 3): (f_n N, f_t N, m N m about the centre)."""
    car = scenario.robots.car
    contacts = sorted(seg.contacts, key=lambda c: c.robot)
    sim = Simulator(scenario, SimParams())
    sim.reset(seed, car_poses_for_contacts(contacts, seg.start_pose, car), seg.start_pose)
    ctls = [CarController(car, mppi, seed=seed * 1000 + i) for i in range(len(contacts))]
    for i, ctl in enumerate(ctls):
        ctl.set_reference(
            SegmentReference(seg, contacts[i], car),
            formation_offsets(contacts, car, i),
            noise_scale=mppi.push_noise_scale,
        )
    rows = []
    n = len(contacts)
    while sim.time < seg.duration - 1e-9:
        poses = sim.car_poses()
        cmds = [
            ctl.command(poses[i], sim.time, {j: tuple(poses[j]) for j in range(n) if j != i})
            for i, ctl in enumerate(ctls)
        ]
        sim.step(cmds)
        if WARMUP <= sim.time <= seg.duration - TAIL:
            w = sim.bumper_wrenches()
            rows.append([_along_face(w[i], contacts[i]) for i in range(n)])
    data = np.array(rows)
    return data.mean(axis=0), data.std(axis=0)


def _along_face(wrench: np.ndarray, contact: Contact) -> tuple[float, float, float]:
    nx, ny = contact.normal
    f = wrench[:2]
    return (float(f[0] * nx + f[1] * ny), float(-f[0] * ny + f[1] * nx), float(wrench[2]))


def allocated(contacts: tuple[Contact, ...]) -> np.ndarray:
    """(N, 3): allocated (f_n, f_t, moment about the centre) per car."""
    out = []
    for c in sorted(contacts, key=lambda c: c.robot):
        nx, ny = c.normal
        fx = c.f_normal * nx - c.f_tangent * ny
        fy = c.f_normal * ny + c.f_tangent * nx
        out.append((c.f_normal, c.f_tangent, c.point[0] * fy - c.point[1] * fx))
    return np.array(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", default="1,2,3,4")
    parser.add_argument("--samples", type=int, default=None, help="MPPI samples per car")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    mppi = MppiParams()
    if args.samples is not None:
        mppi = dataclasses.replace(mppi, num_samples=args.samples)
    results = []
    cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
    print(
        "| case | seg | model | car | allocated f_n, f_t (N) | simulated f_n, f_t (N) "
        "(std) | gap RMS (N) | moment alloc / sim (N m) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    t0 = time.perf_counter()
    for case in args.cases.split(","):
        base = load_scenario(ROOT / "scenarios" / f"case{case}.toml")
        for model in MODELS:
            sc = dataclasses.replace(
                base, allocation=dataclasses.replace(base.allocation, limit_surface=model)
            )
            plan = make_plan(sc)
            for k, seg in enumerate(plan.segments):
                key = (case, k, tuple((c.robot, c.point) for c in seg.contacts))
                if key not in cache:
                    cache[key] = push_segment(sc, seg, mppi)
                mean, std = cache[key]
                alloc = allocated(seg.contacts)
                gap = float(np.sqrt(np.mean((alloc[:, :2] - mean[:, :2]) ** 2)))
                m_alloc, m_sim = float(alloc[:, 2].sum()), float(mean[:, 2].sum())
                for i in range(len(alloc)):
                    print(
                        f"| {case} | {k} {seg.kind} | {model} | {i} | "
                        f"{alloc[i, 0]:.2f}, {alloc[i, 1]:+.2f} | "
                        f"{mean[i, 0]:.2f}, {mean[i, 1]:+.2f} ({std[i, 0]:.2f}, {std[i, 1]:.2f}) | "
                        f"{gap:.3f} | {m_alloc:+.3f} / {m_sim:+.3f} |",
                        flush=True,
                    )
                results.append(
                    {
                        "case": int(case),
                        "segment": k,
                        "kind": seg.kind,
                        "model": model,
                        "allocated": alloc.tolist(),
                        "simulated_mean": mean.tolist(),
                        "simulated_std": std.tolist(),
                        "gap_rms_n": gap,
                        "moment_allocated": m_alloc,
                        "moment_simulated": m_sim,
                    }
                )
    print()
    print(
        "| case | per-car gap RMS, all segments: ellipsoid / rectangle (N) | in turns (N) "
        "| mean moment gap: ellipsoid / rectangle (N m) |"
    )
    print("| --- | --- | --- | --- |")

    def rms(rows: list[dict]) -> float:
        return math.sqrt(float(np.mean([r["gap_rms_n"] ** 2 for r in rows]))) if rows else math.nan

    for case in args.cases.split(","):
        mine = [r for r in results if r["case"] == int(case)]
        cells = []
        for turns_only in (False, True):
            g = [
                rms(
                    [
                        r
                        for r in mine
                        if r["model"] == m and (r["kind"] != "straight" or not turns_only)
                    ]
                )
                for m in MODELS
            ]
            cells.append(f"{g[0]:.3f} / {g[1]:.3f}" if not math.isnan(g[0]) else "-")
        dm = [
            float(
                np.mean(
                    [
                        abs(r["moment_allocated"] - r["moment_simulated"])
                        for r in mine
                        if r["model"] == m
                    ]
                )
            )
            for m in MODELS
        ]
        print(f"| {case} | {cells[0]} | {cells[1]} | {dm[0]:.3f} / {dm[1]:.3f} |")
    print(f"\n{time.perf_counter() - t0:.0f} s")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
