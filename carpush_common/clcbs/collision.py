"""Exact swept collision checks for car footprints moving along arcs and lines.

A *motion* is one time step of one car: ``(start pose, curvature, length)`` with the signed arc
``length`` (m, negative backwards, 0 for a wait) driven at constant speed over the step, so the pose
at fraction ``tau`` in [0, 1] of the step is the start advanced by ``tau * length`` along a path of
signed ``curvature`` (1/m). Every car's motion in a step is parametrised by the same ``tau``.

Shapes: the car's footprint (a rectangle in its rear-axle frame), discs ``(x, y, r)``, oriented
rectangles ``(cx, cy, yaw, hx, hy)`` (centre, heading, half extents) and the map bounds.
Clearances are signed lower bounds on the distance (m): exact for rectangle-disc; the separating
axis gap for rectangle-rectangle (exact penetration depth when overlapping, a lower bound of the
distance when apart), which keeps every test conservative.

Swept test: no point of a footprint moves more than ``v * dtau`` m in ``dtau`` (``v`` from the arc
and the footprint's farthest corner from the turning centre), so clearance is ``v``-Lipschitz in
``tau`` and an interval between samples with clearances ``c0, c1`` is free when
``c0 + c1 > v_total * dtau``. Intervals that this does not certify are bisected until
``v_total * dtau`` falls below the tolerance. Hence a motion accepted by :func:`motion_free` never
overlaps anything, at any instant, by construction (not just at the samples).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from carpush_common.geometry import FloatArray, Pose
from carpush_common.kinematics import advance, advance_many

MotionTuple = tuple[tuple[float, float, float], float, float]  # (start, curvature, length)


@dataclass(frozen=True)
class Footprint:
    """A car's rectangle: ``front`` m ahead of the rear axle, ``back`` m behind, ``width`` m."""

    front: float
    back: float
    width: float

    @property
    def offset(self) -> float:
        """Distance (m) from the rear axle to the rectangle's centre, along the heading."""
        return 0.5 * (self.front - self.back)

    @property
    def half_length(self) -> float:
        return 0.5 * (self.front + self.back)

    @property
    def half_width(self) -> float:
        return 0.5 * self.width

    @property
    def reach(self) -> float:
        """Farthest footprint point from the rear axle (m)."""
        return math.hypot(max(self.front, self.back), 0.5 * self.width)

    def speed_factor(self, curvature: float) -> float:
        """Largest distance moved by a footprint point per metre of rear-axle arc."""
        if curvature == 0.0:
            return 1.0
        rho = math.hypot(max(self.front, self.back), 1.0 / abs(curvature) + 0.5 * self.width)
        return rho * abs(curvature)

    def box(self, pose: Sequence[float]) -> tuple[float, float, float, float, float]:
        """The footprint at ``pose`` as an oriented rectangle ``(cx, cy, yaw, hx, hy)``."""
        c, s = math.cos(pose[2]), math.sin(pose[2])
        o = self.offset
        return (pose[0] + o * c, pose[1] + o * s, pose[2], self.half_length, self.half_width)

    def corners(self, pose: Sequence[float]) -> FloatArray:
        """Footprint corners ``(4, 2)`` in the world, counter-clockwise."""
        c, s = math.cos(pose[2]), math.sin(pose[2])
        local = np.array(
            [
                [-self.back, -0.5 * self.width],
                [self.front, -0.5 * self.width],
                [self.front, 0.5 * self.width],
                [-self.back, 0.5 * self.width],
            ]
        )
        out: FloatArray = local @ np.array([[c, s], [-s, c]]) + np.array([pose[0], pose[1]])
        return out


def motion_poses(motion: MotionTuple, taus: FloatArray) -> FloatArray:
    """Poses ``(n, 3)`` of a motion at fractions ``taus`` ``(n,)`` (heading not wrapped)."""
    start, kappa, length = motion
    s = np.asarray(taus, dtype=float) * length
    return advance_many(np.asarray(start, dtype=float), kappa, s, wrap=False)


def motion_pose(motion: MotionTuple, tau: float) -> Pose:
    """Pose of a motion at fraction ``tau`` (heading not wrapped)."""
    start, kappa, length = motion
    return advance(start, kappa, tau * length, wrap=False)


