"""The bumpers' contact during a recorded mission: slip along the face, gap, and whether the
composite contact held, from the fleet's own messages (a ``carpush run`` recording, decoded).

For every tick inside a leg's pushing window (from its first push reference's start to its last
one's end, less ``settle`` s at both ends: the bumpers settle onto the face, and the object slides
on a little when the cars brake into the end of a leg), the contacts are those of the plan
segment the push references name (the leg's first, see :func:`carpush_common.mission.split_legs`)
and the rotation centre that of the segment the latest mission status names (sent every 0.5 s,
so it lags a segment boundary by up to that). Pure: no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from carpush_common.config import Scenario
from carpush_common.geometry import FloatArray
from carpush_common.mechanics import composite_holds, object_faces
from carpush_common.messages import (
    CarState,
    Message,
    MissionStatus,
    ObjectState,
    SegmentReference,
)
from carpush_common.plan import Plan


@dataclass(frozen=True)
class ContactAudit:
    """Per audited tick (K ticks, N cars in robot order): ``t`` (K,) s; ``slip`` and ``gap``
    (K, N) m (:meth:`carpush_common.plan.Contact.bumper_offset`); ``holds`` (K,) bool
    (:func:`carpush_common.mechanics.composite_holds`); ``dt`` the tick (s)."""

    t: FloatArray
    slip: FloatArray
    gap: FloatArray
    holds: FloatArray
    dt: float

    def longest_gap_run(self, threshold: float) -> float:
        """Longest time (s) any bumper stayed more than ``threshold`` m off its face."""
        best = 0
        for i in range(self.gap.shape[1]):
            run = 0
            for g in self.gap[:, i]:
                run = run + 1 if g > threshold else 0
                best = max(best, run)
        return best * self.dt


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
