"""A plan as the mission runs it: its legs (maximal runs of consecutive segments with the same
contacts), the planned object path, where the cars start, and the formation that pushes a leg
(its reference frame in the object, the speeds of a car riding rigidly with the object).

Poses are world ``(x m, y m, theta rad)`` unless named in the object frame; twists are the
object's body twist ``(vx m/s, vy m/s, w rad/s)``; pure, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from carpush_common.config import CarModel
from carpush_common.errors import CarpushError
from carpush_common.geometry import FloatArray, Pose, integrate_twist
from carpush_common.planning.plan import Contact, Plan, Segment

MIN_SEGMENT_DURATION = 1e-3  # s; shorter plan segments are skipped


@dataclass(frozen=True)
class Leg:
    """Consecutive plan segments ``first .. first + len(segments) - 1`` sharing ``contacts``."""

    first: int
    segments: tuple[Segment, ...]
    contacts: tuple[Contact, ...]
    indices: tuple[int, ...] = ()  # plan index of each of ``segments``

    @property
    def duration(self) -> float:
        return sum(s.duration for s in self.segments)


def formation_frame(contacts: Sequence[Contact], size: Sequence[float], car: CarModel) -> Pose:
    """The formation's reference pose in the object frame for cars pushing with ``contacts`` (all
    on one face of a box of body extents ``size``): the middle of their rear-axle line behind the
    face, heading along the face's inward normal. ``(x_axle, 0, 0)`` on the rear face."""
    nx, ny = contacts[0].normal
    # the face middle lies on the object's boundary along -normal from its centre
    depth = 0.5 * (abs(nx) * float(size[0]) + abs(ny) * float(size[1])) + car.bumper_front
    return (-depth * nx, -depth * ny, math.atan2(ny, nx))


def formation_speed(twist: Sequence[float], frame: Pose) -> float:
    """Speed (m/s) of the formation's reference point ``frame`` (object frame) along its heading
    for the object's body ``twist``: positive when the cars drive forwards."""
    vx, vy, w = (float(v) for v in twist)
    px, py, th = frame
    return (vx - w * py) * math.cos(th) + (vy + w * px) * math.sin(th)


def _same_contacts(a: Sequence[Contact], b: Sequence[Contact], tol: float = 1e-6) -> bool:
    if len(a) != len(b):
        return False
    ka = sorted(a, key=lambda c: c.robot)
    kb = sorted(b, key=lambda c: c.robot)
    return all(
        x.robot == y.robot
        and math.dist(x.point, y.point) <= tol
        and math.dist(x.normal, y.normal) <= tol
        for x, y in zip(ka, kb, strict=True)
    )


def split_legs(plan: Plan) -> list[Leg]:
    """The plan's segments grouped into legs of unchanged contacts; raises CarpushError when a
    segment has no contacts (the plan was not allocated)."""
    legs: list[Leg] = []
    for i, seg in enumerate(plan.segments):
        if not seg.contacts:
            raise CarpushError(f"segment {i} has no contacts: the plan was not allocated")
        if seg.duration < MIN_SEGMENT_DURATION and len(plan.segments) > 1:
            continue  # a zero-length piece of a Dubins word: nothing to push
        if legs and _same_contacts(legs[-1].contacts, seg.contacts):
            last = legs[-1]
            legs[-1] = Leg(last.first, (*last.segments, seg), last.contacts, (*last.indices, i))
        else:
            contacts = tuple(sorted(seg.contacts, key=lambda c: c.robot))
            legs.append(Leg(i, (seg,), contacts, (i,)))
    return legs


def sample_plan_path(plan: Plan, step: float = 0.05) -> FloatArray:
    """The planned object poses (K, 3) along every segment, about every ``step`` m of path."""
    out: list[Pose] = []
    for seg in plan.segments:
        n = max(1, math.ceil(seg.length / step))
        dur = seg.duration
        for k in range(n):
            out.append(integrate_twist(seg.start_pose, seg.twist, dur * k / n))
    if plan.segments:
        out.append(plan.segments[-1].end_pose)
    return np.array(out, dtype=float).reshape(-1, 3)


def initial_car_poses(plan: Plan, car: CarModel, gap: float = 0.02) -> FloatArray:
    """Rear-axle start poses (N, 3): each car ``gap`` m behind its first contact (bumper not
    touching), for the object at the plan's start."""
    legs = split_legs(plan)
    first = legs[0]
    start = first.segments[0].start_pose
    out = np.empty((len(first.contacts), 3))
    for c in first.contacts:
        x, y, th = c.car_pose(start, car)
        out[c.robot] = (x - gap * math.cos(th), y - gap * math.sin(th), th)
    return out


def car_speed(twist: Sequence[float], car_in_object: Pose) -> float:
    """Rear-axle speed (m/s, positive forwards) along the heading of a car riding rigidly with
    the object at ``car_in_object`` (object frame), for the object's body ``twist``."""
    vx, vy, w = twist
    px, py, pth = car_in_object
    return (vx - w * py) * math.cos(pth) + (vy + w * px) * math.sin(pth)