def motion_speed(fp: Footprint, motion: MotionTuple) -> float:
    """Lipschitz constant (m per unit tau) of the footprint's points over the motion."""
    return abs(motion[2]) * fp.speed_factor(motion[1])


# ---------------------------------------------------------------------------------------------
# clearances between shapes (vectorised; broadcasting on leading axes)


def footprint_boxes(fp: Footprint, poses: FloatArray) -> FloatArray:
    """Oriented rectangles ``(..., 5)`` of the footprint at rear-axle ``poses`` ``(..., 3)``."""
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    out = np.empty((*poses.shape[:-1], 5))
    out[..., 0] = poses[..., 0] + fp.offset * c
    out[..., 1] = poses[..., 1] + fp.offset * s
    out[..., 2] = poses[..., 2]
    out[..., 3] = fp.half_length
    out[..., 4] = fp.half_width
    return out


def box_box_clearance(a: FloatArray, b: FloatArray) -> FloatArray:
    """Separating-axis gap (m) between oriented rectangles ``a`` and ``b`` ``(..., 5)``:
    > 0 apart (a lower bound of their distance), < 0 overlapping (minus the penetration depth)."""
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    ca, sa = np.cos(a[..., 2]), np.sin(a[..., 2])
    cb, sb = np.cos(b[..., 2]), np.sin(b[..., 2])
    c = np.abs(ca * cb + sa * sb)  # |cos(b - a)|
    s = np.abs(sa * cb - ca * sb)  # |sin(b - a)|
    hax, hay, hbx, hby = a[..., 3], a[..., 4], b[..., 3], b[..., 4]
    g1 = np.abs(dx * ca + dy * sa) - hax - (hbx * c + hby * s)
    g2 = np.abs(-dx * sa + dy * ca) - hay - (hbx * s + hby * c)
    g3 = np.abs(dx * cb + dy * sb) - hbx - (hax * c + hay * s)
    g4 = np.abs(-dx * sb + dy * cb) - hby - (hax * s + hay * c)
    gap: FloatArray = np.maximum(np.maximum(g1, g2), np.maximum(g3, g4))
    return gap


def rect_rect_gap(
    ax: FloatArray,
    ay: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    bx: FloatArray,
    by: FloatArray,
    cb: FloatArray,
    sb: FloatArray,
    hx: float,
    hy: float,
) -> FloatArray:
    """:func:`box_box_clearance` of rectangles with the same half extents ``hx``, ``hy``, given
    their centres and the cosines and sines of their headings (broadcasting arrays): the same
    separating-axis gap, without trigonometry."""
    dx = bx - ax
    dy = by - ay
    c = np.abs(ca * cb + sa * sb)
    s = np.abs(sa * cb - ca * sb)
    ex = hx + hx * c + hy * s
    ey = hy + hx * s + hy * c
    g1 = np.abs(dx * ca + dy * sa) - ex
    g2 = np.abs(dy * ca - dx * sa) - ey
    g3 = np.abs(dx * cb + dy * sb) - ex
    g4 = np.abs(dy * cb - dx * sb) - ey
    return np.maximum(np.maximum(g1, g2), np.maximum(g3, g4))


def rect_disc_gap(
    ax: FloatArray,
    ay: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    hx: float,
    hy: float,
    dx: FloatArray,
    dy: FloatArray,
    r: FloatArray,
) -> FloatArray:
    """:func:`box_disc_clearance` of rectangles (centres, heading cosines and sines, half
    extents ``hx``, ``hy``) and discs (centres, radii), broadcasting: exact signed distance."""
    px = dx - ax
    py = dy - ay
    qx = np.abs(px * ca + py * sa) - hx
    qy = np.abs(py * ca - px * sa) - hy
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    inside = np.minimum(np.maximum(qx, qy), 0.0)
    return np.asarray(outside + inside - r, dtype=float)


