"""Dubins shortest paths for a forward-only car of minimum turning radius ``radius``.

Poses are ``(x, y, theta)`` in a common planar frame (m, m, rad, counter-clockwise). A path is a
word of three pieces, each a left arc ``L``, right arc ``R`` or straight ``S``, with the lengths of
the pieces in metres of the moving point's path. All six words (LSL, RSR, LSR, RSL, RLR, LRL) are
solved in closed form in the frame where the start is at the origin heading along x and the goal
lies on the x axis, with lengths scaled by ``radius`` (Shkel and Lumelsky's classification).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from carpush_common import kinematics
from carpush_common.errors import CarpushError
from carpush_common.geometry import FloatArray, Pose, wrap_angle
from carpush_common.kinematics import mod2pi

WORDS = ("LSL", "RSR", "LSR", "RSL", "RLR", "LRL")
_TWO_PI = 2.0 * math.pi
# Candidate solutions must land on the goal within this (m and rad); rejects the branches of the
# closed forms that are degenerate in floating point (e.g. acos at exactly +/-1).
_ENDPOINT_TOL = 1e-6
_ROUND = 1e-10
_DEGENERATE = 1e-20
_CURVATURE = {"L": 1.0, "R": -1.0, "S": 0.0}  # times 1 / radius


@dataclass(frozen=True)
class DubinsPiece:
    """One constant-curvature piece: ``kind`` "left", "right" or "straight", starting at
    ``start`` (pose), ``length`` m along the path, turning ``radius`` m (None when straight)."""

    kind: str
    start: Pose
    length: float
    radius: float | None

    @property
    def curvature(self) -> float:
        """Signed curvature (1/m): + left, - right, 0 straight."""
        if self.radius is None:
            return 0.0
        return 1.0 / self.radius if self.kind == "left" else -1.0 / self.radius

    @property
    def end(self) -> Pose:
        """Pose at the piece's end."""
        return advance(self.start, self.curvature, self.length)


