"""Scalar planar poses in SE(2), in pure Python (no numpy).

Poses are ``(x, y, theta)`` with x, y in metres and theta in radians, counter-clockwise from the
world x axis. Twists are ``(vx, vy, omega)`` in the moving body's own frame (m/s, m/s, rad/s).
:mod:`carpush_common.geometry` re-exports everything here beside its array functions; this module
is apart so that the onboard adapter imports on a car's ROS Python (3.8 or newer) without numpy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Tuple, Union

Pose = Tuple[float, float, float]  # typing.Tuple: a runtime alias, and Python 3.8 has no tuple[...]

if TYPE_CHECKING:  # numpy is not needed to run this module, only to name what it accepts
    import numpy as np
    from numpy.typing import NDArray

    # a pose, twist or point given as a sequence of floats or as a numpy row
    Vector = Union[Sequence[float], NDArray[np.floating[Any]]]


def wrap_angle(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def compose(a: Vector, b: Vector) -> Pose:
    """Pose ``a * b``: ``b`` is expressed in ``a``'s frame; the result is in ``a``'s parent frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap_angle(a[2] + b[2]))


def inverse(a: Vector) -> Pose:
    """Inverse pose: ``compose(a, inverse(a)) == (0, 0, 0)``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap_angle(-a[2]))


def relative(a: Vector, b: Vector) -> Pose:
    """Pose of ``b`` expressed in ``a``'s frame."""
    return compose(inverse(a), b)


def integrate_twist(pose: Vector, twist: Vector, duration: float) -> Pose:
    """Exact pose after holding the body ``twist`` for ``duration`` seconds (an arc or a line)."""
    vx, vy, w = twist
    th = w * duration
    if abs(th) < 1e-9:
        dx, dy = vx * duration, vy * duration
    else:
        s, c = math.sin(th), math.cos(th)
        dx = (vx * s - vy * (1.0 - c)) / w
        dy = (vx * (1.0 - c) + vy * s) / w
    return compose(pose, (dx, dy, th))


def twist_between(a: Vector, b: Vector, duration: float) -> tuple[float, float, float]:
    """The constant body twist that moves pose ``a`` to pose ``b`` in ``duration`` seconds.

    Inverse of :func:`integrate_twist` for rotations below pi in magnitude.
    """
    dx, dy, th = relative(a, b)
    if abs(th) < 1e-9:
        return (dx / duration, dy / duration, 0.0)
    s, c = math.sin(th), math.cos(th)
    # Solve [[s, -(1-c)], [(1-c), s]] [vx, vy] = w [dx, dy] for the body velocity.
    det = s * s + (1.0 - c) ** 2
    w = th / duration
    vx = w * (s * dx + (1.0 - c) * dy) / det
    vy = w * (-(1.0 - c) * dx + s * dy) / det
    return (vx, vy, w)
