"""The plan: constant-twist segments of the object's path with their contacts and forces.

This is the data model behind ``plan.json`` (README, "plan.json"). Frames: poses in the world;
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
from carpush_common.geometry import Pose, compose

SEGMENT_KINDS = ("straight", "left", "right")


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
    """

    kind: str
    start_pose: Pose
    end_pose: Pose
    length: float
    radius: float | None
    twist: tuple[float, float, float]
    wrench: tuple[float, float, float] | None = None
    contacts: tuple[Contact, ...] = ()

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
        )


@dataclass(frozen=True)
class Plan:
    """The full offline result for a scenario: radii, segments, and how long each stage took."""

    scenario: str
    r_min_car: float
    r_min_object: float
    segments: tuple[Segment, ...]
    timing: Mapping[str, float] = field(default_factory=dict)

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
        )
