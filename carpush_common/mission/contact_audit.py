"""The bumpers' contact during a recorded mission: slip along the face, gap, and whether the
composite contact held, from the fleet's own messages (a ``carpush run`` recording, decoded);
and the clearance of the cars' bodies while they reposition (:func:`audit_repositioning`).

For every tick inside a leg's pushing window (from its first push reference's start to its last
one's end, less ``settle`` s at both ends: the bumpers settle onto the face, and the object slides
on a little when the cars brake into the end of a leg), the contacts are those of the plan
segment the push references name (the leg's first, see :func:`carpush_common.mission.legs.split_legs`)
and the rotation centre that of the segment the latest mission status names (sent every 0.5 s,
so it lags a segment boundary by up to that). Pure: no I/O.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from carpush_common.config import Scenario
from carpush_common.fleet.messages import (
    CarState,
    Message,
    MissionStatus,
    ObjectState,
    SegmentReference,
)
from carpush_common.geometry import (
    FloatArray,
    centered_rectangle,
    polygons_overlap,
    rectangle,
    transform_points,
)
from carpush_common.mission.metrics import longest_run_above
from carpush_common.planning.mechanics import composite_holds, object_faces
from carpush_common.planning.plan import Plan


@dataclass(frozen=True)
class ContactAudit:
    """Per audited tick (K ticks, N cars in robot order): ``t`` (K,) s; ``slip`` and ``gap``
    (K, N) m (:meth:`carpush_common.planning.plan.Contact.bumper_offset`); ``holds`` (K,) bool
    (:func:`carpush_common.planning.mechanics.composite_holds`); ``dt`` the tick (s)."""

    t: FloatArray
    slip: FloatArray
    gap: FloatArray
    holds: FloatArray
    dt: float

    def longest_gap_run(self, threshold: float) -> float:
        """Longest time (s) any bumper stayed more than ``threshold`` m off its face."""
        return longest_run_above(self.gap, threshold, self.dt)


def audit_contacts(
    scenario: Scenario, plan: Plan, messages: Sequence[Message], settle: float = 0.5
) -> ContactAudit:
    """The contact audit of one mission's decoded ``messages`` (one trial) against its ``plan``."""
    car = scenario.robots.car
    n = scenario.robots.count
    faces = {f.normal: f for f in object_faces(scenario.object.size)}
    cars: dict[int, dict[int, tuple[float, float, float]]] = {}
    objects: dict[int, tuple[float, float, float]] = {}
    times: dict[int, float] = {}
    pushes: list[SegmentReference] = []
    status: list[tuple[float, int]] = []
    for m in messages:
        if isinstance(m, CarState):
            cars.setdefault(m.tick, {})[m.car] = m.pose
            times[m.tick] = m.t
        elif isinstance(m, ObjectState):
            objects[m.tick] = m.pose
        elif isinstance(m, SegmentReference) and m.phase == "push":
            pushes.append(m)
        elif isinstance(m, MissionStatus) and m.state == "pushing":
            status.append((m.t, m.segment))
    status.sort()
    # each leg's pushing window: from its first push reference's start to its last one's end
    windows: dict[int, tuple[float, float]] = {}
    for r in pushes:
        lo, hi = windows.get(r.segment, (np.inf, -np.inf))
        windows[r.segment] = (min(lo, float(r.times[0])), max(hi, float(r.times[-1])))
    rows_t, rows_slip, rows_gap, rows_holds = [], [], [], []
    ticks = sorted(t for t in objects if t in times and len(cars.get(t, {})) == n)
    for tick in ticks:
        t = times[tick]
        legs = [k for k, (lo, hi) in windows.items() if lo + settle <= t <= hi - settle]
        if not legs:
            continue
        leg_segment = legs[0]
        contacts = sorted(plan.segments[leg_segment].contacts, key=lambda c: c.robot)
        named = [s for ts, s in status if ts <= t]
        seg = plan.segments[named[-1] if named else leg_segment]
        face = faces[contacts[0].normal]
        tangent = np.array(face.tangent)
        obj = objects[tick]
        off = np.array([c.bumper_offset(obj, cars[tick][c.robot], car) for c in contacts])
        lateral = np.array([np.subtract(c.point, face.middle) @ tangent for c in contacts])
        vx, vy, w = seg.twist
        icr = None
        if abs(w) > 1e-12 and seg.face == face.name:
            icr = float((np.array([-vy / w, vx / w]) - np.array(face.middle)) @ tangent)
            icr += float(off[:, 0].mean())
        rows_t.append(t)
        rows_slip.append(off[:, 0])
        rows_gap.append(off[:, 1])
        rows_holds.append(
            composite_holds(
                scenario.object.size,
                face,
                lateral + off[:, 0],
                car.bumper_width,
                scenario.robots.mu_contact,
                car.bumper_front,
                icr,
            )
        )
    dt = float(np.median(np.diff([times[k] for k in ticks]))) if len(ticks) > 1 else 0.05
    return ContactAudit(
        t=np.array(rows_t),
        slip=np.array(rows_slip).reshape(-1, n),
        gap=np.array(rows_gap).reshape(-1, n),
        holds=np.array(rows_holds, dtype=bool),
        dt=dt,
    )


