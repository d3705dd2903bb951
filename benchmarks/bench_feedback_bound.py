"""Which radius the feedback may steer at (issue 10): the plan's r_min_object against the composite
contact's radius of the leg's contacts, on the same seeds, in one process.

    python benchmarks/bench_feedback_bound.py [--cases 2,4] [--seeds 6] [--speed-scale 0.8]

Each trial: the paper's case (planned with its pinned per-car bound), the simulator
(carpush_common.sim, ``carpush run``'s default trial noise for the seed), the coordinator's
:class:`~carpush_common.mission.legs.Mission` with feedback and CL-CBS positioning, and one MPPI
controller per car in the car service's agent (benchmarks/inprocess.py); the mission sees the
simulator's exact poses (no sensing model: this isolates the bound). Printed per trial and variant: the mission's end state,
the signed errors of the final object pose in the goal frame (along, lateral: cm; heading: mrad)
and the number of feedback corrections; then the mean lateral error per case and variant.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from benchmarks import inprocess
from carpush_common.config import load_scenario
from carpush_common.mission.feedback import FeedbackStability
from carpush_common.mission.metrics import GoalError, goal_error
from carpush_common.mission.params import MissionParams

ROOT = Path(__file__).resolve().parents[1]


def trial(
    case: int, seed: int, stability: FeedbackStability, speed_scale: tuple[float, ...] = ()
) -> tuple[str, GoalError, int]:
    """One in-process feedback trial of paper case ``case``: (end state, final error,
    feedback corrections). ``speed_scale``: SimParams.speed_scale (slower cars)."""
    path = ROOT / "scenarios" / f"case{case}.toml"
    r = inprocess.run_trial(
        path,
        seed,
        feedback=True,
        mission_params=MissionParams(feedback_stability=stability),
        sim_overrides={"speed_scale": speed_scale},
    )
    goal = load_scenario(path).object.goal
    return r.mission.state, goal_error(r.final_object_pose, goal), r.mission.replans


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="2,4")
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument(
        "--speed-scale",
        default="",
        help="K0,K1,...: car i drives K_i of its commanded speed (as carpush run --speed-scale)",
    )
    args = ap.parse_args(argv)
    speed_scale = tuple(float(v) for v in args.speed_scale.split(",") if v.strip())
    import torch

    torch.set_num_threads(1)
    lateral: dict[tuple[int, FeedbackStability], list[float]] = {}
    variants: tuple[FeedbackStability, ...] = ("plan", "composite")
    for case in (int(c) for c in args.cases.split(",")):
        for seed in range(args.seeds):
            for stability in variants:
                state, e, corrections = trial(case, seed, stability, speed_scale)
                lateral.setdefault((case, stability), []).append(e.lateral_m)
                print(
                    f"case {case} seed {seed} {stability:9s}: {state}, along {e.along_m * 100:+.2f}"
                    f" cm, lateral {e.lateral_m * 100:+.2f} cm, heading "
                    f"{e.heading_rad * 1000:+.1f} mrad, {corrections} corrections",
                    flush=True,
                )
    for (case, stability), values in lateral.items():
        print(
            f"case {case} {stability}: mean lateral {statistics.mean(values) * 100:+.2f} cm "
            f"over {len(values)} seeds"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
