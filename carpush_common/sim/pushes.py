"""One planned push of the whole team in MuJoCo, every car under its own MPPI controller, with the
bumpers' contact measured every tick (the composite-contact proof of issue 12).

The controllers are those of ``carpush run`` (:class:`~carpush_common.control.CarController`,
``MppiParams()`` by default, each car given the others' poses for its formation term), the world
that of ``carpush sim`` (``SimParams()`` by default: wheeled cars, the object on its grid of
support spheres). Frames: world poses; slips and gaps in m, forces in N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from carpush_common.config import Scenario
from carpush_common.control import CarController, SegmentReference, formation_offsets
from carpush_common.control.params import MppiParams
from carpush_common.errors import SimulationError
from carpush_common.geometry import FloatArray, integrate_twist
from carpush_common.mission.metrics import longest_run_above
from carpush_common.planning.allocation import allocate_segments
from carpush_common.planning.mechanics import composite_holds, object_faces
from carpush_common.planning.plan import Segment
from carpush_common.sim.params import SimParams
from carpush_common.sim.world import Simulator, car_poses_for_contacts

SETTLE = 0.5  # s at the start while the bumpers settle onto the face, not measured


def arc_segment(scenario: Scenario, radius: float, sign: float, turn: float) -> Segment:
    """A rear-face arc of the formation's reference point at ``radius`` (m) turning the object by
    ``turn`` rad (left for ``sign`` > 0) from ``scenario.object.start`` at ``car.push_speed``, with
    the contacts and forces allocation picks for it as a one-segment plan
    (:func:`~carpush_common.planning.allocation.allocate_segments`, ``scenario.planner.stability``)."""
    car = scenario.robots.car
    x_axle = -scenario.object.size[0] / 2 - car.bumper_front
    v = car.push_speed
    w = math.copysign(v / radius, sign)
    twist = (v, -w * x_axle, w)
    duration = turn / abs(w)
    start = scenario.object.start
    speed = math.hypot(twist[0], twist[1])
    seg = Segment(
        "left" if sign > 0 else "right",
        start,
        integrate_twist(start, twist, duration),
        speed * duration,
        speed / abs(w),
        twist,
    )
    return allocate_segments((seg,), scenario)[0]


@dataclass(frozen=True)
class PushTrace:
    """Per tick after :data:`SETTLE`, K ticks, N cars (robot order): ``t`` (K,) s; ``slip`` (K, N)
    m, each bumper middle along its face from its planned contact (the face tangent's
    direction); ``gap`` (K, N) m off the face; ``holds`` (K,) the composite contact of the bumpers
    where they are keeps the rotation centre (which rides with the cars) in its stable set, every
    bumper middle on the face (:func:`~carpush_common.planning.mechanics.composite_holds`); ``forces``
    (K, N) N; ``object_final`` the object's pose at the end; ``arc`` (K,) m travelled by the
    formation's reference point so far."""

    t: FloatArray
    slip: FloatArray
    gap: FloatArray
    holds: FloatArray
    forces: FloatArray
    object_final: FloatArray
    arc: FloatArray

    def longest_gap_run(self, threshold: float, dt: float) -> float:
        """Longest time (s) any bumper stayed more than ``threshold`` m off its face."""
        return longest_run_above(self.gap, threshold, dt)


def push_segment(
    scenario: Scenario,
    seg: Segment,
    seed: int = 0,
    sim_params: SimParams | None = None,
    mppi: MppiParams | None = None,
) -> PushTrace:
    """Every car on its contact of ``seg`` (rear-axle poses from the contacts), then each under
    its own MPPI controller along the segment, measured every tick."""
    car = scenario.robots.car
    n = scenario.robots.count
    contacts = sorted(seg.contacts, key=lambda c: c.robot)
    if len(contacts) != n:
        raise SimulationError(f"segment has {len(contacts)} contacts for {n} cars")
    face = next(f for f in object_faces(scenario.object.size) if f.normal == contacts[0].normal)
    tangent = np.array(face.tangent)
    lateral = np.array([np.subtract(c.point, face.middle) @ tangent for c in contacts])
    vx, vy, w = seg.twist
    icr_lateral: float | None = None
    if abs(w) > 1e-12:
        icr_lateral = float((np.array([-vy / w, vx / w]) - np.array(face.middle)) @ tangent)
    params = sim_params if sim_params is not None else SimParams()
    sim = Simulator(scenario, params)
    sim.reset(seed, car_poses_for_contacts(contacts, seg.start_pose, car), seg.start_pose)
    mp = mppi if mppi is not None else MppiParams()
    ctls = [CarController(car, mp, seed=seed * 100 + i) for i in range(n)]
    for i, ctl in enumerate(ctls):
        ctl.set_reference(
            SegmentReference(seg, contacts[i], car), formation_offsets(contacts, car, i)
        )
    speed = car.push_speed
    rows: dict[str, list[Any]] = {k: [] for k in ("t", "slip", "gap", "holds", "forces", "arc")}
    while sim.time < seg.duration - 1e-9:
        t = sim.time
        poses = sim.car_poses()
        sim.step(
            [
                ctl.command(poses[i], t, {j: poses[j] for j in range(n) if j != i})
                for i, ctl in enumerate(ctls)
            ]
        )
        if sim.time < SETTLE:
            continue
        obj = tuple(float(v) for v in sim.object_pose())
        poses = sim.car_poses()
        offsets = np.array(
            [c.bumper_offset(obj, tuple(poses[i]), car) for i, c in enumerate(contacts)]
        )
        slip = offsets[:, 0]
        ok = composite_holds(
            scenario.object.size,
            face,
            lateral + slip,
            car.bumper_width,
            scenario.robots.mu_contact,
            car.bumper_front,
            None if icr_lateral is None else icr_lateral + float(slip.mean()),
        )
        rows["t"].append(sim.time)
        rows["slip"].append(slip)
        rows["gap"].append(offsets[:, 1])
        rows["holds"].append(ok)
        rows["forces"].append(sim.bumper_forces())
        rows["arc"].append(min(sim.time, seg.duration) * speed)
    return PushTrace(
        t=np.array(rows["t"]),
        slip=np.array(rows["slip"]).reshape(-1, n),
        gap=np.array(rows["gap"]).reshape(-1, n),
        holds=np.array(rows["holds"], dtype=bool),
        forces=np.array(rows["forces"]).reshape(-1, n),
        object_final=np.asarray(sim.object_pose(), dtype=float),
        arc=np.array(rows["arc"]),
    )
