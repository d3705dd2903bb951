"""Quasistatic pushing mechanics: the ellipsoidal limit surface, constant twists as arcs, and
stable pushing with line contact (Lynch & Mason 1996) for car-like pushers.

Frames and units follow docs/architecture.md: twists ``(vx, vy, omega)`` (m/s, m/s, rad/s) and
wrenches ``(fx, fy, m)`` (N, N, N m) are in the object's body frame, wrenches about the object's
centre, which is also its centre of friction (uniform pressure on a rectangular footprint).

Stable pushing is evaluated in a *contact frame*: origin at the middle of the contact segment,
x along the inward face normal (the push direction), y along the face (the normal rotated +90
degrees), so the contact runs from ``c_r = (0, -w/2)`` to ``c_l = (0, +w/2)``. A rotation centre
(ICR) with y > 0 is a left turn, y < 0 a right turn. A car pushing with its bumper rotates about
a point of its rear-axle line, ``x = -axle_distance`` in that frame.

Choice for the planner (see :func:`r_min_car` and :func:`formation_radii`): ``r_min_car`` is one
symmetric number, the larger of the left and right minimum stable radii (the worse side), never
below the steering limit ``L / tan(max_steer)``.

Composite contact (:func:`composite_contact`, :func:`composite_intervals`): while the cars hold
formation they and the object move as one rigid body, and the bumpers on one face push together.
The wrenches that several coplanar line contacts can apply are the convex hull of their friction
cones, which is spanned by the cones at the two outermost contact points: exactly the wrench set of
one line contact from the outermost bumper edge to the other. So the Lynch & Mason conditions apply
to that segment unchanged, and its stable set contains every single bumper's.

Face frame: for a face, lateral positions ``y`` along its tangent from its middle, and ``x`` along
its inward normal from the face (a car's rear-axle line is ``x = -bumper_front``); the contact
frame of a contact spanning ``[lo, hi]`` is the face frame shifted by ``(lo + hi) / 2`` in ``y``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from carpush_common.config import (
    GRAVITY,
    LimitSurfaceModel,
    ObjectSpec,
    Scenario,
    StabilityMode,
)
from carpush_common.errors import CarpushError
from carpush_common.geometry import FloatArray, Pose, centered_rectangle, twist_between

if TYPE_CHECKING:
    from carpush_common.se2 import Vector

_TOL = 1e-9

# --------------------------------------------------------------------------------------------
# the limit surface


def support_mean_distance(a: float, b: float) -> float:
    """Mean distance c (m) of the points of an ``a`` x ``b`` rectangle from its centre.

    ``c = [2D + (a^2/b) ln((b+D)/a) + (b^2/a) ln((a+D)/b)] / 12`` with ``D = sqrt(a^2 + b^2)``;
    with uniform pressure, ``m_max = mu_s * N * c``.
    """
    if not (a > 0.0 and b > 0.0 and math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f"rectangle sides must be positive and finite, got a={a}, b={b}")
    d = math.hypot(a, b)
    return (
        2.0 * d + (a * a / b) * math.log((b + d) / a) + (b * b / a) * math.log((a + d) / b)
    ) / 12.0


@dataclass(frozen=True)
class LimitSurface:
    """Ellipsoidal limit surface ``H(w) = (fx/f_max)^2 + (fy/f_max)^2 + (m/m_max)^2 = 1``.

    ``f_max`` (N) is the largest friction force, ``m_max`` (N m) the largest friction moment about
    the centre of friction (the object's centre).
    """

    f_max: float
    m_max: float

    def __post_init__(self) -> None:
        for name in ("f_max", "m_max"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"LimitSurface.{name} must be positive and finite, got {v}")

    @staticmethod
    def from_object(obj: ObjectSpec, gravity: float = GRAVITY) -> LimitSurface:
        """Uniform pressure over the footprint ``size[0] x size[1]``, normal force ``N = M g``."""
        f_max = obj.mu_ground * obj.mass * gravity
        return LimitSurface(f_max, f_max * support_mean_distance(obj.size[0], obj.size[1]))

    @property
    def scale(self) -> FloatArray:
        """``(f_max, f_max, m_max)``, shape (3,)."""
        return np.array([self.f_max, self.f_max, self.m_max])

    def value(self, wrench: Vector) -> float:
        """``H(w)``: 1 on the surface, < 1 inside (the object does not slide)."""
        w = np.asarray(wrench, dtype=float) / self.scale
        return float(w @ w)

    def gradient(self, wrench: Vector) -> FloatArray:
        """``dH/dw = 2 (fx/f_max^2, fy/f_max^2, m/m_max^2)``, shape (3,)."""
        return np.asarray(2.0 * np.asarray(wrench, dtype=float) / self.scale**2, dtype=float)

    def wrench_from_twist(self, twist: Vector) -> FloatArray:
        """The unique wrench on the surface whose gradient is parallel to ``twist``, shape (3,).

        Raises ValueError for a zero twist (no motion has no unique wrench).
        """
        t = np.asarray(twist, dtype=float)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"twist must be 3 finite numbers, got {twist!r}")
        s2 = self.scale**2
        norm = math.sqrt(float(s2 @ (t * t)))
        if norm <= 0.0:
            raise ValueError("a zero twist has no limit-surface wrench")
        wrench: FloatArray = s2 * t / norm
        return wrench

    def twist_direction(self, wrench: Vector) -> FloatArray:
        """Unit twist direction ``grad H / |grad H|`` of the motion that ``wrench`` causes, (3,)."""
        g = self.gradient(wrench)
        n = float(np.linalg.norm(g))
        if n <= 0.0:
            raise ValueError("a zero wrench causes no motion")
        return g / n


# --------------------------------------------------------------------------------------------
# the exact limit surface of a uniformly supported rectangle


class RectangleLimitSurface:
    """The exact friction wrench of a rectangle ``size_x`` x ``size_y`` (m) under uniform
    pressure with total friction ``f_max`` (N), computed numerically.

    A body twist ``(vx, vy, omega)`` moves the footprint point ``r = (x, y)`` at
    ``v(r) = (vx - omega y, vy + omega x)``; Coulomb friction there opposes ``v(r)`` with
    ``f_max / A`` per unit area. The wrench the pushers must apply, about the centre, is
    ``(f_max / A) * integral(v_hat, x v_hat_y - y v_hat_x) dA``: midpoint rule on a grid of
    ``cells`` (nx, ny) cells (the rotation centre, if inside, is an integrable singularity).
    The result lies on the true limit surface; the ellipsoid of :class:`LimitSurface` only agrees
    with it for pure translations and pure rotations. For the arcs the planner uses (rotation
    centre about 2 m from a 0.8 m object) the ellipsoid asks for about ten times the moment
    uniform friction needs (0.121 against 0.011 N m for case 2's left turn).
    """

    def __init__(
        self, size_x: float, size_y: float, f_max: float, cells: tuple[int, int] | None = None
    ) -> None:
        for name, v in (("size_x", size_x), ("size_y", size_y), ("f_max", f_max)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"RectangleLimitSurface.{name} must be positive, got {v}")
        if cells is None:  # square cells, about 5000 of them
            n = math.sqrt(5000.0 * size_x / size_y)
            cells = (max(8, round(n)), max(8, round(5000.0 / max(n, 1.0))))
        nx, ny = cells
        if nx < 1 or ny < 1:
            raise ValueError(f"cells must be positive, got {cells}")
        xs = (np.arange(nx) + 0.5) * size_x / nx - size_x / 2
        ys = (np.arange(ny) + 0.5) * size_y / ny - size_y / 2
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        self._x = gx.ravel()
        self._y = gy.ravel()
        self.size = (float(size_x), float(size_y))
        self.f_max = float(f_max)
        self.m_max = self.f_max * float(np.mean(np.hypot(self._x, self._y)))

    @staticmethod
    def from_object(obj: ObjectSpec, gravity: float = GRAVITY) -> RectangleLimitSurface:
        """The object's footprint ``size[0] x size[1]``, normal force ``N = M g``."""
        return RectangleLimitSurface(obj.size[0], obj.size[1], obj.mu_ground * obj.mass * gravity)

    def wrench_from_twist(self, twist: Vector) -> FloatArray:
        """The friction wrench ``(fx N, fy N, m N m)`` the object meets moving with body
        ``twist``, shape (3,); raises ValueError for a zero or non-finite twist."""
        t = np.asarray(twist, dtype=float)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"twist must be 3 finite numbers, got {twist!r}")
        vx = t[0] - t[2] * self._y
        vy = t[1] + t[2] * self._x
        speed = np.hypot(vx, vy)
        if float(np.max(speed)) <= 0.0:
            raise ValueError("a zero twist has no limit-surface wrench")
        moving = speed > 1e-12 * float(np.max(speed))
        ux = np.where(moving, vx / np.where(moving, speed, 1.0), 0.0)
        uy = np.where(moving, vy / np.where(moving, speed, 1.0), 0.0)
        per_cell = self.f_max / self._x.size
        wrench = [ux.sum(), uy.sum(), float(np.sum(self._x * uy - self._y * ux))]
        return np.asarray(per_cell * np.array(wrench), dtype=float)


def limit_surface(
    obj: ObjectSpec, model: LimitSurfaceModel
) -> LimitSurface | RectangleLimitSurface:
    """The object's friction model by name: "ellipsoid" (the paper's, :class:`LimitSurface`) or
    "rectangle" (the exact one of uniform pressure, :class:`RectangleLimitSurface`)."""
    if model == "ellipsoid":
        return LimitSurface.from_object(obj)
    if model == "rectangle":
        return RectangleLimitSurface.from_object(obj)
    raise ValueError(f'limit surface model must be "ellipsoid" or "rectangle", got {model!r}')


# --------------------------------------------------------------------------------------------
# constant twists and arcs


def icr_of_twist(twist: Sequence[float]) -> tuple[float, float] | None:
    """Instantaneous centre of rotation ``(-vy/omega, vx/omega)`` in the body frame (m).

    None for a pure translation (``omega == 0``).
    """
    vx, vy, w = (float(v) for v in twist)
    if abs(w) < _TOL:
        return None
    return (-vy / w, vx / w)


def arc_radius(twist: Sequence[float]) -> float | None:
    """Radius (m) of the circle traced by the body origin, ``|v| / |omega|``; None if straight."""
    vx, vy, w = (float(v) for v in twist)
    if abs(w) < _TOL:
        return None
    return math.hypot(vx, vy) / abs(w)


def twist_of_rotation(icr: Sequence[float], omega: float) -> tuple[float, float, float]:
    """Body twist of a rotation at ``omega`` (rad/s) about body point ``icr`` (m)."""
    return (omega * float(icr[1]), -omega * float(icr[0]), float(omega))


def arc_length(start: Pose, end: Pose) -> float:
    """Length (m) of the constant-twist arc (or line) of the body origin from ``start`` to ``end``.

    Valid for rotations below pi in magnitude (see :func:`~carpush_common.geometry.twist_between`).
    """
    vx, vy, _ = twist_between(start, end, 1.0)
    return math.hypot(vx, vy)


def twist_for_arc(start: Pose, end: Pose, speed: float) -> tuple[float, float, float]:
    """Constant body twist that moves ``start`` to ``end`` with the origin moving at ``speed`` (m/s).

    The duration is ``arc_length(start, end) / speed``. Raises ValueError when the poses differ
    only by a rotation in place (no arc length) or the speed is not positive.
    """
    if not speed > 0.0:
        raise ValueError(f"speed must be positive, got {speed}")
    vx, vy, w = twist_between(start, end, 1.0)
    length = math.hypot(vx, vy)
    if length < _TOL:
        raise ValueError("start and end differ by a rotation in place; no arc joins them")
    k = speed / length
    return (vx * k, vy * k, w * k)


# --------------------------------------------------------------------------------------------
# faces of a rectangular object


@dataclass(frozen=True)
class Face:
    """One face of the rectangular object, object frame.

    ``middle`` (m) is the face's midpoint, ``normal`` its unit inward normal, ``tangent`` the
    normal rotated +90 degrees (the direction of positive lateral position and of
    :attr:`carpush_common.planning.plan.Contact.f_tangent`); ``length`` (m) its extent along ``tangent``.
    """

    name: str
    middle: tuple[float, float]
    normal: tuple[float, float]
    length: float

    @property
    def tangent(self) -> tuple[float, float]:
        return (-self.normal[1], self.normal[0])

    def point(self, position: float) -> tuple[float, float]:
        """Object-frame point at lateral ``position`` (m) along the face from its middle."""
        t = self.tangent
        return (self.middle[0] + position * t[0], self.middle[1] + position * t[1])


def object_faces(size: Sequence[float]) -> tuple[Face, ...]:
    """The four faces of a box of body extents ``size[0]`` x ``size[1]``: rear (pushed towards
    body +x, the paper's formation), left, front, right."""
    hx, hy = float(size[0]) / 2.0, float(size[1]) / 2.0
    return (
        Face("rear", (-hx, 0.0), (1.0, 0.0), 2 * hy),
        Face("left", (0.0, hy), (0.0, -1.0), 2 * hx),
        Face("front", (hx, 0.0), (-1.0, 0.0), 2 * hy),
        Face("right", (0.0, -hy), (0.0, 1.0), 2 * hx),
    )


def to_contact_frame(face: Face, position: float, points: FloatArray) -> FloatArray:
    """Object-frame points ``(n, 2)`` expressed in the contact frame at ``position`` on ``face``."""
    origin = np.array(face.point(position))
    basis = np.array([face.normal, face.tangent])  # rows: contact x, contact y
    local: FloatArray = (np.asarray(points, dtype=float).reshape(-1, 2) - origin) @ basis.T
    return local


# --------------------------------------------------------------------------------------------
# stable pushing with line contact


@dataclass(frozen=True)
class LineContact:
    """Everything the stability conditions need, in the contact frame (see module docstring).

    ``half_width`` (m): half the contact segment; ``polygon`` ``(n, 2)``: the object's vertices;
    ``center_of_friction`` (2,); ``support_radius`` (m): largest distance of the support region
    from the centre of friction; ``mu_c``: pusher-object friction coefficient.
    """

    half_width: float
    polygon: FloatArray
    center_of_friction: tuple[float, float]
    support_radius: float
    mu_c: float

    def mirrored(self) -> LineContact:
        """The same contact seen with y flipped: right turns become left turns."""
        poly = np.asarray(self.polygon, dtype=float) * np.array([1.0, -1.0])
        o = self.center_of_friction
        return LineContact(self.half_width, poly, (o[0], -o[1]), self.support_radius, self.mu_c)


def line_contact_on_face(
    size: Sequence[float], face: Face, position: float, width: float, mu_c: float
) -> LineContact:
    """Contact of a flat bumper of ``width`` (m) centred at lateral ``position`` on ``face`` of a
    box of body extents ``size``; the segment is clipped to the face and the contact frame has its
    origin at the middle of the clipped segment. Uniform pressure: the centre of friction is the
    object's centre and the support radius its half-diagonal."""
    lo = max(position - width / 2.0, -face.length / 2.0)
    hi = min(position + width / 2.0, face.length / 2.0)
    if hi - lo <= _TOL:
        raise ValueError(f"bumper at {position} m does not touch face {face.name!r}")
    mid = (lo + hi) / 2.0
    poly = centered_rectangle(float(size[0]), float(size[1]))
    o = to_contact_frame(face, mid, np.zeros((1, 2)))[0]
    return LineContact(
        half_width=(hi - lo) / 2.0,
        polygon=to_contact_frame(face, mid, poly),
        center_of_friction=(float(o[0]), float(o[1])),
        support_radius=0.5 * math.hypot(float(size[0]), float(size[1])),
        mu_c=mu_c,
    )


def _left_halfplanes(c: LineContact) -> list[tuple[float, float, float]]:
    """Conditions F, W1, W2 for a left-turn ICR ``P`` as half-planes ``a . P >= b`` -> (ax, ay, b).

    F is ``P_y - q_y >= |P_x - q_x| / mu_c``: two half-planes per vertex q.
    """
    rows: list[tuple[float, float, float]] = []
    mu = c.mu_c
    for qx, qy in np.asarray(c.polygon, dtype=float):
        # P_y - q_y >= (P_x - q_x)/mu  and  P_y - q_y >= -(P_x - q_x)/mu
        rows.append((-1.0 / mu, 1.0, qy - qx / mu))
        rows.append((1.0 / mu, 1.0, qy + qx / mu))
    o = np.array(c.center_of_friction, dtype=float)
    cl = np.array([0.0, c.half_width])
    cr = np.array([0.0, -c.half_width])
    # W1: P on c_l's side of the perpendicular bisector of c_l - o.
    d1 = cl - o
    rows.append((float(d1[0]), float(d1[1]), float(d1 @ ((cl + o) / 2.0))))
    # W2: P beyond the line through o + (r^2/p^2)(o - c_r), parallel to bisector(c_r, o).
    d2 = o - cr
    p2 = float(d2 @ d2)
    x2 = o + (c.support_radius**2 / p2) * d2
    rows.append((float(d2[0]), float(d2[1]), float(d2 @ x2)))
    return rows


def is_stable_icr(icr: Sequence[float], contact: LineContact, tol: float = 1e-9) -> bool:
    """True when rotating about contact-frame point ``icr`` is a stable push (F, W1 and W2).

    ``icr[1] > 0`` is tested as a left turn, ``< 0`` through the mirror image; ``icr[1] == 0``
    (rotation about a point on the push line) is never stable.
    """
    px, py = float(icr[0]), float(icr[1])
    if abs(py) <= tol:
        return False
    c = contact if py > 0 else contact.mirrored()
    p = np.array([px, abs(py)])
    return all(ax * p[0] + ay * p[1] >= b - tol for ax, ay, b in _left_halfplanes(c))


@dataclass(frozen=True)
class StableSet:
    """Stable ICRs on a line ``x = const`` of the contact frame, as y intervals (m).

    ``left`` is ``(lo, hi)`` with ``0 < lo <= hi`` (``hi`` may be inf) or None when no left turn is
    stable; ``right`` the same for ``-y`` (magnitudes), i.e. the right-turn ICRs are
    ``y in [-hi, -lo]``.
    """

    left: tuple[float, float] | None
    right: tuple[float, float] | None

    def min_radius(self, y_ref: float = 0.0) -> tuple[float, float]:
        """Smallest ``|y - y_ref|`` over stable left and right ICRs (inf when a side is empty)."""
        left = math.inf
        right = math.inf
        if self.left is not None:
            lo, hi = self.left
            left = 0.0 if lo <= y_ref <= hi else min(abs(lo - y_ref), abs(hi - y_ref))
        if self.right is not None:
            lo, hi = -self.right[1], -self.right[0]
            right = 0.0 if lo <= y_ref <= hi else min(abs(lo - y_ref), abs(hi - y_ref))
        return float(left), float(right)


def _interval_on_line(c: LineContact, x: float) -> tuple[float, float] | None:
    lo, hi = _TOL, math.inf
    for ax, ay, b in _left_halfplanes(c):
        rhs = b - ax * x
        if abs(ay) < 1e-15:
            if rhs > 1e-12:
                return None
            continue
        bound = rhs / ay
        if ay > 0:
            lo = max(lo, bound)
        else:
            hi = min(hi, bound)
    return (float(lo), float(hi)) if lo <= hi else None


def stable_icrs_on_line(contact: LineContact, x: float) -> StableSet:
    """The stable ICRs on the contact-frame line ``x = const`` (a car's rear-axle line is
    ``x = -axle_distance``). Each side is one interval because every condition is a half-plane."""
    return StableSet(_interval_on_line(contact, x), _interval_on_line(contact.mirrored(), x))


def stable_turn_radii(contact: LineContact, axle_distance: float) -> tuple[float, float]:
    """Minimum stable turning radii (m) ``(left, right)`` of a car whose rear axle is
    ``axle_distance`` behind the contact, measured from the rear-axle middle, which lies on the
    contact frame's x axis; inf where no turn of that side is stable. No steering limit here."""
    return stable_icrs_on_line(contact, -axle_distance).min_radius(0.0)


def r_min_car(
    size: Sequence[float],
    face: Face,
    position: float,
    width: float,
    mu_c: float,
    axle_distance: float,
    steering_radius: float = 0.0,
) -> float:
    """The car's minimum stable turning radius (m) for a bumper of ``width`` (m) centred at lateral
    ``position`` (m) on ``face`` of a box of body extents ``size``, rear axle ``axle_distance`` (m)
    behind the bumper face.

    One symmetric number for the planner: the larger of the left and right minimum radii (the
    worse side), and never below ``steering_radius`` (``L / tan(max_steer)``). inf when the push
    is unstable for one of the turn directions (e.g. a lone bumper far off the face's middle).
    """
    contact = line_contact_on_face(size, face, position, width, mu_c)
    left, right = stable_turn_radii(contact, axle_distance)
    return max(left, right, steering_radius)


def r_min_object(r_min_car: float, lateral_offsets: Sequence[float]) -> float:
    """Paper eq. 2 for N cars on one face: ``r_min_car + max_i |y_i|`` (m), ``y_i`` the bumper
    middles' lateral offsets (m) from the face middle; both turn directions, so ``|y_i|``."""
    if len(lateral_offsets) == 0:
        raise ValueError("need at least one lateral offset")
    return float(r_min_car) + max(abs(float(y)) for y in lateral_offsets)


def max_lateral_offset(
    face_length: float, bumper_width: float, corner_margin: float = 0.0
) -> float:
    """Farthest bumper-middle offset (m) from the face middle with the whole bumper on the face."""
    return max(0.0, face_length / 2.0 - bumper_width / 2.0 - corner_margin)


# --------------------------------------------------------------------------------------------
# composite contact: the bumpers of a formation on one face as one line contact


def composite_contact(
    size: Sequence[float],
    face: Face,
    positions: Sequence[float] | FloatArray,
    bumper_width: float,
    mu_c: float,
) -> LineContact:
    """The line contact of bumpers of ``bumper_width`` (m) centred at lateral ``positions`` (m) on
    ``face``, pushing together: from the outermost bumper edge to the other, clipped to the face
    (contact frame at the middle of that span, see the module docstring)."""
    if len(positions) == 0:
        raise ValueError("need at least one bumper position")
    lo = min(float(v) for v in positions) - bumper_width / 2.0
    hi = max(float(v) for v in positions) + bumper_width / 2.0
    return line_contact_on_face(size, face, (lo + hi) / 2.0, hi - lo, mu_c)


@dataclass(frozen=True)
class FaceIntervals:
    """Stable ICRs on a face-frame line ``x = const`` for K contact spans, as y intervals (m,
    face frame: from the face middle along the tangent), arrays of shape (K,).

    Left turns (ICR beyond the span's middle on the +y side): ``left_lo <= y <= left_hi``; right
    turns: ``right_lo <= y <= right_hi`` (all y values, so ``right_hi < middle``). An empty side
    has ``lo > hi``. ``middle`` (K,): the spans' middles.
    """

    middle: FloatArray
    left_lo: FloatArray
    left_hi: FloatArray
    right_lo: FloatArray
    right_hi: FloatArray

    def contains(self, y: FloatArray | float, tol: float = 1e-9) -> FloatArray:
        """(K,) bool: the ICR at face-frame ``y`` (scalar or (K,)) is stable for each span."""
        yy = np.asarray(y, dtype=float)
        left = (yy > self.middle + _TOL) & (yy >= self.left_lo - tol) & (yy <= self.left_hi + tol)
        right = (yy < self.middle - _TOL) & (yy >= self.right_lo - tol)
        right &= yy <= self.right_hi + tol
        return np.asarray(left | right)


def _left_interval_many(
    polygon: FloatArray,
    cof: FloatArray,
    support_radius: float,
    mu: float,
    lo: FloatArray,
    hi: FloatArray,
    x: float,
) -> tuple[FloatArray, FloatArray]:
    """Left-turn stable y interval on the line ``x`` for K spans ``[lo, hi]`` (K,), everything in
    one frame: ``polygon`` (K, n, 2) or (n, 2) and ``cof`` (K, 2) or (2,). The same half-planes as
    :func:`_left_halfplanes` (F, W1, W2), with the left-side condition ``y > (lo + hi) / 2``."""
    poly = np.broadcast_to(np.asarray(polygon, dtype=float), (len(lo), *np.shape(polygon)[-2:]))
    o = np.broadcast_to(np.asarray(cof, dtype=float), (len(lo), 2))
    mid = 0.5 * (lo + hi)
    # F: P_y >= q_y + |x - q_x| / mu for every vertex q (a_y = 1 on both half-planes)
    f_lo = np.max(poly[:, :, 1] + np.abs(x - poly[:, :, 0]) / mu, axis=1)
    y_lo = np.maximum(mid + _TOL, f_lo)
    y_hi = np.full(len(lo), math.inf)
    rows = []
    # W1: (c_l - o) . P >= (c_l - o) . (c_l + o) / 2, with c_l = (0, hi)
    d1x, d1y = -o[:, 0], hi - o[:, 1]
    rows.append((d1x, d1y, d1x * (0.5 * o[:, 0]) + d1y * (0.5 * (hi + o[:, 1]))))
    # W2: (o - c_r) . P >= (o - c_r) . (o + (r^2 / p^2)(o - c_r)), with c_r = (0, lo)
    d2x, d2y = o[:, 0], o[:, 1] - lo
    p2 = d2x * d2x + d2y * d2y
    k = support_radius**2 / p2
    rows.append((d2x, d2y, d2x * (o[:, 0] + k * d2x) + d2y * (o[:, 1] + k * d2y)))
    for ax, ay, b in rows:
        rhs = b - ax * x
        pos = ay > 1e-15
        neg = ay < -1e-15
        flat = ~(pos | neg)
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = rhs / np.where(flat, 1.0, ay)
        y_lo = np.where(pos, np.maximum(y_lo, bound), y_lo)
        y_hi = np.where(neg, np.minimum(y_hi, bound), y_hi)
        # a flat row either always holds (rhs <= 0) or never
        y_hi = np.where(flat & (rhs > 1e-12), -math.inf, y_hi)
    return y_lo, y_hi


def composite_intervals(
    size: Sequence[float],
    face: Face,
    lo: Sequence[float] | FloatArray,
    hi: Sequence[float] | FloatArray,
    mu_c: float,
    x: float,
) -> FaceIntervals:
    """Stable ICRs on the face-frame line ``x`` (a rear-axle line: ``x = -bumper_front``) for K
    line contacts spanning face-frame ``[lo[k], hi[k]]`` (m, clipped to the face), vectorised.

    Agrees with :func:`stable_icrs_on_line` of :func:`line_contact_on_face` shifted by each span's
    middle. Uniform pressure: centre of friction at the object's centre, support radius its
    half-diagonal."""
    lo_a = np.maximum(np.asarray(lo, dtype=float), -face.length / 2.0)
    hi_a = np.minimum(np.asarray(hi, dtype=float), face.length / 2.0)
    if np.any(hi_a - lo_a <= _TOL):
        raise ValueError("a contact span does not overlap the face")
    poly = to_contact_frame(face, 0.0, centered_rectangle(float(size[0]), float(size[1])))
    o = to_contact_frame(face, 0.0, np.zeros((1, 2)))[0]
    r = 0.5 * math.hypot(float(size[0]), float(size[1]))
    mid = 0.5 * (lo_a + hi_a)
    left_lo, left_hi = _left_interval_many(poly, o, r, mu_c, lo_a, hi_a, x)
    # right turns: mirror y about each span's middle (y' = 2 mid - y), the span maps onto itself
    k = len(lo_a)
    poly_m = np.broadcast_to(poly, (k, *poly.shape)).copy()
    poly_m[:, :, 1] = 2.0 * mid[:, None] - poly_m[:, :, 1]
    o_m = np.stack([np.full(k, o[0]), 2.0 * mid - o[1]], axis=1)
    m_lo, m_hi = _left_interval_many(poly_m, o_m, r, mu_c, lo_a, hi_a, x)
    return FaceIntervals(mid, left_lo, left_hi, 2.0 * mid - m_hi, 2.0 * mid - m_lo)


def composite_radius(
    size: Sequence[float],
    face: Face,
    positions: Sequence[float] | FloatArray,
    bumper_width: float,
    mu_c: float,
    axle_distance: float,
    y_ref: float = 0.0,
) -> tuple[float, float]:
    """Minimum stable turning radii ``(left, right)`` (m) of bumpers at ``positions`` on ``face``
    acting as one composite contact, for ICRs on the rear-axle line ``axle_distance`` behind the
    face, measured from the lateral position ``y_ref`` (m, face frame; 0: the face middle, the
    formation's reference point); inf where no turn of that side is stable."""
    lo = min(float(v) for v in positions) - bumper_width / 2.0
    hi = max(float(v) for v in positions) + bumper_width / 2.0
    iv = composite_intervals(size, face, [lo], [hi], mu_c, -axle_distance)
    out = []
    for side_lo, side_hi, sign in (
        (iv.left_lo[0], iv.left_hi[0], 1.0),
        (iv.right_lo[0], iv.right_hi[0], -1.0),
    ):
        if side_lo > side_hi:
            out.append(math.inf)
            continue
        # the nearest stable ICR on this side of y_ref (the turn's own side)
        lo_side = float(side_lo) if sign > 0 else -float(side_hi)
        hi_side = float(side_hi) if sign > 0 else -float(side_lo)
        ref = sign * y_ref
        if hi_side <= ref:
            out.append(math.inf)
        else:
            out.append(max(0.0, lo_side - ref))
    return out[0], out[1]


def composite_holds(
    size: Sequence[float],
    face: Face,
    positions: Sequence[float] | FloatArray,
    bumper_width: float,
    mu_c: float,
    axle_distance: float,
    icr_lateral: float | None,
) -> bool:
    """True when bumpers whose middles are at lateral ``positions`` (m, face frame) still push as
    a stable composite contact about the ICR at lateral ``icr_lateral`` (None: a straight push)
    on the rear-axle line ``axle_distance`` behind the face: every bumper middle lies on the face
    (at least half of each bumper presses on it) and the ICR is in the stable set of the contact
    from the outermost bumper edge to the other (clipped to the face). The bound on the slip of
    the bumpers along the face while pushing (tests/sim/test_composite_push.py)."""
    pos = np.asarray(positions, dtype=float)
    if np.any(np.abs(pos) > face.length / 2.0 + _TOL):
        return False
    if icr_lateral is None:
        return True
    spans = composite_intervals(
        size,
        face,
        [float(pos.min()) - bumper_width / 2.0],
        [float(pos.max()) + bumper_width / 2.0],
        mu_c,
        -axle_distance,
    )
    return bool(spans.contains(icr_lateral)[0])


def spread_positions(
    face_length: float, count: int, bumper_width: float, offset: float
) -> FloatArray:
    """Bumper middles (count,) spread evenly over ``[-offset, +offset]`` on a face (one car: the
    middle). The widest layout: its composite contact spans the whole reachable face."""
    if count <= 1:
        return np.zeros(max(count, 0))
    return np.linspace(-offset, offset, count)


def planned_composite_radius(
    scenario: Scenario, face: Face, positions: Sequence[float] | FloatArray
) -> float:
    """The composite radius (m, from the face middle on the cars' rear-axle line) a formation
    whose bumper middles sit at lateral ``positions`` (m, face frame) on ``face`` may be planned
    or steered at: the worse side's bare bound R_F (:func:`composite_radius`) with the room the
    planner keeps for the cars' placement and the creep of the turn before,
    ``(R_F + planner.composite_margin) / (1 - allocation.creep * planner.composite_creep_turn)``,
    and at least the farthest bumper's offset plus the car's steering radius (eq. 6: the
    innermost car turns at ``r - offset`` about the same ICR); inf where a side has no stable
    turn."""
    car = scenario.robots.car
    left, right = composite_radius(
        scenario.object.size,
        face,
        positions,
        car.bumper_width,
        scenario.robots.mu_contact,
        car.bumper_front,
    )
    creep = scenario.allocation.creep * scenario.planner.composite_creep_turn
    r_comp = (max(left, right) + scenario.planner.composite_margin) / max(1.0 - creep, 1e-9)
    offset = max((abs(float(v)) for v in positions), default=0.0)
    return max(r_comp, offset + car.min_turning_radius, car.min_turning_radius)


def contacts_face(size: Sequence[float], normal: Sequence[float]) -> Face:
    """The face of a box of body extents ``size`` whose inward normal is ``normal``."""
    for face in object_faces(size):
        if math.dist(face.normal, normal) < 1e-6:
            return face
    raise CarpushError(f"no face of the object has the inward normal {tuple(normal)}")


@dataclass(frozen=True)
class FormationRadii:
    """Turning radii (m) of the pushing formation, from its reference point (the cars' rear-axle
    line at the face middle) unless noted.

    ``r_min_car``: one car pushing at the middle of the face alone (worse side, steering floor).
    ``r_min_per_car``: the paper's eq. 2, ``r_min_car`` plus the farthest bumper offset.
    ``r_min_composite``: the composite contact of the widest layout, with room for the cars'
    placement and the creep of the turn before (``planner.composite_margin`` and
    ``composite_creep_turn``, ``allocation.creep``), and at least the farthest offset plus the
    steering radius (every car's own radius drivable);
    inf where it does not exist. ``r_min_object``: the radius the planner uses (under the
    composite bound ``r_min_composite`` times ``1 + planner.turn_headroom``, at most
    ``r_min_per_car``: room for the feedback, which may tighten to ``r_min_composite``); ``stability``:
    which bound that is ("composite" or "per_car"); ``note``: why the composite bound is not used
    when it was asked for ("" otherwise).
    """

    r_min_car: float
    r_min_per_car: float
    r_min_composite: float
    r_min_object: float
    stability: StabilityMode
    note: str = ""


def team_radii(scenario: Scenario, stability: StabilityMode | None = None) -> FormationRadii:
    """The formation's radii for ``scenario`` (every car on one long face, the paper's
    configuration A) with ``stability`` ("composite" or "per_car"; default
    ``scenario.planner.stability``).

    Composite: the widest layout (bumpers spread evenly to the face's reachable ends) has the
    widest composite contact, whose stable set contains every narrower one's; its radius is the
    smallest any layout can have. It is used when it is finite, below the per-car bound, and every
    car of that layout can drive its own arc (its rear axle at least ``L / tan(max_steer)`` from
    the ICR); otherwise the per-car bound is used and ``note`` says why.
    """
    obj = scenario.object
    team = scenario.robots
    car = team.car
    mode = scenario.planner.stability if stability is None else stability
    rear = object_faces(obj.size)[0]
    r_car = r_min_car(
        obj.size,
        rear,
        0.0,
        car.bumper_width,
        team.mu_contact,
        car.bumper_front,
        car.min_turning_radius,
    )
    offset = max_lateral_offset(rear.length, car.bumper_width, scenario.allocation.corner_margin)
    r_per_car = r_min_object(r_car, [offset])
    positions = spread_positions(rear.length, team.count, car.bumper_width, offset)
    r_comp = planned_composite_radius(scenario, rear, positions)
    if mode == "per_car":
        return FormationRadii(r_car, r_per_car, r_comp, r_per_car, "per_car")
    if not math.isfinite(r_comp):
        note = "the composite contact has no stable turn of one side"
    elif r_comp >= r_per_car:
        note = f"the composite radius {r_comp:.3f} m is no smaller than the per-car bound"
    else:
        r_plan = min(r_per_car, r_comp * (1.0 + scenario.planner.turn_headroom))
        return FormationRadii(r_car, r_per_car, r_comp, r_plan, "composite")
    return FormationRadii(r_car, r_per_car, r_comp, r_per_car, "per_car", note)


def formation_radii(scenario: Scenario) -> tuple[float, float]:
    """``(r_min_car, r_min_object)`` (m) the planner uses for ``scenario`` (see
    :func:`team_radii`; with ``planner.stability = "per_car"`` the paper's eq. 2).

    The per-car bound is conservative, and more so for long objects: (W2) with the support radius
    of the whole face binds for one short bumper (defaults: 1.672 m for 0.8 m, 3.49 m for a 1.2 m
    face), while the composite contact of the cars spread over the face has (F) binding,
    ``w/2 + (d_ax + D)/mu_c`` (1.356 m for 0.8 m) before the margin.
    """
    r = team_radii(scenario)
    return r.r_min_car, r.r_min_object