def box_disc_clearance(a: FloatArray, d: FloatArray) -> FloatArray:
    """Signed distance (m) between oriented rectangles ``a`` ``(..., 5)`` and discs ``d``
    ``(..., 3)`` (x, y, r): exact, negative when they overlap."""
    dx = d[..., 0] - a[..., 0]
    dy = d[..., 1] - a[..., 1]
    ca, sa = np.cos(a[..., 2]), np.sin(a[..., 2])
    qx = np.abs(dx * ca + dy * sa) - a[..., 3]
    qy = np.abs(-dx * sa + dy * ca) - a[..., 4]
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    inside = np.minimum(np.maximum(qx, qy), 0.0)
    return np.asarray(outside + inside - d[..., 2], dtype=float)


def box_bounds_clearance(a: FloatArray, bounds: Sequence[float]) -> FloatArray:
    """How far (m) rectangles ``a`` ``(..., 5)`` lie inside ``bounds`` (xmin, ymin, xmax, ymax);
    negative when a corner sticks out."""
    c, s = np.abs(np.cos(a[..., 2])), np.abs(np.sin(a[..., 2]))
    ex = a[..., 3] * c + a[..., 4] * s
    ey = a[..., 3] * s + a[..., 4] * c
    xmin, ymin, xmax, ymax = bounds
    return np.minimum(
        np.minimum(a[..., 0] - ex - xmin, xmax - a[..., 0] - ex),
        np.minimum(a[..., 1] - ey - ymin, ymax - a[..., 1] - ey),
    )


def point_bounds_clearance(p: FloatArray, bounds: Sequence[float]) -> FloatArray:
    """How far (m) points ``p`` ``(..., >=2)`` lie inside ``bounds``; negative outside."""
    xmin, ymin, xmax, ymax = bounds
    return np.minimum(
        np.minimum(p[..., 0] - xmin, xmax - p[..., 0]),
        np.minimum(p[..., 1] - ymin, ymax - p[..., 1]),
    )


# ---------------------------------------------------------------------------------------------
# the swept test


@dataclass(frozen=True)
class Obstacles:
    """What a moving footprint must keep clear of during one time step.

    ``discs`` ``(m, 3)``; ``boxes`` ``(k, 5)`` static rectangles; ``box_margin`` ``(k,)`` optional
    per-box margin replacing the common one (e.g. negative to let a bumper touch a pushed object);
    ``movers``: other footprints' motions in the same step (same :class:`Footprint`);
    ``bounds`` with ``bounds_mode`` "pose" (rear axle inside) or "body" (footprint inside), or None.
    """

    discs: FloatArray
    boxes: FloatArray
    box_margin: FloatArray | None = None
    movers: Sequence[MotionTuple] = ()
    bounds: tuple[float, float, float, float] | None = None
    bounds_mode: str = "pose"

    @staticmethod
    def empty() -> Obstacles:
        return Obstacles(np.zeros((0, 3)), np.zeros((0, 5)))


_EMPTY_DISCS = np.zeros((0, 3))
_EMPTY_BOXES = np.zeros((0, 5))


