"""Which radius the feedback may steer at (issue 10): the plan's r_min_object against the composite
contact's radius of the leg's contacts, on the same seeds, in one process.

    python benchmarks/bench_feedback_bound.py [--cases 2,4] [--seeds 6]

Each trial: the paper's case (planned with its pinned per-car bound), the simulator
(carpush_common.sim, ``carpush run``'s default trial noise for the seed), the coordinator's
:class:`~carpush_common.mission.Mission` with feedback and CL-CBS positioning, and one MPPI
controller per car fed its references as the car service's agent does (a fresh reference is set
when its id changes, push references with ``MppiParams.push_noise_scale``; zero speed outside a
reference's time span plus the 0.5 s hold); the mission sees the simulator's exact poses (no
sensing model: this isolates the bound). Printed per trial and variant: the mission's end state,
the signed errors of the final object pose in the goal frame (along, lateral: cm; heading: mrad)
and the number of feedback corrections; then the mean lateral error per case and variant.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from carpush_common.config import MppiParams, SimParams, TrialNoise, load_scenario  # noqa: E402
from carpush_common.metrics import GoalError, goal_error  # noqa: E402
from carpush_common.mission import (  # noqa: E402
    Mission,
    MissionParams,
    Observation,
    initial_car_poses,
)
from carpush_common.pipeline import make_plan  # noqa: E402

HOLD_AFTER = 0.5  # s, the car service's hold after a reference ends


def trial(case: int, seed: int, stability: str) -> tuple[str, GoalError, int]:
    """One in-process feedback trial of paper case ``case``: (end state, final error,
    feedback corrections)."""
    from carpush_common.control import CarController, TimedReference
    from carpush_common.sim import Simulator
    from services.coordinator import make_repositioner
    from services.launcher import DEFAULT_NOISE

    scenario = load_scenario(ROOT / "scenarios" / f"case{case}.toml")
    car = scenario.robots.car
    noise = TrialNoise(
        DEFAULT_NOISE.object_pose,
        DEFAULT_NOISE.car_pose,
        DEFAULT_NOISE.mu_ground,
        DEFAULT_NOISE.mu_contact,
    )
    plan = make_plan(scenario)
    sim = Simulator(scenario, SimParams(noise=noise))
    mppi = MppiParams()
    n = scenario.robots.count
    mission_id = f"trial-{seed}"
    controllers = [
        CarController(car, mppi, seed=zlib.crc32(f"{mission_id}/{i}".encode())) for i in range(n)
    ]
    active = [-1] * n
    sim.reset(seed, initial_car_poses(plan, car))
    mission = Mission(
        mission_id,
        scenario,
        plan,
        make_repositioner(scenario, 10.0),
        MissionParams(feedback_stability=stability),
        feedback=True,
    )
    refs: dict[int, dict] = {i: {} for i in range(n)}
    tick = 0
    while not mission.finished and sim.time < 600.0:
        poses, speeds, steer = sim.car_poses(), sim.car_speeds(), sim.car_steering()
        obs = Observation(tick, sim.time, poses.copy(), speeds.copy(), tuple(sim.object_pose()))
        for r in mission.update(obs):
            refs[r.car][r.ref_id] = r
        if mission.finished:
            break
        cmds = np.zeros((n, 2))
        for i, controller in enumerate(controllers):
            ref = refs[i].get(mission.ref_ids[i])
            if ref is None:
                continue
            if ref.ref_id != active[i]:
                offsets = {
                    int(row[0]): (float(row[1]), float(row[2]), float(row[3]))
                    for row in ref.formation
                }
                controller.set_reference(
                    TimedReference(ref.times, ref.poses, ref.speeds, ref.curvatures),
                    offsets,
                    noise_scale=mppi.push_noise_scale if ref.phase == "push" else 1.0,
                )
                active[i] = ref.ref_id
            if not ref.times[0] - mppi.dt <= sim.time <= ref.times[-1] + HOLD_AFTER:
                continue
            others = {j: tuple(poses[j]) for j in range(n) if j != i}
            x = (poses[i][0], poses[i][1], poses[i][2], speeds[i], steer[i])
            v, s = controller.command(x, sim.time, others)
            cmds[i] = (
                np.clip(v, -car.max_speed, car.max_speed),
                np.clip(s, -car.max_steer, car.max_steer),
            )
        sim.step(cmds)
        tick += 1
    return mission.state, goal_error(sim.object_pose(), scenario.object.goal), mission.replans


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="2,4")
    ap.add_argument("--seeds", type=int, default=6)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    lateral: dict[tuple[int, str], list[float]] = {}
    variants = ("plan", "composite")
    for case in (int(c) for c in args.cases.split(",")):
        for seed in range(args.seeds):
            for stability in variants:
                state, e, corrections = trial(case, seed, stability)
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
