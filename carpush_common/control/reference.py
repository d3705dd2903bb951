"""Timed references for one car: rear-axle pose, speed and path curvature as functions of time.

Poses are world ``(x, y, theta)`` of the car's rear-axle middle (m, rad); speeds are the signed
rear-axle speed along the car's heading (m/s); curvature is ``dtheta/ds`` (1/m, positive turning
left). Times are seconds on the reference's own clock. Everything here is numpy.

Outside its time span a reference holds its first / last pose with zero speed and zero curvature.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from carpush_common.config import CarModel
from carpush_common.errors import ControlError
from carpush_common.geometry import (
    FloatArray,
    Pose,
    compose_many,
    integrate_twist_many,
    relative,
    wrap_angles,
)
from carpush_common.planning.plan import Contact, Segment


@dataclass(frozen=True)
class ReferenceSample:
    """A reference sampled at ``n`` times: ``poses`` (n, 3), ``speeds`` (n,), ``curvatures`` (n,)."""

    poses: FloatArray
    speeds: FloatArray
    curvatures: FloatArray


class Reference(Protocol):
    """What the controller needs from a reference."""

    @property
    def start_time(self) -> float:
        """First time (s) of the reference."""
        ...

    @property
    def end_time(self) -> float:
        """Last time (s); later times hold the end pose with zero speed."""
        ...

    def sample(self, times: FloatArray) -> ReferenceSample:
        """The reference at ``times`` (n,), s."""
        ...


@dataclass(frozen=True)
class TimedReference:
    """A reference given at sample ``times`` (T,) s, strictly increasing, with ``poses`` (T, 3),
    ``speeds`` (T,) m/s and optional ``curvatures`` (T,) 1/m; linear interpolation in between
    (headings along the shorter way). Without curvatures they are estimated from the poses
    (``dtheta / ds``, ``ds`` negative where the speed is).
    A single sample is a pose to hold (zero speed). The fields match the wire message
    ``carpush_common.fleet.messages.SegmentReference``.
    """

    times: FloatArray
    poses: FloatArray
    speeds: FloatArray
    curvatures: FloatArray | None = None

    def __post_init__(self) -> None:
        times = np.asarray(self.times, dtype=float)
        poses = np.asarray(self.poses, dtype=float)
        speeds = np.asarray(self.speeds, dtype=float)
        n = times.shape[0] if times.ndim == 1 else -1
        if n < 1:
            raise ControlError(
                f"times: need a 1-D array of 1 or more times, got shape {times.shape}"
            )
        if poses.shape != (n, 3) or speeds.shape != (n,):
            raise ControlError(
                f"poses must be ({n}, 3) and speeds ({n},), got {poses.shape} and {speeds.shape}"
            )
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(poses))):
            raise ControlError("times and poses must be finite")
        if not np.all(np.isfinite(speeds)):
            raise ControlError("speeds must be finite")
        if np.any(np.diff(times) <= 0.0):
            raise ControlError("times must be strictly increasing")
        headings = np.unwrap(poses[:, 2])
        if n == 1:
            # One sample: a pose to hold. Duplicated so interpolation needs no special case.
            times = np.array([times[0], times[0] + 1.0])
            poses = np.repeat(poses, 2, axis=0)
            speeds = np.zeros(2)
            headings = np.repeat(headings, 2)
            n = 2
            curv = np.zeros(2)
        elif self.curvatures is None:
            # ds signed by the speed, so that a reversing car steers atan(L curvature) too.
            steps = np.hypot(np.diff(poses[:, 0]), np.diff(poses[:, 1]))
            steps = np.where(speeds[:-1] < 0.0, -steps, steps)
            dth = np.diff(headings)
            moved = np.abs(steps) > 1e-9
            k_mid = np.where(moved, dth / np.where(moved, steps, 1.0), 0.0)
            curv = np.empty(n)
            curv[0], curv[-1] = k_mid[0], k_mid[-1]
            curv[1:-1] = 0.5 * (k_mid[1:] + k_mid[:-1])
        else:
            curv = np.asarray(self.curvatures, dtype=float)
            if curv.shape != (n,) or not np.all(np.isfinite(curv)):
                raise ControlError(f"curvatures must be finite with shape ({n},), got {curv.shape}")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "speeds", speeds)
        object.__setattr__(self, "curvatures", curv)
        # Columns x, y, unwrapped heading, speed, curvature, interpolated together.
        table = np.column_stack([poses[:, 0], poses[:, 1], headings, speeds, curv])
        object.__setattr__(self, "_table", table)

    @property
    def start_time(self) -> float:
        return float(self.times[0])

    @property
    def end_time(self) -> float:
        return float(self.times[-1])

    def sample(self, times: FloatArray) -> ReferenceSample:
        t = np.asarray(times, dtype=float)
        table: FloatArray = self._table  # type: ignore[attr-defined]
        # Binary search, not np.interp: long references are sampled every control step.
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, self.times.shape[0] - 2)
        t0, t1 = self.times[i], self.times[i + 1]
        frac = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)[..., None]
        row = table[i] + frac * (table[i + 1] - table[i])
        inside = (t >= self.times[0]) & (t <= self.times[-1])
        poses = np.stack([row[..., 0], row[..., 1], wrap_angles(row[..., 2])], axis=-1)
        speeds = np.where(inside, row[..., 3], 0.0)
        curvatures = np.where(inside, row[..., 4], 0.0)
        return ReferenceSample(poses, speeds, curvatures)


def circle_reference(
    center: Sequence[float],
    radius: float,
    speed: float,
    duration: float,
    start_angle: float = 0.0,
    left: bool = True,
    step: float = 0.01,
) -> TimedReference:
    """A car driving a circle of ``radius`` (m) about ``center`` at constant ``speed`` (m/s, > 0)
    for ``duration`` s, starting at polar angle ``start_angle`` (rad); counter-clockwise when
    ``left``. Sampled every ``step`` s with exact curvature ``+/-1/radius``.
    """
    if not all(math.isfinite(v) and v > 0.0 for v in (radius, speed, duration, step)):
        raise ControlError(
            "radius, speed, duration and step must be finite and > 0, "
            f"got {radius}, {speed}, {duration}, {step}"
        )
    n = max(2, math.ceil(duration / step) + 1)
    times = np.linspace(0.0, duration, n)
    sign = 1.0 if left else -1.0
    angle = start_angle + sign * speed / radius * times
    poses = np.stack(
        [
            center[0] + radius * np.cos(angle),
            center[1] + radius * np.sin(angle),
            wrap_angles(angle + sign * math.pi / 2),
        ],
        axis=-1,
    )
    return TimedReference(times, poses, np.full(n, speed), np.full(n, sign / radius))


class SegmentReference:
    """One car's reference while the team pushes the object along a plan ``segment``.

    The car's rear axle rides rigidly with the object: ``pose(t) = object_pose(t) *
    contact.car_pose_in_object(car)`` with ``object_pose(t) = integrate_twist(segment.start_pose,
    segment.twist, t - t0)``. ``t0`` (s) is the time the segment starts on the caller's clock.
    Speed is the rear-axle velocity along the car's heading; curvature the object's yaw rate over it.
    """

    def __init__(self, segment: Segment, contact: Contact, car: CarModel, t0: float = 0.0) -> None:
        if not math.isfinite(t0):
            raise ControlError(f"t0 must be finite, got {t0}")
        self.segment = segment
        self.contact = contact
        self.car = car
        self.t0 = float(t0)
        self.car_in_object: Pose = contact.car_pose_in_object(car)
        vx, vy, w = segment.twist
        px, py, pth = self.car_in_object
        # Velocity of the rear-axle point in the object frame, projected on the car's heading.
        ux, uy = vx - w * py, vy + w * px
        self.car_speed = ux * math.cos(pth) + uy * math.sin(pth)
        self.car_curvature = w / self.car_speed if abs(self.car_speed) > 1e-9 else 0.0
        self._duration = segment.duration

    @property
    def start_time(self) -> float:
        return self.t0

    @property
    def end_time(self) -> float:
        return self.t0 + self._duration

    def object_poses(self, times: FloatArray) -> FloatArray:
        """Planned object poses (n, 3) at ``times`` (n,), held at the segment's ends outside it."""
        tau = np.clip(np.asarray(times, dtype=float) - self.t0, 0.0, self._duration)
        return integrate_twist_many(self.segment.start_pose, self.segment.twist, tau)

    def sample(self, times: FloatArray) -> ReferenceSample:
        t = np.asarray(times, dtype=float)
        poses = compose_many(self.object_poses(t), np.asarray(self.car_in_object))
        inside = (t >= self.t0) & (t <= self.t0 + self._duration)
        speeds = np.where(inside, self.car_speed, 0.0)
        curvatures = np.where(inside, self.car_curvature, 0.0)
        return ReferenceSample(poses, speeds, curvatures)


def formation_offsets(contacts: Sequence[Contact], car: CarModel, robot: int) -> dict[int, Pose]:
    """Desired pose of car ``robot`` in each other car's rear-axle frame, from the contacts
    (all in the object frame): ``{j: relative(pose_j, pose_robot)}`` for every other contact ``j``.
    """
    poses: Mapping[int, Pose] = {c.robot: c.car_pose_in_object(car) for c in contacts}
    if robot not in poses:
        raise ControlError(f"no contact for robot {robot} (contacts for {sorted(poses)})")
    return {j: relative(p, poses[robot]) for j, p in poses.items() if j != robot}
