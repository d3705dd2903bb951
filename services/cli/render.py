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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from carpush_common.config import Scenario
    from carpush_common.control import CarController, SegmentReference
    from carpush_common.control.params import MppiParams
    from carpush_common.planning.plan import Contact, Plan, Segment
    from carpush_common.sim import Simulator
    from carpush_common.sim.params import SimParams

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


@dataclass
class _Push:
    """One plan segment's push, set up: the scenario, its plan and segment ``index``, the
    segment's contacts in car order, the simulator with the cars on them, the MPPI parameters
    and each car's reference and controller."""

    scenario: Scenario
    plan: Plan
    index: int
    contacts: list[Contact]
    sim: Simulator
    sim_params: SimParams
    params: MppiParams
    refs: list[SegmentReference]
    ctls: list[CarController]

    @property
    def seg(self) -> Segment:
        return self.plan.segments[self.index]


def _setup(args: argparse.Namespace) -> _Push:
    """Plan ``args.scenario`` and set its segment ``args.segment`` up; CarpushError."""
    import dataclasses

    from carpush_common.config import load_scenario
    from carpush_common.control import CarController, SegmentReference, formation_offsets
    from carpush_common.control.params import MppiParams
    from carpush_common.errors import CarpushError
    from carpush_common.planning.pipeline import make_plan
    from carpush_common.sim import Simulator, car_poses_for_contacts
    from carpush_common.sim.params import SimParams

    scenario = load_scenario(args.scenario)
    plan = make_plan(scenario)
    if not 0 <= args.segment < len(plan.segments):
        raise CarpushError(
            f"--segment {args.segment} out of range (plan has {len(plan.segments)} segments)"
        )
    seg = plan.segments[args.segment]
    car = scenario.robots.car
    n = scenario.robots.count
    contacts = sorted(seg.contacts, key=lambda c: c.robot)
    if len(contacts) != n:
        raise CarpushError(f"segment has {len(contacts)} contacts for {n} cars")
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
    return _Push(scenario, plan, args.segment, contacts, sim, sim_params, params, refs, ctls)


def _view(args: argparse.Namespace, push: _Push) -> int:
    """``--viewer``: drive the push live in MuJoCo's viewer."""
    from carpush_common.errors import CarpushError
    from carpush_common.sim.render import display_available, view

    ctls, n = push.ctls, len(push.ctls)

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
        view(push.sim, drive)
    except CarpushError as err:
        print(f"carpush render: {err}", file=sys.stderr)
        return 2
    return 0


class _Video:
    """The push's video: the scenario's overlay (goal, planned path) and a caption on each
    frame (``width`` x ``height`` pixels, ``view`` m of floor high), one frame per control
    period; CarpushError when it cannot be opened."""

    def __init__(self, args: argparse.Namespace, push: _Push) -> None:
        from carpush_common.errors import CarpushError
        from carpush_common.mission.plan_legs import sample_plan_path
        from carpush_common.sim.render import SimRenderer, VideoWriter, scenario_overlay

        scenario, sim = push.scenario, push.sim
        self.push = push
        self.goal = scenario.object.goal
        self.overlay = scenario_overlay(
            self.goal, scenario.object.size, sample_plan_path(push.plan)
        )
        self.title = f"{scenario.name}  segment {push.index + 1}/{len(push.plan.segments)}"
        self.renderer = SimRenderer(sim, args.width, args.height, view_size=args.view)
        try:
            self.writer = VideoWriter(Path(args.out), fps=1.0 / push.sim_params.control_period)
        except CarpushError:
            self.renderer.close()
            raise

    def add(self) -> None:
        """The simulator's current frame."""
        from carpush_common.sim.render import annotate, push_caption

        sim = self.push.sim
        frame = self.renderer.frame(self.overlay)
        self.writer.add(
            annotate(frame, push_caption(self.title, sim.time, sim.object_pose(), self.goal))
        )

    def close(self) -> None:
        self.writer.close()
        self.renderer.close()


def _simulate(
    args: argparse.Namespace, push: _Push, video: _Video | None
) -> tuple[list[float], float]:
    """Run the push to the segment's end plus ``--settle`` (at most ``--max-time``) s: each
    car's controller times (s) and the largest bumper gap (m) during the segment."""
    from carpush_common.geometry import relative

    sim, seg, contacts, ctls = push.sim, push.seg, push.contacts, push.ctls
    car, n = push.scenario.robots.car, len(ctls)
    control_s: list[float] = []
    max_gap = 0.0
    stop = seg.duration + args.settle
    if args.max_time is not None:
        stop = min(stop, args.max_time)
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
                gap = relative(obj.tolist(), poses[i].tolist())[0] - c.car_pose_in_object(car)[0]
                max_gap = max(max_gap, abs(gap))
        if video is not None:
            video.add()
    return control_s, max_gap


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

    import numpy as np
    import torch

    torch.set_num_threads(1)

    from carpush_common.errors import CarpushError

    try:
        push = _setup(args)
    except CarpushError as err:
        print(f"carpush render: {err}", file=sys.stderr)
        return 2
    if args.viewer:
        return _view(args, push)
    video = None
    if not args.no_video:
        try:
            video = _Video(args, push)
        except CarpushError as err:
            print(f"carpush render: {err}", file=sys.stderr)
            return 2
        video.add()
    try:
        control_s, max_gap = _simulate(args, push, video)
    finally:
        if video is not None:
            video.close()

    sim, seg, scenario = push.sim, push.seg, push.scenario
    obj = sim.object_pose()
    end = push.refs[0].object_poses(np.array([sim.time]))[0]  # the segment's end pose after it ends
    err_xy = math.hypot(obj[0] - end[0], obj[1] - end[1])
    err_th = abs(math.remainder(obj[2] - end[2], 2 * math.pi))
    print(
        f"{scenario.name} segment {args.segment} ({seg.kind}, {seg.length:.2f} m, "
        f"{seg.duration:.1f} s), {sim.time:.1f} s simulated: object error against the plan "
        f"{err_xy * 100:.1f} cm, "
        f"{math.degrees(err_th):.2f} deg; largest bumper gap {max_gap * 1000:.1f} mm; "
        f"MPPI {push.params.num_samples} samples, median {np.median(control_s or [math.nan]) * 1e3:.2f} ms per car step"
    )
    if video is not None:
        print(f"video: {args.out} ({video.writer.frames} frames at {video.writer.fps:g} fps)")
    return 0 if err_xy <= args.tolerance else 1


if __name__ == "__main__":
    sys.exit(main())