class _Columns:
    """The clearance functions of one motion against each obstacle, as columns of a matrix."""

    def __init__(
        self, fp: Footprint, motion: MotionTuple, obs: Obstacles, margin: float, reach_pad: float
    ) -> None:
        self.fp = fp
        self.motion = motion
        self.bounds = obs.bounds
        self.bounds_mode = obs.bounds_mode
        v_self = motion_speed(fp, motion)
        (x0, y0, _), _, length = motion
        reach = abs(length) + fp.reach + reach_pad
        discs, boxes = obs.discs, obs.boxes
        if discs.shape[0]:
            near = np.hypot(discs[:, 0] - x0, discs[:, 1] - y0) <= reach + discs[:, 2]
            discs = discs[near]
        if boxes.shape[0]:
            rad = np.hypot(boxes[:, 3], boxes[:, 4])
            near = np.hypot(boxes[:, 0] - x0, boxes[:, 1] - y0) <= reach + rad
            box_margin = obs.box_margin[near] if obs.box_margin is not None else None
            boxes = boxes[near]
        else:
            box_margin = None
        movers = []
        for m in obs.movers:
            mx, my = m[0][0], m[0][1]
            if math.hypot(mx - x0, my - y0) <= reach + abs(m[2]) + fp.reach:
                movers.append(m)
        self.discs = discs
        self.boxes = boxes
        self.movers = movers
        n_b = 0
        if self.bounds is not None:
            # the rear axle stays within |length| of its start, the footprint within reach more
            far = abs(length) + (fp.reach if self.bounds_mode != "pose" else 0.0)
            xmin, ymin, xmax, ymax = self.bounds
            if min(x0 - xmin, xmax - x0, y0 - ymin, ymax - y0) <= far:
                n_b = 1
        self.n_bounds = n_b
        self.n = n_b + discs.shape[0] + boxes.shape[0] + len(movers)
        v = np.full(self.n, v_self)
        if n_b and self.bounds_mode == "pose":
            v[0] = abs(length)
        for i, m in enumerate(movers):
            v[n_b + discs.shape[0] + boxes.shape[0] + i] += motion_speed(fp, m)
        self.v = v
        mg = np.full(self.n, margin)
        if n_b:
            mg[0] = 0.0
        if box_margin is not None:
            mg[n_b + discs.shape[0] : n_b + discs.shape[0] + boxes.shape[0]] = box_margin
        self.margin = mg

    def matrix(self, taus: FloatArray) -> FloatArray:
        """Clearances ``(len(taus), n)`` at the given fractions."""
        poses = motion_poses(self.motion, taus)
        a = footprint_boxes(self.fp, poses)
        parts = []
        if self.n_bounds:
            if self.bounds_mode == "pose":
                parts.append(point_bounds_clearance(poses, self.bounds)[:, None])  # type: ignore[arg-type]
            else:
                parts.append(box_bounds_clearance(a, self.bounds)[:, None])  # type: ignore[arg-type]
        if self.discs.shape[0]:
            parts.append(box_disc_clearance(a[:, None, :], self.discs[None, :, :]))
        if self.boxes.shape[0]:
            parts.append(box_box_clearance(a[:, None, :], self.boxes[None, :, :]))
        if self.movers:
            others = np.stack(
                [footprint_boxes(self.fp, motion_poses(m, taus)) for m in self.movers], axis=1
            )
            parts.append(box_box_clearance(a[:, None, :], others))
        return np.concatenate(parts, axis=1) if parts else np.zeros((len(taus), 0))

    def value(self, tau: float, col: int) -> float:
        """Clearance of one column at one fraction."""
        return float(self.single(np.array([tau]), col)[0])

    def single(self, taus: FloatArray, col: int) -> FloatArray:
        poses = motion_poses(self.motion, taus)
        a = footprint_boxes(self.fp, poses)
        if col < self.n_bounds:
            if self.bounds_mode == "pose":
                return point_bounds_clearance(poses, self.bounds)  # type: ignore[arg-type]
            return box_bounds_clearance(a, self.bounds)  # type: ignore[arg-type]
        j = col - self.n_bounds
        if j < self.discs.shape[0]:
            return box_disc_clearance(a, self.discs[j])
        j -= self.discs.shape[0]
        if j < self.boxes.shape[0]:
            return box_box_clearance(a, self.boxes[j])
        j -= self.boxes.shape[0]
        return box_box_clearance(a, footprint_boxes(self.fp, motion_poses(self.movers[j], taus)))


def _samples(v_max: float, spacing: float) -> int:
    return max(2, min(64, math.ceil(v_max / spacing)))


_TAUS: dict[int, FloatArray] = {}


def _taus(k: int) -> FloatArray:
    t = _TAUS.get(k)
    if t is None:
        t = _TAUS[k] = np.linspace(0.0, 1.0, k + 1)
    return t


def motion_free(
    fp: Footprint,
    motion: MotionTuple,
    obs: Obstacles,
    margin: float = 0.0,
    tol: float = 1e-3,
    spacing: float = 0.25,
) -> bool:
    """True when the footprint keeps more than ``margin`` m from every obstacle during the whole
    motion (for bounds: stays inside). Exact up to ``tol``: a motion whose clearance dips to
    within ``tol`` of ``margin`` may be rejected, one that overlaps is always rejected."""
    cols = _Columns(fp, motion, obs, margin, margin + float(obs.discs[:, 2].max(initial=0.0)))
    if cols.n == 0:
        return True
    v_max = float(cols.v.max())
    k = _samples(v_max, spacing) if v_max > 0 else 1
    taus = _taus(k)
    c = cols.matrix(taus) - cols.margin[None, :]
    if np.any(c <= 0.0):
        return False
    if v_max == 0.0:
        return True
    dtau = 1.0 / k
    bad = (c[:-1] + c[1:]) <= (cols.v * dtau)[None, :]
    if not bad.any():
        return True
    ii, jj = np.nonzero(bad)
    return _refine_all(cols, taus[ii], taus[ii + 1], c[ii, jj], c[ii + 1, jj], jj, tol)


