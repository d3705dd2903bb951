"""Reeds-Shepp shortest paths (forward and reverse) for a car of minimum turning radius ``radius``.

Poses are ``(x, y, theta)`` (m, m, rad, counter-clockwise). A path is a list of pieces
``(steer, length)``: ``steer`` +1 left arc, 0 straight, -1 right arc; ``length`` the signed arc
length in m of the rear-axle point, negative when driving backwards. The curvature of a piece along
its signed length is ``steer / radius`` (so a left arc driven backwards turns clockwise).

The 48 words of Reeds and Shepp (1990) are generated from nine base formulas (CSC, CCC, CCCC, CCSC
and CCSCC families) by the time-flip, reflection and backwards symmetries, computed in the frame
of the start with unit radius. Each candidate is integrated and kept only if it lands on the goal,
so a wrong branch can never produce a wrong path, only a longer one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from carpush_common import kinematics
from carpush_common.errors import CarpushError
from carpush_common.geometry import Pose, relative, wrap_angle

Piece = tuple[int, float]
_PI = math.pi
_HALF_PI = 0.5 * math.pi
_ENDPOINT_TOL = 1e-6
_EPS = 1e-10


def _polar(x: float, y: float) -> tuple[float, float]:
    return math.hypot(x, y), math.atan2(y, x)


def _tau_omega(u: float, v: float, xi: float, eta: float, phi: float) -> tuple[float, float]:
    delta = wrap_angle(u - v)
    a = math.sin(u) - math.sin(delta)
    b = math.cos(u) - math.cos(delta) - 1.0
    t1 = math.atan2(eta * a - xi * b, xi * a + eta * b)
    t2 = 2.0 * (math.cos(delta) - math.cos(v) - math.cos(u)) + 3.0
    tau = wrap_angle(t1 + _PI) if t2 < 0 else wrap_angle(t1)
    omega = wrap_angle(tau - u + v - phi)
    return tau, omega


# Base formulas: each returns the normalised segment lengths or None. ------------------------


def _lsl(x: float, y: float, phi: float) -> tuple[float, ...] | None:
    u, t = _polar(x - math.sin(phi), y - 1.0 + math.cos(phi))
    if t >= -_EPS:
        v = wrap_angle(phi - t)
        if v >= -_EPS:
            return (t, u, v)
    return None


def _lsr(x: float, y: float, phi: float) -> tuple[float, ...] | None:
    u1, t1 = _polar(x + math.sin(phi), y - 1.0 - math.cos(phi))
    u1 = u1 * u1
    if u1 >= 4.0:
        u = math.sqrt(u1 - 4.0)
        theta = math.atan2(2.0, u)
        t = wrap_angle(t1 + theta)
        v = wrap_angle(t - phi)
        if t >= -_EPS and v >= -_EPS:
            return (t, u, v)
    return None


def _lrl(x: float, y: float, phi: float) -> tuple[float, ...] | None:
    u1, theta = _polar(x - math.sin(phi), y - 1.0 + math.cos(phi))
    if u1 <= 4.0:
        u = -2.0 * math.asin(0.25 * u1)
        t = wrap_angle(theta + 0.5 * u + _PI)
        v = wrap_angle(phi - t + u)
        if t >= -_EPS and u <= _EPS:
            return (t, u, v)
    return None


def _lrlr_a(x: float, y: float, phi: float) -> tuple[float, ...] | None:
    xi, eta = x + math.sin(phi), y - 1.0 - math.cos(phi)
    rho = 0.25 * (2.0 + math.hypot(xi, eta))
    if rho <= 1.0:
        u = math.acos(rho)
        t, v = _tau_omega(u, -u, xi, eta, phi)
        if t >= -_EPS and v <= _EPS:
            return (t, u, -u, v)
    return None


def _lrlr_b(x: float, y: float, phi: float) -> tuple[float, ...] | None:
    xi, eta = x + math.sin(phi), y - 1.0 - math.cos(phi)
    rho = (20.0 - xi * xi - eta * eta) / 16.0
    if 0.0 <= rho <= 1.0:
        u = -math.acos(rho)
        if u >= -_HALF_PI:
            t, v = _tau_omega(u, u, xi, eta, phi)
            if t >= -_EPS and v >= -_EPS:
                return (t, u, u, v)
    return None


def _lrsl(x: float, y: float, phi: float) -> tuple[float, ...] | None:
    xi, eta = x - math.sin(phi), y - 1.0 + math.cos(phi)
    rho, theta = _polar(xi, eta)
    if rho >= 2.0:
        r = math.sqrt(rho * rho - 4.0)
        u = 2.0 - r
        t = wrap_angle(theta + math.atan2(r, -2.0))
        v = wrap_angle(phi - _HALF_PI - t)
        if t >= -_EPS and u <= _EPS and v <= _EPS:
            return (t, -_HALF_PI, u, v)
    return None


def _lrsr(x: float, y: float, phi: float) -> tuple[float, ...] | None:
    xi, eta = x + math.sin(phi), y - 1.0 - math.cos(phi)
    rho, theta = _polar(-eta, xi)
    if rho >= 2.0:
        t = theta
        u = 2.0 - rho
        v = wrap_angle(t + _HALF_PI - phi)
        if t >= -_EPS and u <= _EPS and v <= _EPS:
            return (t, -_HALF_PI, u, v)
    return None


def _lrslr(x: float, y: float, phi: float) -> tuple[float, ...] | None:
    xi, eta = x + math.sin(phi), y - 1.0 - math.cos(phi)
    rho, _ = _polar(xi, eta)
    if rho >= 2.0:
        u = 4.0 - math.sqrt(rho * rho - 4.0)
        if u <= _EPS:
            t = wrap_angle(math.atan2((4.0 - u) * xi - 2.0 * eta, -2.0 * xi + (u - 4.0) * eta))
            v = wrap_angle(t - phi)
            if t >= -_EPS and v >= -_EPS:
                return (t, -_HALF_PI, u, -_HALF_PI, v)
    return None


_Formula = Callable[[float, float, float], tuple[float, ...] | None]
_L, _S, _R = 1, 0, -1


def _flip(word: Sequence[int]) -> tuple[int, ...]:
    return tuple(-w for w in word)


def _candidates(x: float, y: float, phi: float) -> list[list[Piece]]:
    """Every word that the base formulas produce for the normalised goal ``(x, y, phi)``."""
    out: list[list[Piece]] = []

    def add(word: Sequence[int], lengths: tuple[float, ...] | None, sign: float) -> None:
        if lengths is not None:
            out.append([(w, sign * v) for w, v in zip(word, lengths, strict=True)])

    def four(f: _Formula, word: Sequence[int], xx: float, yy: float, pp: float) -> None:
        add(word, f(xx, yy, pp), 1.0)  # as is
        add(word, f(-xx, yy, -pp), -1.0)  # time flip
        add(_flip(word), f(xx, -yy, -pp), 1.0)  # reflection
        add(_flip(word), f(-xx, -yy, pp), -1.0)  # both

    def reverse(
        f: _Formula, word: Sequence[int], xx: float, yy: float, pp: float, order: Sequence[int]
    ) -> None:
        for sx, sy, sp, sign, flip in (
            (1, 1, 1, 1.0, False),
            (-1, 1, -1, -1.0, False),
            (1, -1, -1, 1.0, True),
            (-1, -1, 1, -1.0, True),
        ):
            lengths = f(sx * xx, sy * yy, sp * pp)
            if lengths is not None:
                w = _flip(word) if flip else tuple(word)
                add(w, tuple(lengths[i] for i in order), sign)

    # backwards symmetry: the goal seen from the start driven in reverse order
    xb = x * math.cos(phi) + y * math.sin(phi)
    yb = x * math.sin(phi) - y * math.cos(phi)

    four(_lsl, (_L, _S, _L), x, y, phi)
    four(_lsr, (_L, _S, _R), x, y, phi)
    four(_lrl, (_L, _R, _L), x, y, phi)
    reverse(_lrl, (_L, _R, _L), xb, yb, phi, (2, 1, 0))
    four(_lrlr_a, (_L, _R, _L, _R), x, y, phi)
    four(_lrlr_b, (_L, _R, _L, _R), x, y, phi)
    four(_lrsl, (_L, _R, _S, _L), x, y, phi)
    four(_lrsr, (_L, _R, _S, _R), x, y, phi)
    reverse(_lrsl, (_L, _S, _R, _L), xb, yb, phi, (3, 2, 1, 0))
    reverse(_lrsr, (_R, _S, _R, _L), xb, yb, phi, (3, 2, 1, 0))
    four(_lrslr, (_L, _R, _S, _L, _R), x, y, phi)
    return out


def advance(pose: Sequence[float], steer: int, length: float, radius: float) -> Pose:
    """Pose after driving signed arc ``length`` (m) from ``pose`` with ``steer`` (+1, 0, -1)."""
    return kinematics.advance(pose, steer / radius, length)


def path_end(start: Sequence[float], pieces: Sequence[Piece], radius: float) -> Pose:
    """Pose reached by driving ``pieces`` from ``start``."""
    pose: Pose = (float(start[0]), float(start[1]), float(start[2]))
    for steer, length in pieces:
        pose = advance(pose, steer, length, radius)
    return pose


def path_length(pieces: Sequence[Piece]) -> float:
    """Total unsigned length (m) of a path."""
    return sum(abs(v) for _, v in pieces)


def reeds_shepp_all(
    start: Sequence[float], goal: Sequence[float], radius: float
) -> list[list[Piece]]:
    """Every Reeds-Shepp word joining ``start`` to ``goal`` (m, rad), shortest first.

    Each returned path (pieces of nonzero length) ends at ``goal`` within 1e-6 m and rad.
    """
    if not (math.isfinite(radius) and radius > 0.0):
        raise CarpushError(f"Reeds-Shepp radius must be positive and finite, got {radius}")
    for name, pose in (("start", start), ("goal", goal)):
        if len(pose) != 3 or not all(math.isfinite(float(v)) for v in pose):
            raise CarpushError(f"Reeds-Shepp {name} must be three finite numbers, got {pose}")
    local = relative(start, goal)
    paths: list[list[Piece]] = []
    for cand in _candidates(local[0] / radius, local[1] / radius, local[2]):
        pieces = [(w, v * radius) for w, v in cand if abs(v) > 1e-12]
        end = path_end(start, pieces, radius)
        tol = _ENDPOINT_TOL * max(1.0, radius)
        if (
            abs(end[0] - goal[0]) <= tol
            and abs(end[1] - goal[1]) <= tol
            and abs(wrap_angle(end[2] - float(goal[2]))) <= _ENDPOINT_TOL
        ):
            paths.append(pieces)
    paths.sort(key=path_length)
    return paths


def reeds_shepp_shortest(
    start: Sequence[float], goal: Sequence[float], radius: float
) -> list[Piece]:
    """The shortest Reeds-Shepp path from ``start`` to ``goal``: pieces ``(steer, length)``."""
    paths = reeds_shepp_all(start, goal, radius)
    if not paths:  # cannot happen for finite input: some CSC word always exists
        raise CarpushError(f"no Reeds-Shepp path from {start} to {goal} (radius {radius})")
    return paths[0]
