"""Each bumper on its face while a leg is pushed, and the re-grasps a slide has cost the mission.

While the cars push, :meth:`ContactWatch.check` measures every bumper against its contact on the
object as it lies: how far it has slid along the face since the push began (its first pushing
tick, or the last re-grasp; ``Contact.bumper_offset``) and how far it stands off the face. A
slide past ``MissionParams.contact_slip_limit`` is an event (:class:`Slid`): with feedback the
mission re-grasps, at most ``max_regrasps`` times (:meth:`ContactWatch.slip_verdict` keeps the
count); then, and open loop at once, it fails (``slip: car 1 slid 5.2 cm along the face ...``).
A bumper more than ``contact_gap_limit`` off its face for ``contact_loss_time`` is a lost
contact (:class:`Lost`). Lengths in m, times in s (sim time), poses world ``(x, y, theta)``;
pure, no I/O. The mission (``carpush_common.mission.legs``) acts on what it says.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from carpush_common.config import CarModel
from carpush_common.geometry import FloatArray, Pose, relative
from carpush_common.mission.params import MissionParams
from carpush_common.planning.plan import Contact


@dataclass(frozen=True)
class Slid:
    """Car ``car``'s bumper slid ``slide`` m along its face (signed as ``Contact.bumper_offset``),
    past the slip limit."""

    car: int
    slide: float


@dataclass(frozen=True)
class Lost:
    """Car ``car``'s bumper has stood ``gap`` m off its face for ``duration`` s, at least the
    contact loss time."""

    car: int
    gap: float
    duration: float


class ContactWatch:
    """The slides and gaps of the ``n_cars`` bumpers of a mission, push after push, and its
    re-grasps.

    ``max_slide``: the largest slide (m) along a face so far (any car, any leg); ``regrasps``:
    why each re-grasp was made (``"car 1 slid 5.2 cm ..."``).
    """

    def __init__(self, car: CarModel, n_cars: int, params: MissionParams) -> None:
        self.car = car
        self.n_cars = n_cars
        self.params = params
        self._gap_since: list[float | None] = [None] * n_cars
        # each bumper's place along its face (m, Contact.bumper_offset) when the leg's push began
        self._slide_from: list[float | None] = [None] * n_cars
        self.max_slide = 0.0
        self.regrasps: list[str] = []

    def begin_push(self) -> None:
        """A push begins (a leg's, or the one after a re-grasp): slides count from its first tick."""
        self._gap_since = [None] * self.n_cars
        self._slide_from = [None] * self.n_cars

    def forget_gaps(self) -> None:
        """The push resumes after a hold: a gap counts again from now."""
        self._gap_since = [None] * self.n_cars

    def check(
        self, contacts: Sequence[Contact], cars: FloatArray, object_pose: Pose, t: float
    ) -> Slid | Lost | None:
        """Every bumper at sim time ``t`` (s), car by car in ``contacts`` order, for the rear-axle
        poses ``cars`` (N, 3) and the measured ``object_pose``: the first slide past the slip
        limit or lost contact, None when every bumper holds."""
        p = self.params
        for c in contacts:
            slide = self.slide(c, tuple(cars[c.robot]), object_pose)
            if abs(slide) > p.contact_slip_limit:
                return Slid(c.robot, slide)
            gap = self.gap(c, tuple(cars[c.robot]), object_pose)
            if gap > p.contact_gap_limit:
                since = self._gap_since[c.robot]
                if since is None:
                    self._gap_since[c.robot] = t
                elif t - since >= p.contact_loss_time:
                    return Lost(c.robot, gap, t - since)
            else:
                self._gap_since[c.robot] = None
        return None

    def slide(self, contact: Contact, car_pose: Pose, object_pose: Pose) -> float:
        """How far (m, signed as ``Contact.bumper_offset``) the car's bumper has slid along its
        face since the push began (its first pushing tick, or the last re-grasp)."""
        along, _ = contact.bumper_offset(object_pose, car_pose, self.car)
        start = self._slide_from[contact.robot]
        if start is None:
            self._slide_from[contact.robot] = along
            return 0.0
        self.max_slide = max(self.max_slide, abs(along - start))
        return along - start

    def gap(self, contact: Contact, car_pose: Pose, object_pose: Pose) -> float:
        """Distance (m) from the car's bumper face to its contact face along the face normal
        (positive: the bumper is off the face)."""
        q = relative(object_pose, car_pose)
        bx = q[0] + self.car.bumper_front * math.cos(q[2])
        by = q[1] + self.car.bumper_front * math.sin(q[2])
        nx, ny = contact.normal
        return (contact.point[0] - bx) * nx + (contact.point[1] - by) * ny

    def slip_verdict(self, slid: Slid, leg: int, may_regrasp: bool) -> str | None:
        """What a slide past the limit in leg ``leg`` costs: None for a re-grasp (counted in
        ``regrasps``; only where ``may_regrasp``, the feedback's, and ``max_regrasps`` times at
        most), else the mission's failure reason, naming the car and how far it slid."""
        p = self.params
        what = (
            f"car {slid.car} slid {abs(slid.slide) * 100:.1f} cm along the face "
            f"(limit {p.contact_slip_limit * 100:.1f} cm) in leg {leg}"
        )
        if not may_regrasp or len(self.regrasps) >= p.max_regrasps:
            done = f"; {len(self.regrasps)} re-grasps before" if self.regrasps else ""
            return f"slip: {what}{done}"
        self.regrasps.append(what)
        return None
