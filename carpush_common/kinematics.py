"""Planar car kinematics: moving a pose along an arc of constant curvature.

The one definition of "drive ``s`` metres along curvature ``kappa``" that Dubins and Reeds-Shepp
paths, CL-CBS primitives and swept checks, the cars' models and the loopback car share.
Poses are ``(x, y, theta)`` (m, m, rad, counter-clockwise); ``kappa`` is signed curvature
(1/m, positive turns left); ``s`` is the signed arc length (m, negative drives backwards).

The chord form ``p1 = p0 + s * sinc(kappa s / 2) * (cos, sin)(theta + kappa s / 2)`` is exact and
numerically stable for every curvature, zero and tiny ones included.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from carpush_common.geometry import Pose, wrap_angle

FloatArray = NDArray[np.float64]
TWO_PI = 2.0 * math.pi


def mod2pi(angle: float) -> float:
    """Angle wrapped to [0, 2 pi); values within 1e-12 below 2 pi are 0 (a turn of nothing).

    ``fmod`` of a tiny negative angle is ``2 pi - eps``: counting that as a full turn would make a
    path word with a zero-length arc look like a loop.
    """
    r = math.fmod(angle, TWO_PI)
    if r < 0.0:
        r += TWO_PI
    return 0.0 if r > TWO_PI - 1e-12 else r


def advance(pose: Sequence[float], kappa: float, s: float, wrap: bool = True) -> Pose:
    """Pose after driving signed arc length ``s`` (m) at signed curvature ``kappa`` (1/m).

    ``wrap`` wraps the heading to [-pi, pi); without it the heading changes by ``kappa * s``
    exactly (for sampling a motion whose heading is compared continuously).
    """
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    half = 0.5 * kappa * s
    chord = s * (math.sin(half) / half if abs(half) > 1e-12 else 1.0)
    th1 = th + 2.0 * half
    return (
        x + chord * math.cos(th + half),
        y + chord * math.sin(th + half),
        wrap_angle(th1) if wrap else th1,
    )


def advance_many(poses: ArrayLike, kappa: ArrayLike, s: ArrayLike, wrap: bool = True) -> FloatArray:
    """Vectorised :func:`advance`: ``poses (..., 3)``, ``kappa`` and ``s`` broadcast against
    ``poses[..., 0]``; returns ``(..., 3)`` in the broadcast shape."""
    p = np.asarray(poses, dtype=float)
    k = np.asarray(kappa, dtype=float)
    d = np.asarray(s, dtype=float)
    half = 0.5 * k * d
    chord = d * np.sinc(half / math.pi)
    heading = p[..., 2] + half
    x = p[..., 0] + chord * np.cos(heading)
    y = p[..., 1] + chord * np.sin(heading)
    th = p[..., 2] + 2.0 * half
    if wrap:
        th = (th + math.pi) % TWO_PI - math.pi
    return np.stack(np.broadcast_arrays(x, y, th), axis=-1)


def advance_samples(
    starts: ArrayLike, kappa: ArrayLike, s: ArrayLike, fractions: ArrayLike, wrap: bool = False
) -> FloatArray:
    """Poses ``(n, m, 3)`` of ``n`` arcs (starts ``(n, 3)`` or one ``(3,)``, curvatures and
    signed lengths ``(n,)``) at ``m`` fractions of their lengths: :func:`advance_many` of
    ``fractions * s``. Headings are not wrapped by default (a motion's heading is continuous)."""
    p = np.asarray(starts, dtype=float)
    k = np.asarray(kappa, dtype=float).reshape(-1)
    d = np.asarray(s, dtype=float).reshape(-1)
    f = np.asarray(fractions, dtype=float).reshape(-1)
    if p.ndim == 1:
        p = np.broadcast_to(p, (k.shape[0], 3))
    return advance_many(p[:, None, :], k[:, None], d[:, None] * f[None, :], wrap=wrap)
