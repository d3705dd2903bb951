"""The plan: constant-twist segments of the object's path with their contacts and forces.

This is the data model behind ``plan.json`` (docs/scenarios.md, "plan.json"). Frames: poses in the world;
``twist`` and ``wrench`` in the object's body frame (wrench about the object's centre); contact
``point`` and ``normal`` in the object's body frame, the normal pointing into the object.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from carpush_common.config import CarModel
from carpush_common.geometry import Pose, compose, relative

SEGMENT_KINDS = ("straight", "left", "right")
# the long faces the planner pushes from (carpush_common.planning.mechanics.object_faces names)
PUSHED_FACES = ("rear", "front")


@dataclass(frozen=True)
class Contact:
    """One car's bumper on the object and the force it applies.

    ``point``: bumper middle on the object's boundary, object frame (m).
    ``normal``: unit inward normal of the touched face, object frame.
    ``f_normal`` (N, >= 0) along ``normal``; ``f_tangent`` (N) along the normal rotated +90 degrees.
    """

    robot: int
    point: tuple[float, float]
    normal: tuple[float, float]
    f_normal: float
    f_tangent: float

    def car_pose_in_object(self, car: CarModel) -> Pose:
        """The car's rear-axle pose in the object frame while its bumper sits on this contact."""
        nx, ny = self.normal
        return (
            self.point[0] - car.bumper_front * nx,
            self.point[1] - car.bumper_front * ny,
            math.atan2(ny, nx),
        )

    def car_pose(self, object_pose: Sequence[float], car: CarModel) -> Pose:
        """The car's rear-axle pose in the world for the object at ``object_pose``."""
        return compose(object_pose, self.car_pose_in_object(car))

    def bumper_offset(
        self, object_pose: Sequence[float], car_pose: Sequence[float], car: CarModel
    ) -> tuple[float, float]:
        """Where the car's bumper middle is against this contact, for the object at
        ``object_pose`` and the car at ``car_pose`` (world): ``(slip, gap)`` in m, ``slip``
        along the face (the normal rotated +90 degrees, as ``f_tangent``) from ``point``, ``gap``
        off the face along the normal (positive: not touching)."""
        q = relative(object_pose, car_pose)
        bx = q[0] + car.bumper_front * math.cos(q[2])
        by = q[1] + car.bumper_front * math.sin(q[2])
        nx, ny = self.normal
        dx, dy = bx - self.point[0], by - self.point[1]
        return (-ny * dx + nx * dy, -(nx * dx + ny * dy))

    def to_dict(self) -> dict[str, Any]:
        return {
            "robot": self.robot,
            "point": list(self.point),
            "normal": list(self.normal),
            "f_normal": self.f_normal,
            "f_tangent": self.f_tangent,
        }

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Contact:
        return Contact(
            robot=int(d["robot"]),
            point=(float(d["point"][0]), float(d["point"][1])),
            normal=(float(d["normal"][0]), float(d["normal"][1])),
            f_normal=float(d["f_normal"]),
            f_tangent=float(d["f_tangent"]),
        )


@dataclass(frozen=True)
class Segment:
    """One constant-twist piece of the object's path.

    ``length``: arc length (m) travelled by the object's centre; ``radius``: the centre's distance
    from the rotation centre (m), None for straight segments. ``twist``: object body-frame velocity
    (m/s, m/s, rad/s) at the nominal push speed. ``wrench``: the limit-surface wrench (N, N, N m)
    that realises the twist; None until allocated. ``contacts``: one per car; empty until allocated.
    ``face``: the face the cars push ("rear": the object moves along body +x, the paper's
    formation; "front": along body -x). ``kind`` is the turn of the object's heading (left:
    counter-clockwise), whichever face pushes.
    """

    kind: str
    start_pose: Pose
    end_pose: Pose
    length: float
    radius: float | None
    twist: tuple[float, float, float]
    wrench: tuple[float, float, float] | None = None
    contacts: tuple[Contact, ...] = ()
    face: str = "rear"

    @property
    def duration(self) -> float:
        """Time (s) to run the segment at its twist."""
        speed = math.hypot(self.twist[0], self.twist[1])
        return self.length / speed if speed > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "start_pose": list(self.start_pose),
            "end_pose": list(self.end_pose),
            "length": self.length,
            "radius": self.radius,
            "twist": list(self.twist),
            "wrench": None if self.wrench is None else list(self.wrench),
            "contacts": [c.to_dict() for c in self.contacts],
            "face": self.face,
        }

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Segment:
        def pose(v: Sequence[Any]) -> Pose:
            return (float(v[0]), float(v[1]), float(v[2]))

        return Segment(
            kind=str(d["kind"]),
            start_pose=pose(d["start_pose"]),
            end_pose=pose(d["end_pose"]),
            length=float(d["length"]),
            radius=None if d.get("radius") is None else float(d["radius"]),
            twist=pose(d["twist"]),
            wrench=None if d.get("wrench") is None else pose(d["wrench"]),
            contacts=tuple(Contact.from_dict(c) for c in d.get("contacts", [])),
            face=str(d.get("face", "rear")),
        )


