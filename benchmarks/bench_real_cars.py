"""Real MuSHRs against the model's cars, in one process (issues 18 and 20): the learned drive
(carpush_common/control/drive_adapt.py) against cars that trust the model, on the same seeds.

    python benchmarks/bench_real_cars.py [--cases 1,2,3,4] [--seeds 3] [--gains 1.15,0.85]

Each trial: the paper's case with feedback (benchmarks/inprocess.py: the simulator with the
default trial noise, the coordinator's mission, one car agent per car; exact poses), the cars as
the MuSHR lab measured them (breakaway 0.30 m/s, holding 0.17 m/s, the throttle ramping at
5.1 m/s^2) and car 0's speed gain off by each of ``--gains``. Printed per trial: the mission's end
state, the signed errors of the final object pose in the goal frame (along, lateral: cm;
heading: mrad) and, with the learned drive, each car's estimated gain; then the means per case,
gain and variant.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
from pathlib import Path

from benchmarks import inprocess
from carpush_common.config import REAL_MUSHR, load_scenario
from carpush_common.control.drive_adapt import DriveAdaptParams
from carpush_common.mission.metrics import SuccessTolerance, goal_error

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="1,2,3,4")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--gains", default="1.15,0.85", help="car 0's speed gains (actual/commanded)")
    ap.add_argument(
        "--variants", default="model,learned", help="model (--no-drive-adapt), learned or both"
    )
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    rows: dict[tuple[int, float, str], list[tuple[float, float, bool]]] = {}
    for case in (int(c) for c in args.cases.split(",")):
        path = ROOT / "scenarios" / f"case{case}.toml"
        goal = load_scenario(path).object.goal
        for gain in (float(g) for g in args.gains.split(",")):
            act = dataclasses.replace(REAL_MUSHR, speed_gain=(gain,))
            for seed in range(args.seeds):
                for variant in args.variants.split(","):
                    drive = DriveAdaptParams() if variant == "learned" else None
                    r = inprocess.run_trial(
                        path, seed, feedback=True, actuation=act, drive=drive, max_sim_s=120.0
                    )
                    e = goal_error(r.final_object_pose, goal)
                    ok = r.mission.state == "done" and e.within(SuccessTolerance())
                    rows.setdefault((case, gain, variant), []).append((e.along_m, e.lateral_m, ok))
                    learned = [a.drive.estimator.gain for a in r.agents if a.drive is not None]
                    print(
                        f"case {case} gain {gain:.2f} seed {seed} {variant:7s}: "
                        f"{r.mission.state}, along {e.along_m * 100:+.2f} cm, lateral "
                        f"{e.lateral_m * 100:+.2f} cm, heading {e.heading_rad * 1000:+.1f} mrad"
                        + (f", gains {', '.join(f'{g:.3f}' for g in learned)}" if learned else ""),
                        flush=True,
                    )
    print("\n| case | car 0 gain | cars | trials | mean along (cm) | mean lateral (cm) | success |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for (case, gain, variant), values in rows.items():
        along = statistics.mean(v[0] for v in values) * 100
        lateral = statistics.mean(v[1] for v in values) * 100
        successes = sum(v[2] for v in values)
        print(
            f"| {case} | {gain:.2f} | {variant} | {len(values)} | {along:+.2f} | {lateral:+.2f} "
            f"| {successes}/{len(values)} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