@dataclass(frozen=True)
class DubinsPath:
    """A Dubins path from ``start``: ``word`` (e.g. "LSR"), the three piece ``lengths`` (m) and the
    turning ``radius`` (m). ``length`` is their sum."""

    start: Pose
    word: str
    lengths: tuple[float, float, float]
    radius: float

    @property
    def length(self) -> float:
        """Total length (m)."""
        return self.lengths[0] + self.lengths[1] + self.lengths[2]

    @property
    def end(self) -> Pose:
        """Pose at the path's end (the goal it was solved for, to rounding)."""
        return self.pieces(keep_empty=True)[-1].end

    def pieces(self, keep_empty: bool = False) -> tuple[DubinsPiece, ...]:
        """The path as constant-curvature pieces in order; zero-length pieces dropped unless
        ``keep_empty``."""
        out: list[DubinsPiece] = []
        pose = self.start
        for letter, length in zip(self.word, self.lengths, strict=True):
            kind = {"L": "left", "R": "right", "S": "straight"}[letter]
            piece = DubinsPiece(kind, pose, length, None if letter == "S" else self.radius)
            pose = piece.end
            if keep_empty or length > 0.0:
                out.append(piece)
        return tuple(out)

    def sample(self, s: float) -> Pose:
        """Pose after arc length ``s`` (m), clipped to [0, length]."""
        return _pose_tuple(self.sample_many(np.array([s]))[0])

    def sample_many(self, s: FloatArray) -> FloatArray:
        """Poses ``(n, 3)`` at arc lengths ``s`` ``(n,)`` (m), each clipped to [0, length]."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        r = self.radius
        # start pose, signed curvature and start arc length of each piece
        x, y, th = self.start
        starts = []
        offset = 0.0
        for letter, length in zip(self.word, self.lengths, strict=True):
            kappa = _CURVATURE[letter] / r
            starts.append((x, y, th, kappa, offset))
            x, y, th = advance((x, y, th), kappa, length)
            offset += length
        table = np.array(starts)
        idx = np.searchsorted(table[:, 4], s, side="right") - 1
        idx = np.maximum(idx, 0)
        x0, y0, th0, kappa, s0 = table[idx].T
        ds = s - s0
        dth = kappa * ds
        # chord of length 2 sin(dth/2) / kappa at heading th0 + dth/2 (ds when straight)
        half = 0.5 * dth
        chord = np.where(kappa != 0.0, 2.0 * np.sin(half) / np.where(kappa != 0.0, kappa, 1.0), ds)
        out = np.empty((s.shape[0], 3))
        out[:, 0] = x0 + chord * np.cos(th0 + half)
        out[:, 1] = y0 + chord * np.sin(th0 + half)
        out[:, 2] = (th0 + dth + math.pi) % _TWO_PI - math.pi
        return out


def _pose_tuple(a: FloatArray) -> Pose:
    return (float(a[0]), float(a[1]), float(a[2]))


def advance(pose: Sequence[float], curvature: float, s: float) -> Pose:
    """Pose after moving ``s`` m forward from ``pose`` along a path of signed ``curvature`` (1/m)."""
    return kinematics.advance(pose, curvature, s)


def _clamp_zero(v: float) -> float:
    # a tangent of exactly zero length comes out as -1e-16 in floating point
    return 0.0 if -_ROUND < v < 0.0 else v


def _clamp_unit(v: float) -> float:
    if 1.0 < abs(v) < 1.0 + _ROUND:
        return math.copysign(1.0, v)
    return v


def _normalised_words(
    alpha: float, beta: float, d: float
) -> list[tuple[str, tuple[float, float, float]]]:
    """All words that exist for the normalised problem (start heading ``alpha``, goal heading
    ``beta`` relative to the start-goal line, distance ``d`` in radii); lengths in radii."""
    sa, ca = math.sin(alpha), math.cos(alpha)
    sb, cb = math.sin(beta), math.cos(beta)
    cab = math.cos(alpha - beta)
    out: list[tuple[str, tuple[float, float, float]]] = []

    p2 = _clamp_zero(2.0 + d * d - 2.0 * cab + 2.0 * d * (sa - sb))
    if p2 >= 0.0:
        tmp = math.atan2(cb - ca, d + sa - sb)
        if p2 < _DEGENERATE:  # both left circles coincide: one arc, and tmp is atan2(0, 0)
            out.append(("LSL", (mod2pi(beta - alpha), 0.0, 0.0)))
        else:
            out.append(("LSL", (mod2pi(tmp - alpha), math.sqrt(p2), mod2pi(beta - tmp))))

    p2 = _clamp_zero(2.0 + d * d - 2.0 * cab + 2.0 * d * (sb - sa))
    if p2 >= 0.0:
        tmp = math.atan2(ca - cb, d - sa + sb)
        if p2 < _DEGENERATE:
            out.append(("RSR", (mod2pi(alpha - beta), 0.0, 0.0)))
        else:
            out.append(("RSR", (mod2pi(alpha - tmp), math.sqrt(p2), mod2pi(tmp - beta))))

    p2 = _clamp_zero(-2.0 + d * d + 2.0 * cab + 2.0 * d * (sa + sb))
    if p2 >= 0.0:
        p = math.sqrt(p2)
        tmp = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
        out.append(("LSR", (mod2pi(tmp - alpha), p, mod2pi(tmp - beta))))

    p2 = _clamp_zero(-2.0 + d * d + 2.0 * cab - 2.0 * d * (sa + sb))
    if p2 >= 0.0:
        p = math.sqrt(p2)
        tmp = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
        out.append(("RSL", (mod2pi(alpha - tmp), p, mod2pi(beta - tmp))))

    c = _clamp_unit((6.0 - d * d + 2.0 * cab + 2.0 * d * (sa - sb)) / 8.0)
    if abs(c) <= 1.0:
        p = mod2pi(_TWO_PI - math.acos(c))
        t = mod2pi(alpha - math.atan2(ca - cb, d - sa + sb) + p / 2.0)
        out.append(("RLR", (t, p, mod2pi(alpha - beta - t + p))))

    c = _clamp_unit((6.0 - d * d + 2.0 * cab + 2.0 * d * (sb - sa)) / 8.0)
    if abs(c) <= 1.0:
        p = mod2pi(_TWO_PI - math.acos(c))
        t = mod2pi(-alpha + math.atan2(-ca + cb, d + sa - sb) + p / 2.0)
        out.append(("LRL", (t, p, mod2pi(beta - alpha - t + p))))
    return out


def _words(
    start: Sequence[float], goal: Sequence[float], radius: float
) -> list[tuple[str, tuple[float, float, float]]]:
    """:func:`_normalised_words` for world poses: rotate so that the goal lies on the x axis."""
    dx, dy = float(goal[0]) - float(start[0]), float(goal[1]) - float(start[1])
    d = math.hypot(dx, dy) / radius
    phi = math.atan2(dy, dx) if d > 0.0 else 0.0
    return _normalised_words(mod2pi(float(start[2]) - phi), mod2pi(float(goal[2]) - phi), d)


def _check_inputs(start: Sequence[float], goal: Sequence[float], radius: float) -> None:
    if not (math.isfinite(radius) and radius > 0.0):
        raise CarpushError(f"Dubins radius must be a positive finite number, got {radius}")
    for name, pose in (("start", start), ("goal", goal)):
        if len(pose) != 3 or not all(math.isfinite(float(v)) for v in pose):
            raise CarpushError(f"Dubins {name} must be three finite numbers (x, y, theta): {pose}")


def dubins_all(
    start: Sequence[float], goal: Sequence[float], radius: float, limit: int | None = None
) -> list[DubinsPath]:
    """Every Dubins word that joins ``start`` to ``goal`` with turning ``radius`` (m), shortest
    first, or only the ``limit`` shortest. Each returned path ends at ``goal`` to within 1e-6 m
    and rad."""
    _check_inputs(start, goal, radius)
    s = (float(start[0]), float(start[1]), wrap_angle(float(start[2])))
    words = sorted(_words(s, goal, radius), key=lambda w: w[1][0] + w[1][1] + w[1][2])
    paths: list[DubinsPath] = []
    for word, (t, p, q) in words:
        if limit is not None and len(paths) >= limit:
            break
        lengths = (t * radius, p * radius, q * radius)
        e = s
        for letter, length in zip(word, lengths, strict=True):
            e = advance(e, _CURVATURE[letter] / radius, length)
        if (
            abs(e[0] - goal[0]) <= _ENDPOINT_TOL * max(1.0, radius)
            and abs(e[1] - goal[1]) <= _ENDPOINT_TOL * max(1.0, radius)
            and abs(wrap_angle(e[2] - float(goal[2]))) <= _ENDPOINT_TOL
        ):
            paths.append(DubinsPath(s, word, lengths, radius))
    return paths


def dubins_shortest(start: Sequence[float], goal: Sequence[float], radius: float) -> DubinsPath:
    """The shortest Dubins path from ``start`` to ``goal`` with turning ``radius`` (m)."""
    paths = dubins_all(start, goal, radius)
    if not paths:  # cannot happen for finite inputs: LSL or RSR always exists
        raise CarpushError(f"no Dubins path from {start} to {goal} with radius {radius}")
    return paths[0]


def dubins_distance(start: Sequence[float], goal: Sequence[float], radius: float) -> float:
    """Length (m) of the shortest Dubins path, without building the path (for heuristics)."""
    best = math.inf
    for _, (t, p, q) in _words(start, goal, radius):
        best = min(best, t + p + q)
    return best * radius