def _refine_all(
    cols: _Columns,
    a: FloatArray,
    b: FloatArray,
    ca: FloatArray,
    cb: FloatArray,
    j: np.ndarray,
    tol: float,
) -> bool:
    """Bisect all uncertified intervals ``[a, b]`` of columns ``j`` together, one vectorised
    clearance evaluation per level, until each is certified clear (True) or one fails (False)."""
    v = cols.v[j]
    m = cols.margin[j]
    while a.shape[0]:
        if np.any(v * (b - a) < tol):
            return False
        mid = 0.5 * (a + b)
        uniq, inv = np.unique(mid, return_inverse=True)
        cm = cols.matrix(uniq)[inv, j] - m
        if np.any(cm <= 0.0):
            return False
        a = np.concatenate([a, mid])
        b = np.concatenate([mid, b])
        ca, cb = np.concatenate([ca, cm]), np.concatenate([cm, cb])
        j = np.concatenate([j, j])
        v, m = np.concatenate([v, v]), np.concatenate([m, m])
        keep = ca + cb <= v * (b - a)
        a, b, ca, cb, j, v, m = a[keep], b[keep], ca[keep], cb[keep], j[keep], v[keep], m[keep]
    return True


def first_hit(
    fp: Footprint,
    motion: MotionTuple,
    obs: Obstacles,
    margin: float = 0.0,
    tol: float = 1e-3,
    spacing: float = 0.25,
) -> float | None:
    """The fraction of the motion up to which it is certified clear of ``obs`` (by more than
    ``margin``) before the first contact; None when :func:`motion_free` would accept it."""
    cols = _Columns(fp, motion, obs, margin, margin + float(obs.discs[:, 2].max(initial=0.0)))
    if cols.n == 0:
        return None
    v_max = float(cols.v.max())
    k = _samples(v_max, spacing) if v_max > 0 else 1
    taus = _taus(k)
    c = cols.matrix(taus) - cols.margin[None, :]
    if np.any(c[0] <= 0.0):
        return 0.0
    best: float | None = None
    for i in range(k):
        if best is not None and taus[i] >= best:
            break
        for j in range(cols.n):
            a, b, ca, cb = taus[i], taus[i + 1], c[i, j], c[i + 1, j]
            hit = _first_in(cols, j, a, b, ca, cb, tol)
            if hit is not None and (best is None or hit < best):
                best = hit
    return best


def _first_in(
    cols: _Columns, j: int, a: float, b: float, ca: float, cb: float, tol: float
) -> float | None:
    """Left-most point of [a, b] from which column ``j`` is no longer certified clear."""
    v = cols.v[j]
    m = cols.margin[j]
    stack = [(a, b, ca, cb)]
    while stack:
        a, b, ca, cb = stack.pop()
        if ca <= 0.0:
            return a
        if ca + cb > v * (b - a):
            continue
        if v * (b - a) < tol:
            return a
        mid = 0.5 * (a + b)
        cm = cols.value(mid, j) - m
        stack.append((mid, b, cm, cb))  # the right half after the left one
        stack.append((a, mid, ca, cm))
    return None


@dataclass(frozen=True)
class Overlap:
    """A violation found by :func:`motion_overlap`: at fraction ``tau`` the footprint penetrates
    obstacle ``kind`` ("bounds", "disc", "box", "mover") number ``index`` by ``depth`` m."""

    tau: float
    kind: str
    index: int
    depth: float


