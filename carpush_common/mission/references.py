"""Timed references, as the mission sends them and a car follows them: times (K,) s, poses
(K, 3) world ``(x m, y m, theta rad)``, signed speeds (K,) m/s. :func:`sample_reference` reads
one at a time, :func:`straight_reference` drives a straight line; pure, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from carpush_common.geometry import FloatArray, Pose, wrap_angle


def sample_reference(
    times: FloatArray, poses: FloatArray, speeds: FloatArray, t: float
) -> tuple[Pose, float]:
    """A timed reference at time ``t``: linearly interpolated pose and speed; outside its span,
    the first or last pose at zero speed."""
    if t <= times[0]:
        p = poses[0]
        return (float(p[0]), float(p[1]), float(p[2])), 0.0
    if t >= times[-1]:
        p = poses[-1]
        return (float(p[0]), float(p[1]), float(p[2])), 0.0
    j = int(np.searchsorted(times, t)) - 1
    a = (t - times[j]) / (times[j + 1] - times[j])
    p0, p1 = poses[j], poses[j + 1]
    th = p0[2] + a * wrap_angle(float(p1[2] - p0[2]))
    pose = (
        float(p0[0] + a * (p1[0] - p0[0])),
        float(p0[1] + a * (p1[1] - p0[1])),
        wrap_angle(float(th)),
    )
    return pose, float(speeds[j] + a * (speeds[j + 1] - speeds[j]))


def straight_reference(
    start: Pose, goal: Pose, speed: float, t0: float, dt: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """From ``start`` to ``goal`` along the straight line at ``|speed|`` (signed by ``speed``),
    pose and heading interpolated linearly: times (K,), poses (K, 3), speeds (K,)."""
    dist = math.dist(start[:2], goal[:2])
    duration = max(dist / abs(speed), dt)
    n = max(2, math.ceil(duration / dt) + 1)
    a = np.linspace(0.0, 1.0, n)
    dth = wrap_angle(goal[2] - start[2])
    poses = np.stack(
        [
            start[0] + a * (goal[0] - start[0]),
            start[1] + a * (goal[1] - start[1]),
            (start[2] + a * dth + math.pi) % (2 * math.pi) - math.pi,
        ],
        axis=1,
    )
    speeds = np.full(n, speed if dist > 1e-9 else 0.0)
    speeds[-1] = 0.0
    return t0 + a * duration, poses, speeds