@dataclass(frozen=True)
class RepositionAudit:
    """The cars' bodies during a mission's repositioning moves: ``checked`` ticks where every
    car's and the object's pose were known; ``car_overlaps`` (tick, car a, car b) where two
    bodies overlapped; ``object_overlaps`` (tick, car) where a body (its bumper's front 1 cm
    trimmed: a bumper may touch the object as it arrives) overlapped the object; ``final_poses``
    the cars' poses (rear axle, m, m, rad, by car id) and the object's at the last checked tick."""

    checked: int
    car_overlaps: list[tuple[int, int, int]]
    object_overlaps: list[tuple[int, int]]
    final_poses: dict[int, tuple[float, float, float]]
    final_object_pose: tuple[float, float, float] | None


def audit_repositioning(
    scenario: Scenario,
    messages: Sequence[Message],
    settle: float = 0.2,
    phases: Sequence[str] = ("reposition",),
) -> RepositionAudit:
    """Whether the cars' bodies kept clear of each other and of the object on every tick of the
    repositioning moves in one mission's decoded ``messages``, from the first move's start to the
    last one's end, less ``settle`` s at both ends. ``phases``: the references' phases that count
    as such moves (``("position",)``: the first leg's, from wherever the cars started)."""
    car = scenario.robots.car
    n = scenario.robots.count
    half = car.chassis_width / 2
    body = rectangle(-car.chassis_rear, car.bumper_front, -half, half)
    trimmed = rectangle(-car.chassis_rear, car.bumper_front - 0.01, -half, half)
    obj = centered_rectangle(scenario.object.size[0], scenario.object.size[1])
    moves = [m for m in messages if isinstance(m, SegmentReference) and m.phase in phases]
    empty = RepositionAudit(0, [], [], {}, None)
    if not moves:
        return empty
    t_start = min(float(m.times[0]) for m in moves) + settle
    t_end = max(float(m.times[-1]) for m in moves) - settle
    cars: dict[int, dict[int, tuple[float, float, float]]] = {}
    objects: dict[int, tuple[float, float, float]] = {}
    for m in messages:
        if isinstance(m, CarState) and t_start < m.t < t_end:
            cars.setdefault(m.tick, {})[m.car] = m.pose
        elif isinstance(m, ObjectState):
            objects[m.tick] = m.pose
    ticks = sorted(t for t, poses in cars.items() if len(poses) == n and t in objects)
    car_overlaps: list[tuple[int, int, int]] = []
    object_overlaps: list[tuple[int, int]] = []
    for tick in ticks:
        poses = cars[tick]
        bodies = [transform_points(poses[i], body) for i in range(n)]
        for a, b in itertools.combinations(range(n), 2):
            if polygons_overlap(bodies[a], bodies[b]):
                car_overlaps.append((tick, a, b))
        o = transform_points(objects[tick], obj)
        for i in range(n):
            if polygons_overlap(transform_points(poses[i], trimmed), o):
                object_overlaps.append((tick, i))
    if not ticks:
        return empty
    last = ticks[-1]
    return RepositionAudit(len(ticks), car_overlaps, object_overlaps, cars[last], objects[last])