def motion_overlap(
    fp: Footprint,
    motion: MotionTuple,
    obs: Obstacles,
    tol: float = 1e-3,
    touch: float = 1e-6,
    spacing: float = 0.1,
) -> Overlap | None:
    """The deepest sampled overlap of the motion with an obstacle, or None when there is none.

    For validation: finds every penetration deeper than ``tol`` m at any instant (and reports
    nothing for contacts within ``touch`` m); per-box ``box_margin`` values below zero widen the
    allowed touching for those boxes."""
    cols = _Columns(fp, motion, obs, 0.0, float(obs.discs[:, 2].max(initial=0.0)))
    if cols.n == 0:
        return None
    allow = np.maximum(-np.minimum(cols.margin, 0.0), touch)
    v_max = float(cols.v.max())
    k = _samples(v_max, spacing) if v_max > 0 else 1
    taus = _taus(k)
    c = cols.matrix(taus)
    worst: Overlap | None = None

    def note(tau: float, j: int, val: float) -> None:
        nonlocal worst
        if val < -allow[j] and (worst is None or -val > worst.depth):
            worst = Overlap(tau, *cols_kind(cols, j), depth=-val)

    for i, j in zip(*np.nonzero(c < -allow[None, :]), strict=True):
        note(float(taus[i]), int(j), float(c[i, j]))
    if v_max > 0.0:
        dtau = 1.0 / k
        shifted = c + allow[None, :]
        bad = (shifted[:-1] + shifted[1:]) <= (cols.v * dtau)[None, :]
        for i, j in zip(*np.nonzero(bad), strict=True):
            stack = [(float(taus[i]), float(taus[i + 1]), shifted[i, j], shifted[i + 1, j])]
            v = cols.v[j]
            while stack:
                a, b, ca, cb = stack.pop()
                if ca + cb > v * (b - a) or v * (b - a) < tol or ca < 0 or cb < 0:
                    continue
                mid = 0.5 * (a + b)
                cm = cols.value(mid, int(j))
                note(mid, int(j), cm)
                cm += allow[j]
                stack.append((a, mid, ca, cm))
                stack.append((mid, b, cm, cb))
    return worst


def cols_kind(cols: _Columns, j: int) -> tuple[str, int]:
    if j < cols.n_bounds:
        return ("bounds", 0)
    j -= cols.n_bounds
    if j < cols.discs.shape[0]:
        return ("disc", j)
    j -= cols.discs.shape[0]
    if j < cols.boxes.shape[0]:
        return ("box", j)
    return ("mover", j - cols.boxes.shape[0])


def pose_clearance(fp: Footprint, pose: Sequence[float], obs: Obstacles) -> float:
    """Smallest clearance (m) of the footprint at a fixed ``pose`` to ``obs`` (movers at their
    start poses); +inf when nothing is near."""
    return motion_clearance_min(fp, (tuple(pose), 0.0, 0.0), obs)  # type: ignore[arg-type]


def motion_clearance_min(fp: Footprint, motion: MotionTuple, obs: Obstacles) -> float:
    cols = _Columns(fp, motion, obs, 0.0, float(obs.discs[:, 2].max(initial=0.0)))
    if cols.n == 0:
        return math.inf
    return float(cols.matrix(np.array([0.0])).min())


def swept_cover(fp: Footprint, motion: MotionTuple, pieces: int = 4) -> FloatArray:
    """Rectangles ``(n, 5)`` whose union contains every footprint of the motion: footprints at
    ``pieces + 1`` evenly spaced fractions, each grown by half the largest point displacement
    between samples."""
    if motion[2] == 0.0:
        return footprint_boxes(fp, motion_poses(motion, np.array([0.0])))
    grow = 0.5 * motion_speed(fp, motion) / pieces
    boxes = footprint_boxes(fp, motion_poses(motion, np.linspace(0.0, 1.0, pieces + 1)))
    boxes[:, 3] += grow
    boxes[:, 4] += grow
    return boxes


__all__ = [
    "Footprint",
    "MotionTuple",
    "Obstacles",
    "Overlap",
    "box_bounds_clearance",
    "box_box_clearance",
    "box_disc_clearance",
    "first_hit",
    "footprint_boxes",
    "motion_free",
    "motion_overlap",
    "motion_pose",
    "motion_poses",
    "motion_speed",
    "point_bounds_clearance",
    "pose_clearance",
    "rect_disc_gap",
    "rect_rect_gap",
    "swept_cover",
]