@dataclass(frozen=True)
class FaceChange:
    """A change of pushed face: a cusp in the object's path where the cars reposition round the
    object (CL-CBS) between segment ``after_segment`` and the next. ``object_pose``: where the
    object waits (world). ``estimated_duration``: the repositioning time (s) the planner charged
    (``planner.face_change_weight`` times the lower bound of
    :func:`carpush_common.planning.repositioning.face_change_time_bound`)."""

    after_segment: int
    object_pose: Pose
    from_face: str
    to_face: str
    estimated_duration: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "after_segment": self.after_segment,
            "object_pose": list(self.object_pose),
            "from_face": self.from_face,
            "to_face": self.to_face,
            "estimated_duration_s": self.estimated_duration,
        }

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> FaceChange:
        p = d["object_pose"]
        return FaceChange(
            after_segment=int(d["after_segment"]),
            object_pose=(float(p[0]), float(p[1]), float(p[2])),
            from_face=str(d["from_face"]),
            to_face=str(d["to_face"]),
            estimated_duration=float(d["estimated_duration_s"]),
        )


@dataclass(frozen=True)
class Plan:
    """The full offline result for a scenario: radii, segments, and how long each stage took.

    ``stability``: which bound ``r_min_object`` is ("composite" or "per_car", see
    :class:`carpush_common.planning.mechanics.FormationRadii`), ``stability_note`` why the composite bound
    was not used when it was asked for; ``r_min_per_car`` and ``r_min_composite`` (m) both bounds
    (None when unknown). ``face_changes``: the changes of pushed face between segments.
    """

    scenario: str
    r_min_car: float
    r_min_object: float
    segments: tuple[Segment, ...]
    timing: Mapping[str, float] = field(default_factory=dict)
    stability: str = "per_car"
    stability_note: str = ""
    r_min_per_car: float | None = None
    r_min_composite: float | None = None
    face_changes: tuple[FaceChange, ...] = ()

    @property
    def path_length(self) -> float:
        """Total arc length (m) of the object's centre."""
        return sum(s.length for s in self.segments)

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "r_min_car": self.r_min_car,
            "r_min_object": self.r_min_object,
            "path_length": self.path_length,
            "segments": [s.to_dict() for s in self.segments],
            "timing": dict(self.timing),
            "stability": self.stability,
            "stability_note": self.stability_note,
            "r_min_per_car": self.r_min_per_car,
            "r_min_composite": _finite_or_none(self.r_min_composite),
            "face_changes": [f.to_dict() for f in self.face_changes],
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Plan:
        return Plan(
            scenario=str(d["scenario"]),
            r_min_car=float(d["r_min_car"]),
            r_min_object=float(d["r_min_object"]),
            segments=tuple(Segment.from_dict(s) for s in d["segments"]),
            timing={k: float(v) for k, v in d.get("timing", {}).items()},
            stability=str(d.get("stability", "per_car")),
            stability_note=str(d.get("stability_note", "")),
            r_min_per_car=_float_or_none(d.get("r_min_per_car")),
            r_min_composite=_float_or_none(d.get("r_min_composite")),
            face_changes=tuple(FaceChange.from_dict(f) for f in d.get("face_changes", [])),
        )


def _float_or_none(v: Any) -> float | None:
    return None if v is None else float(v)


def _finite_or_none(v: float | None) -> float | None:
    """JSON has no infinity: an infinite radius (no composite bound) is written as null."""
    return None if v is None or not math.isfinite(v) else v
