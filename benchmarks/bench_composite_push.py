"""Contact of every bumper while pushing at the composite-contact radius (issue 12), in MuJoCo.

    python benchmarks/bench_composite_push.py [--seeds 3] [--fleet] [--teams 2,3,4]

Part 1, in process (``carpush_common.sim.pushes``): 2, 3 and 4 cars (0.8 m bar of 1.5 kg,
1.2 m plank of 2.5 kg, 1.8 m beam of 4 kg) push left and right arcs of 90 and 180 degrees at
the composite ``r_min_object`` and, for comparison, at the paper's per-car bound, each car under
its own MPPI controller as in ``carpush run``, with ``carpush run``'s default trial noise for the
seeds 0..N-1. Part 2 (``--fleet``): ``carpush run --feedback --trials N`` of the bundled team
scenarios over Zenoh, the bumpers measured from the recording (run.mcap) against the plan's contacts
(``carpush_common.mission.contact_audit``); ``--audit RUN_DIR...`` audits existing ``carpush run`` outputs.

Printed per row: the outward slip of the bumpers along the face at the end and its largest
magnitude (m), slip per metre of arc, the largest gap (m) and the longest time any bumper stayed
more than 5 mm off its face, the share of ticks at which the composite contact held
(``mechanics.composite_holds``: every bumper middle on the face and the rotation centre in the
stable set of the slipped composite contact), and the smallest mean bumper force (N).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from carpush_common.config import StabilityMode

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
TEAMS = {2: ((0.1, 0.8, 0.1), 1.5), 3: ((0.12, 1.2, 0.1), 2.5), 4: ((0.2, 1.8, 0.1), 4.0)}
FLEET_SCENARIOS = ("case2", "three_cars_turn", "four_cars_turn", "face_change")
ON_FACE = 0.005  # m


def in_process(teams: list[int], seeds: int) -> None:
    import torch

    torch.set_num_threads(1)
    from carpush_common.config import ObjectSpec, RobotsSpec, Scenario
    from carpush_common.planning.mechanics import team_radii
    from carpush_common.sim.params import SimParams, TrialNoise
    from carpush_common.sim.pushes import arc_segment, push_segment

    noise = TrialNoise((0.01, 0.01, 0.02), (0.02, 0.01, 0.03), 0.1, 0.1)  # carpush run's default
    dt = SimParams().control_period
    print(
        "| cars | bound | radius (m) | turn | seeds | slip end (m) | largest slip (m) | slip per m "
        "of arc | largest gap (m) | longest > 5 mm (s) | composite held | least mean force (N) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for count in teams:
        size, mass = TEAMS[count]
        base = Scenario(
            name=f"bench-{count}",
            object=ObjectSpec(size=size, mass=mass, start=(0.0, 0.0, 0.0), goal=(1.0, 0.0, 0.0)),
            robots=RobotsSpec(count=count),
            bounds=(-12.0, -12.0, 12.0, 12.0),
        )
        radii = team_radii(base)
        bounds: tuple[tuple[StabilityMode, float], ...] = (
            ("composite", radii.r_min_composite),
            ("per_car", radii.r_min_per_car),
        )
        for bound, radius in bounds:
            sc = dataclasses.replace(
                base, planner=dataclasses.replace(base.planner, stability=bound)
            )
            for turn_deg in (90, 180):
                for sign, side in ((1.0, "left"), (-1.0, "right")):
                    seg = arc_segment(sc, radius, sign, math.radians(turn_deg))
                    ends, largest, rates, gaps, runs, held, force = [], [], [], [], [], [], []
                    for seed in range(seeds):
                        trace = push_segment(sc, seg, seed, SimParams(noise=noise))
                        outward = trace.slip[-1] * sign  # +: the object slid out of the turn
                        ends.append(float(outward.mean()))
                        largest.append(float(np.abs(trace.slip).max()))
                        rates.append(float(outward.mean()) / max(trace.arc[-1], 1e-9))
                        gaps.append(float(trace.gap.max()))
                        runs.append(trace.longest_gap_run(ON_FACE, dt))
                        held.append(float(trace.holds.mean()))
                        force.append(float(trace.forces.mean(axis=0).min()))
                    print(
                        f"| {count} | {bound} | {radius:.3f} | {turn_deg} {side} | {seeds} | "
                        f"{np.mean(ends):+.3f} | {max(largest):.3f} | {np.mean(rates):.3f} | "
                        f"{max(gaps):.4f} | {max(runs):.2f} | {100 * min(held):.0f} % | "
                        f"{min(force):.2f} |",
                        flush=True,
                    )


def split_trials(decoded: list) -> dict[str, list]:
    """A recording of several trials as one message list per trial, by mission id: each starts
    at its mission's "accepted" status (states and references before the first belong to no
    trial)."""
    from carpush_common.fleet.messages import MissionStatus

    trials: dict[str, list] = {}
    current: list | None = None
    for m in decoded:
        if isinstance(m, MissionStatus) and m.state == "accepted":
            current = trials.setdefault(m.mission, [])
        if current is not None:
            current.append(m)
    return trials


def audit_run(out: Path, name: str | None = None) -> None:
    """Print the contact audit of every trial of a ``carpush run`` output folder."""
    from carpush_common.config import load_scenario
    from carpush_common.fleet.messages import decode_any
    from carpush_common.mission.contact_audit import audit_contacts
    from carpush_common.planning.pipeline import make_plan
    from services.recording import read_recording

    result = json.loads((out / "result.json").read_text())
    name = name or result["scenario"]
    scenario = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    plan = make_plan(scenario)
    by_mission: dict[str, list] = {}
    # one recording per fleet: run.mcap (--jobs 1) or run-jobN.mcap
    for recording in sorted(out.glob("run*.mcap")):
        _, recorded = read_recording(recording)
        decoded = [decode_any(m.data) for m in recorded if m.encoding == "msgpack"]
        by_mission.update(split_trials(decoded))
    for trial in result["trials"]:
        messages = by_mission.get(f"trial-{trial['seed']}")
        if messages is None:
            print(f"| {name} | {trial['seed']} | {trial['success']} | not in the recordings |")
            continue
        audit = audit_contacts(scenario, plan, messages)
        if len(audit.t) == 0:
            print(f"| {name} | {trial['seed']} | {trial['success']} | no pushing ticks |")
            continue
        print(
            f"| {name} | {trial['seed']} | {trial['success']} | {trial['final_error_m']:.4f} | "
            f"{np.abs(audit.slip).max():.3f} | {audit.gap.max():.4f} | "
            f"{audit.longest_gap_run(ON_FACE):.2f} | {100 * audit.holds.mean():.0f} % | "
            f"{len(audit.t)} |",
            flush=True,
        )


FLEET_HEADER = (
    "\n| scenario | seed | success | final error (m) | largest slip (m) | largest gap (m) | "
    "longest > 5 mm (s) | composite held | pushing ticks |\n"
    "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"
)


def fleet(seeds: int) -> None:
    print(FLEET_HEADER)
    for name in FLEET_SCENARIOS:
        path = ROOT / "scenarios" / f"{name}.toml"
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "out"
            cmd = [sys.executable, "-m", "services.cli", "run", str(path), "--out", str(out)]
            cmd += ["--feedback", "--trials", str(seeds)]
            proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=7200)
            if proc.returncode not in (0, 3):
                print(f"| {name} | - | run failed: {proc.stderr[-300:]!r} |")
                continue
            audit_run(out, name)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--teams", default="2,3,4", help="team sizes for part 1, e.g. 2,4")
    ap.add_argument("--fleet", action="store_true", help="also run part 2 (carpush run, slow)")
    ap.add_argument("--fleet-only", action="store_true", help="only part 2")
    ap.add_argument(
        "--audit",
        type=Path,
        nargs="*",
        default=[],
        metavar="RUN_DIR",
        help="only audit these carpush run output folders (result.json and run.mcap)",
    )
    args = ap.parse_args(argv)
    if args.audit:
        print(FLEET_HEADER)
        for out in args.audit:
            audit_run(out)
        return 0
    if not args.fleet_only:
        in_process([int(c) for c in args.teams.split(",")], args.seeds)
    if args.fleet or args.fleet_only:
        fleet(args.seeds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
