"""Render a simulated push of one plan segment, every car driven by MPPI controllers in one process.

    carpush render SCENARIO.toml [--out push.mp4]

Plans the scenario (``carpush_common.planning.pipeline.make_plan``), puts the cars on the chosen segment's
contacts, and drives each car with its own :class:`~carpush_common.control.CarController`
(reference: its contact riding on the planned object motion; formation: the other cars' poses)
for the segment's duration plus ``--settle`` seconds, rendering the MuJoCo world offscreen.
Prints the final object error against the planned object pose (the segment's end pose once the
segment is over). Exit status 0 on a finished run, 1 when that error exceeds ``--tolerance``
metres, 2 on bad input (as carpush plan and carpush run: a scenario that cannot be loaded or
planned, an output that cannot be written).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="carpush render",
        description="Render an MPPI push of one plan segment to a video.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML file")
    # the older spelling; the positional is the same as in carpush plan and carpush run
    p.add_argument("--scenario", dest="scenario_flag", default=None, help=argparse.SUPPRESS)
    p.add_argument("--segment", type=int, default=0, help="plan segment index (default 0)")
    p.add_argument(
        "--out", default="push.mp4", help="video: .mp4, .gif, or a folder for PNG frames"
    )
    p.add_argument("--no-video", action="store_true", help="simulate and report only")
    p.add_argument(
        "--viewer",
        action="store_true",
        help="drive the push live in MuJoCo's interactive viewer (needs a display)",
    )
    p.add_argument("--width", type=int, default=640, help="video width (pixels)")
    p.add_argument("--height", type=int, default=480, help="video height (pixels)")
    p.add_argument("--view", type=float, default=3.0, help="m of floor shown, image height")
    p.add_argument("--settle", type=float, default=0.5, help="s simulated after the segment ends")
    p.add_argument(
        "--max-time", type=float, default=None, help="s, stop the run early (short clips, tests)"
    )
    p.add_argument("--seed", type=int, default=0, help="simulator and controller seed")
    p.add_argument("--samples", type=int, default=None, help="MPPI samples (default MppiParams)")
    p.add_argument(
        "--tolerance", type=float, default=0.1, help="m, final object error counted as success"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    args.scenario = args.scenario or args.scenario_flag
    if args.scenario is None:
        parser.error("the scenario is required (e.g. carpush render scenarios/case1.toml)")
    if not args.no_video and not args.viewer:
        from carpush_common.errors import CarpushError
        from services.report import ensure_writable

        out = Path(args.out)
        try:  # before simulating, not after
            ensure_writable(out if out.suffix == "" else out.parent)
        except CarpushError as err:
            print(f"carpush render: {err}", file=sys.stderr)
            return 2

    import dataclasses

    import numpy as np
    import torch

    torch.set_num_threads(1)

    from carpush_common.config import load_scenario
    from carpush_common.control import CarController, SegmentReference, formation_offsets
    from carpush_common.control.params import MppiParams
    from carpush_common.errors import CarpushError
    from carpush_common.geometry import relative
    from carpush_common.planning.pipeline import make_plan
    from carpush_common.sim import Simulator, car_poses_for_contacts
    from carpush_common.sim.params import SimParams

    try:
        scenario = load_scenario(args.scenario)
        plan = make_plan(scenario)
    except CarpushError as err:
        print(f"carpush render: {err}", file=sys.stderr)
        return 2
    if not 0 <= args.segment < len(plan.segments):
        print(
            f"carpush render: --segment {args.segment} out of range (plan has "
            f"{len(plan.segments)} segments)",
            file=sys.stderr,
        )
        return 2
    seg = plan.segments[args.segment]
    car = scenario.robots.car
    n = scenario.robots.count
    contacts = sorted(seg.contacts, key=lambda c: c.robot)
    if len(contacts) != n:
        print(f"carpush render: segment has {len(contacts)} contacts for {n} cars", file=sys.stderr)
        return 2

    try:
        params = MppiParams()
        if args.samples is not None:
            params = dataclasses.replace(params, num_samples=args.samples)
        sim_params = SimParams()
        if abs(sim_params.control_period - params.dt) > 1e-9:
            params = dataclasses.replace(params, dt=sim_params.control_period)
        sim = Simulator(scenario, sim_params)
        sim.reset(args.seed, car_poses_for_contacts(contacts, seg.start_pose, car), seg.start_pose)
        refs = [SegmentReference(seg, c, car) for c in contacts]
        ctls = [CarController(car, params, seed=args.seed * 1000 + i) for i in range(n)]
        for i, ctl in enumerate(ctls):
            ctl.set_reference(refs[i], formation_offsets(contacts, car, i))
    except CarpushError as err:
        print(f"carpush render: {err}", file=sys.stderr)
        return 2

    if args.viewer:
        from carpush_common.sim.render import display_available, view

        def drive(world: Simulator) -> list[tuple[float, float]]:
            poses = world.car_poses()
            return [
                ctl.command(poses[i], world.time, {j: tuple(poses[j]) for j in range(n) if j != i})
                for i, ctl in enumerate(ctls)
            ]

        if not display_available():
            print(
                "carpush render: no display: the interactive viewer needs DISPLAY or "
                f"WAYLAND_DISPLAY; write a video instead: carpush render {args.scenario} "
                "--out push.mp4",
                file=sys.stderr,
            )
            return 2
        try:
            view(sim, drive)
        except CarpushError as err:
            print(f"carpush render: {err}", file=sys.stderr)
            return 2
        return 0

    renderer = video = None
    if not args.no_video:
        from carpush_common.mission.plan_legs import sample_plan_path
        from carpush_common.sim.render import (
            SimRenderer,
            VideoWriter,
            annotate,
            push_caption,
            scenario_overlay,
        )

        goal = scenario.object.goal
        overlay = scenario_overlay(goal, scenario.object.size, sample_plan_path(plan))
        title = f"{scenario.name}  segment {args.segment + 1}/{len(plan.segments)}"

        def frame(r: SimRenderer) -> np.ndarray:
            return annotate(
                r.frame(overlay), push_caption(title, sim.time, sim.object_pose(), goal)
            )

        try:
            renderer = SimRenderer(sim, args.width, args.height, view_size=args.view)
            video = VideoWriter(Path(args.out), fps=1.0 / sim_params.control_period)
        except CarpushError as err:
            if renderer is not None:
                renderer.close()
            print(f"carpush render: {err}", file=sys.stderr)
            return 2
        video.add(frame(renderer))
    control_s: list[float] = []
    max_gap = 0.0
    stop = seg.duration + args.settle
    if args.max_time is not None:
        stop = min(stop, args.max_time)
    try:
        while sim.time < stop - 1e-9:
            t = sim.time
            poses = sim.car_poses()
            others = {j: tuple(poses[j]) for j in range(n)}
            cmds = []
            for i, ctl in enumerate(ctls):
                t0 = time.perf_counter()
                cmds.append(ctl.command(poses[i], t, {j: p for j, p in others.items() if j != i}))
                control_s.append(time.perf_counter() - t0)
            sim.step(cmds)
            obj = sim.object_pose()
            poses = sim.car_poses()
            if sim.time <= seg.duration:
                for i, c in enumerate(contacts):
                    gap = (
                        relative(obj.tolist(), poses[i].tolist())[0] - c.car_pose_in_object(car)[0]
                    )
                    max_gap = max(max_gap, abs(gap))
            if video is not None and renderer is not None:
                video.add(frame(renderer))
    finally:
        if video is not None:
            video.close()
        if renderer is not None:
            renderer.close()

    obj = sim.object_pose()
    end = refs[0].object_poses(np.array([sim.time]))[0]  # the segment's end pose after it ends
    err_xy = math.hypot(obj[0] - end[0], obj[1] - end[1])
    err_th = abs(math.remainder(obj[2] - end[2], 2 * math.pi))
    print(
        f"{scenario.name} segment {args.segment} ({seg.kind}, {seg.length:.2f} m, "
        f"{seg.duration:.1f} s), {sim.time:.1f} s simulated: object error against the plan "
        f"{err_xy * 100:.1f} cm, "
        f"{math.degrees(err_th):.2f} deg; largest bumper gap {max_gap * 1000:.1f} mm; "
        f"MPPI {params.num_samples} samples, median {np.median(control_s or [math.nan]) * 1e3:.2f} ms per car step"
    )
    if video is not None:
        print(f"video: {args.out} ({video.frames} frames at {video.fps:g} fps)")
    return 0 if err_xy <= args.tolerance else 1


if __name__ == "__main__":
    sys.exit(main())
