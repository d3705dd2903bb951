"""Planar rigid-body geometry in SE(2).

Poses are ``(x, y, theta)`` with x, y in metres and theta in radians, counter-clockwise from the
world x axis. Twists are ``(vx, vy, omega)`` in the moving body's own frame (m/s, m/s, rad/s).
Polygons are ``(n, 2)`` float arrays of vertices in counter-clockwise order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

# the scalar SE(2) functions live in se2 (pure Python, for the onboard adapter); re-exported here
from carpush_common.se2 import Pose as Pose
from carpush_common.se2 import compose as compose
from carpush_common.se2 import integrate_twist as integrate_twist
from carpush_common.se2 import inverse as inverse
from carpush_common.se2 import relative as relative
from carpush_common.se2 import twist_between as twist_between
from carpush_common.se2 import wrap_angle as wrap_angle

if TYPE_CHECKING:
    from carpush_common.se2 import Vector

FloatArray = NDArray[np.float64]


def transform_points(pose: Vector, points: FloatArray) -> FloatArray:
    """Points ``(n, 2)`` given in the frame ``pose`` mapped to the parent frame, ``(n, 2)``."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rot = np.array([[c, -s], [s, c]])
    out: FloatArray = np.asarray(points, dtype=float) @ rot.T + np.array([pose[0], pose[1]])
    return out


def rectangle(x_min: float, x_max: float, y_min: float, y_max: float) -> FloatArray:
    """Axis-aligned rectangle in its own frame, ``(4, 2)`` counter-clockwise."""
    return np.array([[x_min, y_min], [x_max, y_min], [x_max, y_max], [x_min, y_max]], dtype=float)


def centered_rectangle(length: float, width: float) -> FloatArray:
    """Rectangle of extent ``length`` along x and ``width`` along y, centred on the origin."""
    return rectangle(-length / 2, length / 2, -width / 2, width / 2)


def wrap_angles(a: FloatArray) -> FloatArray:
    """Element-wise :func:`wrap_angle` of an array of angles (rad)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def compose_many(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise :func:`compose` of poses ``a`` and ``b``, (n, 3) or (3,)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [
            a[..., 0] + c * b[..., 0] - s * b[..., 1],
            a[..., 1] + s * b[..., 0] + c * b[..., 1],
            wrap_angles(a[..., 2] + b[..., 2]),
        ],
        axis=-1,
    )


def inverse_many(a: FloatArray) -> FloatArray:
    """Row-wise :func:`inverse`, (n, 3) or (3,)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [-c * a[..., 0] - s * a[..., 1], s * a[..., 0] - c * a[..., 1], wrap_angles(-a[..., 2])],
        axis=-1,
    )


def integrate_twist_many(
    pose: Sequence[float], twist: Sequence[float], durations: FloatArray
) -> FloatArray:
    """:func:`integrate_twist` for many ``durations`` (n,), poses (n, 3)."""
    vx, vy, w = (float(v) for v in twist)
    d = np.asarray(durations, dtype=float)
    th = w * d
    if abs(w) < 1e-12:
        dx, dy = vx * d, vy * d
    else:
        s, c = np.sin(th), np.cos(th)
        dx = (vx * s - vy * (1.0 - c)) / w
        dy = (vx * (1.0 - c) + vy * s) / w
    return compose_many(np.asarray(pose, dtype=float), np.stack([dx, dy, th], axis=-1))


def polygons_overlap(a: FloatArray, b: FloatArray, margin: float = 0.0) -> bool:
    """True when convex polygons ``a`` and ``b`` intersect (separating axis test).

    ``margin`` (m) grows the test: polygons closer than ``margin`` count as overlapping.
    """
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        norms = np.linalg.norm(normals, axis=1)
        normals = normals[norms > 0] / norms[norms > 0, None]
        pa = a @ normals.T
        pb = b @ normals.T
        if np.any(
            (pa.max(axis=0) + margin < pb.min(axis=0)) | (pb.max(axis=0) + margin < pa.min(axis=0))
        ):
            return False
    return True


def point_polygon_distance(point: Vector, poly: FloatArray) -> float:
    """Distance (m) from ``point`` to convex polygon ``poly``; 0 inside."""
    p = np.asarray(point, dtype=float)
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    closest = a + t[:, None] * ab
    d = float(np.min(np.linalg.norm(closest - p, axis=1)))
    cross = ab[:, 0] * (p[1] - a[:, 1]) - ab[:, 1] * (p[0] - a[:, 0])
    return 0.0 if np.all(cross >= 0) else d


def circle_polygon_overlap(center: Vector, radius: float, poly: FloatArray) -> bool:
    """True when the disc of ``radius`` about ``center`` meets convex polygon ``poly``."""
    return point_polygon_distance(center, poly) <= radius
