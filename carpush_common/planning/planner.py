"""Hybrid A* over the pushed object's pose, with analytic Dubins expansion to the goal.

The pushing formation (object plus the cars on its rear face, docs/architecture.md) moves like one
car whose reference point sits at ``(x_axle, 0)`` in the object frame, ``x_axle = -size_x/2 -
car.bumper_front``. The search runs over that reference pose ``(x, y, theta)`` (world frame, m and
rad; theta is also the object's heading) with forward-only primitives: straight, and left and right
arcs of radius ``r_min_object`` about the reference point. The result is mapped back to object
poses as :class:`~carpush_common.planning.plan.Segment` objects.

Either long face (``PlannerParams.face_changes``): a box is symmetric under a turn by pi, so the
formation pushing its front face is the rear formation of the object turned by pi
(:func:`face_reference`); nodes carry the pushed face, the search may start on either, and a change
of face in place jumps the reference pose by ``(-2 x_axle, 0, pi)`` where the object's footprint
grown by ``face_change_room`` is free, at the cost of :func:`face_change_cost` (docs/architecture.md,
"Teams of 3 and 4 cars").

Collisions: the formation's footprint (:func:`formation_footprint`, two rectangles) is tested
against box and circle obstacles and the arena bounds at poses spaced at most
``PlannerParams.collision_step`` apart along every primitive and Dubins path, with the footprint
grown by ``clearance`` plus the largest distance any footprint point can travel between two samples,
so the continuous sweep is covered, not just its sample poses. (Between the start pose, checked
with ``clearance`` alone, and the first sample the kept distance may shrink by that travel,
``collision_step / 2 * (1 + reach / r_min_object)``, about 3 cm.) A broad phase decides most poses
from a signed-distance grid of the obstacles and discs covering the footprint; the rest get the
exact test (separating axes for boxes, which errs towards collision within the margin near
corners; exact distances for circles).

Heuristic: ``max(Dubins length ignoring obstacles, grid cost-to-go)``, weighted by
``heuristic_weight`` (above 1 the path may be longer than the best at this resolution, a few per
cent in the benchmarks, in exchange for far fewer expansions; with the narrow-gap penalty the
heuristic is not admissible anyway). The grid cost-to-go is a Dijkstra over the
arena for the centre of the largest disc inside the footprint, with cells blocked only where that
disc cannot be, so an infinite value proves the goal unreachable; cells where the formation's
lateral half-width does not fit cost ``1 + narrow_penalty`` times more.

Like every hybrid A*, the search keeps one pose per (cell, heading bin), so it can miss a path that
needs a pose it pruned: "unreachable" after the open set runs dry means no path was found at this
resolution (a finer one may find one), while "unreachable" from the grid before the search is a
proof.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from carpush_common.config import PlannerParams, Scenario
from carpush_common.curves.dubins import DubinsPath, advance, dubins_all, dubins_distance
from carpush_common.errors import PlanningError
from carpush_common.geometry import FloatArray, Pose, compose, rectangle, wrap_angle
from carpush_common.planning.mechanics import max_lateral_offset, spread_positions
from carpush_common.planning.plan import PUSHED_FACES, FaceChange, Segment
from carpush_common.planning.repositioning import face_change_time_bound

_KINDS = ("straight", "left", "right")
_FLIP = 3  # node kind: a change of pushed face (rear <-> front) in place
# The grid heuristic never uses more cells than this, whatever the arena size (bounded time).
_MAX_GRID_CELLS = 250_000
# Pieces shorter than this (m) are rounding noise of the Dubins closed forms and are dropped.
_MIN_PIECE = 1e-9
# Broad phase: signed-distance grid spacing (m) and the footprint's covering-disc cell size (m).
_SDF_RESOLUTION = 0.05
_DISC_CELL = 0.2
# Spacing (m) of the coarse first look along a Dubins shot, before the dense check.
_SHOT_SCREEN_STEP = 0.25
# Shot samples near an obstacle are checked again this many times finer (a smaller margin),
# at most this many times over.
_FINE = 5
_REFINE_LEVELS = 2
# Coarse cell (m) and heading bin (rad) within which one blocked Dubins shot stands for all.
_SHOT_CELL = 0.4
_SHOT_BIN = 2.0 * math.pi / 16

BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class PathPlan:
    """The planner's result.

    ``segments``: object-pose segments from start to goal (world frame), same-kind neighbours
    merged; ``expansions``: hybrid A* nodes expanded; ``elapsed``: wall time (s) of the whole call;
    ``used_analytic``: True when the path ends with a Dubins shot (it then ends exactly at the goal),
    False when a search node within the goal tolerances ended it; ``r_min_object``: the reference
    point's turning radius (m) used; ``face_changes``: the cusps where the cars change face (each
    segment's ``face`` says which face pushes it).
    """

    segments: tuple[Segment, ...]
    expansions: int
    elapsed: float
    used_analytic: bool
    r_min_object: float
    face_changes: tuple[FaceChange, ...] = ()

    @property
    def length(self) -> float:
        """Total arc length (m) travelled by the object's centre."""
        return sum(s.length for s in self.segments)


def reference_offset(scenario: Scenario) -> float:
    """``x_axle`` (m): body-x of the formation's reference point (the cars' rear-axle line)."""
    return -scenario.object.size[0] / 2.0 - scenario.robots.car.bumper_front


def formation_footprint(scenario: Scenario) -> tuple[FloatArray, FloatArray]:
    """The region the formation covers, in the object frame: ``(object, cars)``, each ``(4, 2)``.

    ``cars`` is the band behind the rear face (body x = -size_x/2) where the cars sit: depth
    ``car.length`` (chassis rear to bumper face) and width the larger of the face and the span
    the chassis can reach when its bumper lies anywhere on the face (a chassis wider than the
    bumper overhangs the face's ends).
    """
    sx, sy = scenario.object.size[0], scenario.object.size[1]
    car = scenario.robots.car
    half_w = max(sy, car.chassis_width, sy - car.bumper_width + car.chassis_width) / 2.0
    obj = rectangle(-sx / 2.0, sx / 2.0, -sy / 2.0, sy / 2.0)
    cars = rectangle(-sx / 2.0 - car.length, -sx / 2.0, -half_w, half_w)
    return obj, cars


class _Collider:
    """Exact footprint-versus-obstacle tests for many reference poses at once."""

    def __init__(
        self,
        scenario: Scenario,
        x_axle: float,
        deadline: float = math.inf,
        footprint: tuple[FloatArray, ...] | None = None,
        broad_phase: bool = True,
    ) -> None:
        self.deadline = deadline  # time.perf_counter() value after which set-up gives up
        rects = []
        polys = formation_footprint(scenario) if footprint is None else footprint
        for poly in polys:
            x0, y0 = poly.min(axis=0)
            x1, y1 = poly.max(axis=0)
            rects.append(((x0 + x1) / 2.0 - x_axle, (y0 + y1) / 2.0, (x1 - x0) / 2, (y1 - y0) / 2))
        r = np.array(rects)
        self.rx, self.ry, self.ra, self.rb = r[:, 0], r[:, 1], r[:, 2], r[:, 3]
        corners = []
        for cx, cy, a, b in rects:
            corners += [(cx - a, cy - b), (cx + a, cy - b), (cx + a, cy + b), (cx - a, cy + b)]
        self.corners = np.array(corners)
        # farthest footprint point from the reference point
        self.reach = float(np.max(np.hypot(self.corners[:, 0], self.corners[:, 1])))
        # the largest disc inside the footprint, ``(x, y, radius)`` in the reference frame: the
        # object and car rectangles abut along x, so their x-union over their common y-range is
        # also inside
        candidates = list(rects)
        if len(rects) == 2:
            (ax, ay, aa, ab), (bx, by, ba, bb) = rects
            y_lo, y_hi = max(ay - ab, by - bb), min(ay + ab, by + bb)
            if abs(abs(ax - bx) - (aa + ba)) < 1e-9 and y_hi > y_lo:
                x_lo, x_hi = min(ax - aa, bx - ba), max(ax + aa, bx + ba)
                candidates.append(
                    ((x_lo + x_hi) / 2, (y_lo + y_hi) / 2, (x_hi - x_lo) / 2, (y_hi - y_lo) / 2)
                )
        cx_, cy_, a_, b_ = max(candidates, key=lambda c: min(c[2], c[3]))
        self.core = (cx_, cy_, min(a_, b_))
        self.half_width = float(max(abs(cy) + b for _, cy, _, b in rects))
        boxes = [o for o in scenario.obstacles if o.kind == "box"]
        circles = [o for o in scenario.obstacles if o.kind == "circle"]
        self.bx = np.array([o.center[0] for o in boxes])
        self.by = np.array([o.center[1] for o in boxes])
        self.bc = np.cos([o.yaw for o in boxes])
        self.bs = np.sin([o.yaw for o in boxes])
        self.ba = np.array([o.size[0] / 2.0 for o in boxes])
        self.bb = np.array([o.size[1] / 2.0 for o in boxes])
        self.cx = np.array([o.center[0] for o in circles])
        self.cy = np.array([o.center[1] for o in circles])
        self.cr = np.array([o.radius for o in circles])
        self.bounds = scenario.bounds
        self.broad = broad_phase
        if broad_phase:
            self._build_broad_phase(rects)

    def _build_broad_phase(self, rects: list[tuple[float, float, float, float]]) -> None:
        # Discs covering the footprint's bounding box, and a signed-distance grid of obstacles and
        # walls. A pose whose discs all clear the grid is free, and one with a disc centre (inside
        # the footprint) within the margin of an obstacle collides, without the exact test.
        x0 = min(cx - a for cx, _, a, _ in rects)
        x1 = max(cx + a for cx, _, a, _ in rects)
        y0 = min(cy - b for _, cy, _, b in rects)
        y1 = max(cy + b for _, cy, _, b in rects)
        nx = max(1, math.ceil((x1 - x0) / _DISC_CELL))
        ny = max(1, math.ceil((y1 - y0) / _DISC_CELL))
        dx, dy = (x1 - x0) / nx, (y1 - y0) / ny
        gx, gy = np.meshgrid(x0 + (np.arange(nx) + 0.5) * dx, y0 + (np.arange(ny) + 0.5) * dy)
        self.disc_z = gx.ravel() + 1j * gy.ravel()
        self.disc_r = 0.5 * math.hypot(dx, dy)
        inside = np.zeros(self.disc_z.shape, dtype=bool)
        for cx, cy, a, b in rects:
            inside |= (np.abs(gx.ravel() - cx) <= a) & (np.abs(gy.ravel() - cy) <= b)
        self.disc_inside = inside
        xmin, ymin, xmax, ymax = self.bounds
        h = max(_SDF_RESOLUTION, math.sqrt((xmax - xmin) * (ymax - ymin) / _MAX_GRID_CELLS))
        self.sdf_inv_h = 1.0 / h
        self.sdf_nx = max(1, math.ceil((xmax - xmin) / h))
        self.sdf_ny = max(1, math.ceil((ymax - ymin) / h))
        mx, my = np.meshgrid(
            xmin + (np.arange(self.sdf_nx) + 0.5) * h, ymin + (np.arange(self.sdf_ny) + 0.5) * h
        )
        pts = np.stack([mx.ravel(), my.ravel()], axis=1)
        sdf = self.clearance_chunked(pts)
        self.sdf = sdf  # flat, row-major (y, x)
        # a nearest-cell lookup is off by at most half a cell diagonal (the SDF is 1-Lipschitz)
        self.sdf_err = h * math.sqrt(0.5)

    def classify(self, poses: FloatArray, margin: float) -> tuple[BoolArray, BoolArray]:
        """Broad phase for reference poses ``(K, 3)``: ``(free, hit)``, each ``(K,)`` bool, True
        where the grid proves the pose free, respectively in collision; neither: undecided."""
        z = (poses[:, 0] + 1j * poses[:, 1])[:, None] + np.exp(1j * poses[:, 2])[:, None] * (
            self.disc_z
        )
        xmin, ymin, _, _ = self.bounds
        j = ((z.real - xmin) * self.sdf_inv_h).astype(np.intp)
        i = ((z.imag - ymin) * self.sdf_inv_h).astype(np.intp)
        np.minimum(np.maximum(j, 0, out=j), self.sdf_nx - 1, out=j)
        np.minimum(np.maximum(i, 0, out=i), self.sdf_ny - 1, out=i)
        d = self.sdf[i * self.sdf_nx + j]
        free = (d >= self.disc_r + margin + self.sdf_err).all(axis=1)
        hit = (d[:, self.disc_inside] < margin - self.sdf_err).any(axis=1)
        return free, hit

    def out_of_bounds(self, poses: FloatArray, margin: float) -> BoolArray:
        """``(K,)`` bool: some footprint corner lies outside the arena shrunk by ``margin``."""
        c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
        px = poses[:, 0:1] + c * self.corners[:, 0] - s * self.corners[:, 1]
        py = poses[:, 1:2] + s * self.corners[:, 0] + c * self.corners[:, 1]
        xmin, ymin, xmax, ymax = self.bounds
        bad = (px < xmin + margin) | (px > xmax - margin) | (py < ymin + margin)
        bad |= py > ymax - margin
        return np.asarray(bad.any(axis=1))

    def hits_obstacle(self, poses: FloatArray, margin: float) -> BoolArray:
        """``(K,)`` bool: the footprint at a reference pose ``(K, 3)`` comes within ``margin`` (m)
        of an obstacle (separating-axis test for boxes, exact distance for circles)."""
        k = poses.shape[0]
        hit = np.zeros(k, dtype=bool)
        c = np.cos(poses[:, 2])[:, None, None]
        s = np.sin(poses[:, 2])[:, None, None]
        # footprint rectangle centres, (K, nr, 1)
        fx = poses[:, 0, None, None] + c * self.rx[None, :, None] - s * self.ry[None, :, None]
        fy = poses[:, 1, None, None] + s * self.rx[None, :, None] + c * self.ry[None, :, None]
        a = self.ra[None, :, None]
        b = self.rb[None, :, None]
        if self.bx.size:
            dx = self.bx - fx
            dy = self.by - fy
            cr = np.abs(self.bc * c + self.bs * s)
            sr = np.abs(self.bs * c - self.bc * s)
            big_a, big_b = self.ba, self.bb
            sep = np.abs(dx * c + dy * s) > a + big_a * cr + big_b * sr + margin
            sep |= np.abs(dy * c - dx * s) > b + big_a * sr + big_b * cr + margin
            sep |= np.abs(dx * self.bc + dy * self.bs) > big_a + a * cr + b * sr + margin
            sep |= np.abs(dy * self.bc - dx * self.bs) > big_b + a * sr + b * cr + margin
            hit |= (~sep).reshape(k, -1).any(axis=1)
        if self.cx.size:
            dx = self.cx - fx
            dy = self.cy - fy
            qx = np.maximum(np.abs(dx * c + dy * s) - a, 0.0)
            qy = np.maximum(np.abs(dy * c - dx * s) - b, 0.0)
            near = qx * qx + qy * qy <= (self.cr + margin) ** 2
            hit |= near.reshape(k, -1).any(axis=1)
        return hit

    def collides(self, poses: FloatArray, margin: float) -> BoolArray:
        """``(K,)`` bool: out of bounds or within ``margin`` of an obstacle."""
        if not self.broad:
            return self.out_of_bounds(poses, margin) | self.hits_obstacle(poses, margin)
        free, hit = self.classify(poses, margin)
        unsure = ~(free | hit)
        if unsure.any():
            rest = poses[unsure]
            hit[unsure] = self.out_of_bounds(rest, margin) | self.hits_obstacle(rest, margin)
        return hit

    def clearance_chunked(self, points: FloatArray) -> FloatArray:
        """:meth:`clearance` in chunks, raising "budget_exhausted" past ``self.deadline``."""
        out = []
        # about a million point-obstacle pairs per chunk keeps the deadline checks frequent
        chunk = max(64, 1_000_000 // max(1, len(self.bx) + len(self.cx)))
        for i in range(0, len(points), chunk):
            if time.perf_counter() > self.deadline:
                raise PlanningError(
                    "budget_exhausted",
                    f"the time limit ran out while mapping {len(self.bx) + len(self.cx)} "
                    f"obstacles over arena {self.bounds}; raise planner.time_limit",
                )
            out.append(self.clearance(points[i : i + chunk]))
        return np.concatenate(out)

    def clearance(self, points: FloatArray) -> FloatArray:
        """Signed distance (m) from points ``(N, 2)`` to the nearest obstacle or arena wall."""
        px, py = points[:, 0:1], points[:, 1:2]
        xmin, ymin, xmax, ymax = self.bounds
        d = np.minimum(np.minimum(px - xmin, xmax - px), np.minimum(py - ymin, ymax - py))[:, 0]
        if self.bx.size:
            dx, dy = px - self.bx, py - self.by
            qx = np.abs(dx * self.bc + dy * self.bs) - self.ba
            qy = np.abs(dy * self.bc - dx * self.bs) - self.bb
            outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
            box_d = outside + np.minimum(np.maximum(qx, qy), 0.0)
            d = np.minimum(d, box_d.min(axis=1))
        if self.cx.size:
            circ_d = np.hypot(px - self.cx, py - self.cy) - self.cr
            d = np.minimum(d, circ_d.min(axis=1))
        return np.asarray(d)


class _GridHeuristic:
    """Cost-to-go (m) to the goal over a grid of the arena, for the centre of the largest disc
    inside the footprint (``_Collider.core``).

    A cell is blocked only when every point in it is closer than the disc's radius plus the
    clearance to an obstacle or wall, so any feasible motion maps to a path of free cells
    (8-connected) and an infinite cost-to-go proves the goal unreachable. The disc centre's path
    is at most ``1 + |core| / radius`` times the reference point's, so the cost-to-go is divided
    by that factor.
    """

    def __init__(
        self,
        collider: _Collider,
        goal: Pose,
        resolution: float,
        clearance: float,
        radius: float,
        narrow_penalty: float,
    ) -> None:
        xmin, ymin, xmax, ymax = collider.bounds
        area = (xmax - xmin) * (ymax - ymin)
        h = max(resolution, math.sqrt(area / _MAX_GRID_CELLS))
        nx = max(1, math.ceil((xmax - xmin) / h))
        ny = max(1, math.ceil((ymax - ymin) / h))
        self.h, self.nx, self.ny, self.x0, self.y0 = h, nx, ny, xmin, ymin
        self.cx, self.cy, core_r = collider.core
        self.scale = 1.0 / (1.0 + math.hypot(self.cx, self.cy) / radius)
        xs = xmin + (np.arange(nx) + 0.5) * h
        ys = ymin + (np.arange(ny) + 0.5) * h
        gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
        half_diag = h * math.sqrt(0.5)
        clear = collider.clearance_chunked(pts)
        free = (clear >= core_r + clearance - half_diag).reshape(ny, nx)
        # Cells where the footprint's lateral half-width does not fit cost more to cross: a
        # forward-moving formation sweeps a band that wide, so such gaps are rarely passable.
        narrow = (clear < collider.half_width + clearance).reshape(ny, nx)
        cost = np.where(narrow, 1.0 + narrow_penalty, 1.0)
        idx = np.arange(nx * ny).reshape(ny, nx)
        rows, cols, weights = [], [], []
        for di, dj, w in (
            (0, 1, h),
            (1, 0, h),
            (1, 1, h * math.sqrt(2)),
            (1, -1, h * math.sqrt(2)),
        ):
            i0, i1 = max(0, -di), ny - max(0, di)
            j0, j1 = max(0, -dj), nx - max(0, dj)
            a = free[i0:i1, j0:j1] & free[i0 + di : i1 + di, j0 + dj : j1 + dj]
            rows.append(idx[i0:i1, j0:j1][a])
            cols.append(idx[i0 + di : i1 + di, j0 + dj : j1 + dj][a])
            c = 0.5 * (cost[i0:i1, j0:j1] + cost[i0 + di : i1 + di, j0 + dj : j1 + dj])
            weights.append(w * c[a])
        graph = coo_matrix(
            (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
            shape=(nx * ny, nx * ny),
        ).tocsr()
        self.dist = np.asarray(dijkstra(graph, directed=False, indices=self._cell(*goal)))
        # the true path may cut across cell corners the grid path goes around
        self.slack = 2.0 * half_diag

    def _cell(self, x: float, y: float, th: float) -> int:
        c, s = math.cos(th), math.sin(th)
        px = x + c * self.cx - s * self.cy
        py = y + s * self.cx + c * self.cy
        i = min(self.ny - 1, max(0, int((py - self.y0) / self.h)))
        j = min(self.nx - 1, max(0, int((px - self.x0) / self.h)))
        return i * self.nx + j

    def __call__(self, x: float, y: float, th: float) -> float:
        """Lower estimate of the reference point's path length (m) from pose ``(x, y, th)``."""
        d = float(self.dist[self._cell(x, y, th)])
        return max(0.0, d - self.slack) * self.scale


@dataclass(frozen=True)
class _Primitives:
    """The three motion primitives (straight, left, right) from a reference pose at the origin:
    their lengths (m) and the poses of the collision samples along each, relative to the start;
    ``samples[k, -1]`` is primitive k's end pose."""

    lengths: tuple[float, float, float]
    samples: FloatArray  # (3, n, 3)


def _primitives(
    step: float, radius: float, collision_step: float, resolution: float, bin_width: float
) -> _Primitives:
    # A child must leave its parent's cell, and an arc must leave its parent's heading bin, or
    # the closed set would prune every turn; lengthen the primitives where the grid is coarse.
    straight = max(step, 1.01 * math.sqrt(2.0) * resolution)
    arc = max(straight, 1.01 * radius * bin_width)
    lengths = (straight, arc, arc)
    n = max(1, math.ceil(arc / collision_step - 1e-9))
    samples = np.empty((3, n, 3))
    for k, (kappa, length) in enumerate(
        zip((0.0, 1.0 / radius, -1.0 / radius), lengths, strict=True)
    ):
        for i in range(n):
            samples[k, i] = advance((0.0, 0.0, 0.0), kappa, length * (i + 1) / n)
    return _Primitives(lengths, samples)


def _compose_batch(poses: FloatArray, rel: FloatArray) -> FloatArray:
    """``compose(poses[b], rel[...])`` for poses ``(B, 3)`` and relative poses ``(..., 3)``:
    ``(B, ..., 3)``; headings not wrapped."""
    extra = (1,) * (rel.ndim - 1)
    x = poses[:, 0].reshape(-1, *extra)
    y = poses[:, 1].reshape(-1, *extra)
    th = poses[:, 2].reshape(-1, *extra)
    c, s = np.cos(th), np.sin(th)
    out = np.empty((poses.shape[0], *rel.shape))
    out[..., 0] = x + c * rel[..., 0] - s * rel[..., 1]
    out[..., 1] = y + s * rel[..., 0] + c * rel[..., 1]
    out[..., 2] = th + rel[..., 2]
    return out


def face_reference(object_pose: Pose, face: int, x_axle: float) -> Pose:
    """The formation's reference pose (world) for the object at ``object_pose`` pushed from
    ``face`` (0 rear, 1 front): the rear formation of the object turned by ``face * pi``, since a
    box is symmetric under that turn (the front formation is the rear one seen from behind)."""
    turned = compose(object_pose, (0.0, 0.0, math.pi * face))
    ref = compose(turned, (x_axle, 0.0, 0.0))
    return (ref[0], ref[1], wrap_angle(ref[2]))


def _object_of(ref: Pose, face: int, x_axle: float) -> Pose:
    """Inverse of :func:`face_reference`: the object's pose for a reference pose and face."""
    o = compose(ref, (-x_axle, 0.0, math.pi * face))
    return (o[0], o[1], wrap_angle(o[2]))


def _flip_offset(x_axle: float) -> Pose:
    """Reference pose after a change of face, relative to the one before: ``(-2 x_axle, 0, pi)``."""
    return (-2.0 * x_axle, 0.0, math.pi)


def footprint_fits(scenario: Scenario, object_pose: Pose, faces: tuple[int, ...] = (0, 1)) -> bool:
    """True when the formation's footprint for at least one of ``faces`` (0 rear, 1 front) at
    ``object_pose`` keeps ``planner.clearance`` from the arena walls and every obstacle, i.e. the
    object can be pushed there at all."""
    x_axle = reference_offset(scenario)
    col = _Collider(scenario, x_axle, broad_phase=False)
    poses = np.array([face_reference(object_pose, f, x_axle) for f in faces])
    return bool(np.any(~col.collides(poses, scenario.planner.clearance)))


def random_goals(
    scenario: Scenario, n: int, seed: int, min_distance: float = 0.3, max_draws: int = 100_000
) -> list[Pose]:
    """``n`` object goals (x m, y m, theta rad; world frame) drawn uniformly over the arena and
    headings (``numpy.random.default_rng(seed)``), kept where :func:`footprint_fits` and at least
    ``min_distance`` m from the object's start. Raises :class:`PlanningError` when ``max_draws``
    draws found fewer."""
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = scenario.bounds
    out: list[Pose] = []
    for _ in range(max_draws):
        if len(out) == n:
            break
        g = (
            float(rng.uniform(xmin, xmax)),
            float(rng.uniform(ymin, ymax)),
            float(rng.uniform(-math.pi, math.pi)),
        )
        if math.dist(g[:2], scenario.object.start[:2]) > min_distance and footprint_fits(
            scenario, g
        ):
            out.append(g)
    if len(out) < n:
        raise PlanningError(
            "goal_in_collision",
            f"{max_draws} random goals found {len(out)} of {n} where the formation fits in "
            f"{scenario.name}'s arena",
        )
    return out


def _to_segments(
    pieces: list[tuple[str, float]],
    start_obj: Pose,
    start_face: int,
    goal_obj: Pose | None,
    x_axle: float,
    radius: float,
    speed: float,
    flip_duration: float,
) -> tuple[tuple[Segment, ...], tuple[FaceChange, ...]]:
    """Reference-point pieces ``(kind, length m)`` in order from the start, "flip" for a change of
    face, to object segments and the face changes between them."""
    merged: list[tuple[str, float]] = []
    for kind, length in pieces:
        if kind != "flip" and length < _MIN_PIECE:
            continue
        if merged and merged[-1][0] == kind and kind != "flip":
            merged[-1] = (kind, merged[-1][1] + length)
        else:
            merged.append((kind, length))
    while merged and merged[-1][0] == "flip":
        merged.pop()  # a change of face at the goal pushes nothing
    rho = math.hypot(x_axle, radius)
    face = start_face
    ref = face_reference(start_obj, face, x_axle)
    obj = (start_obj[0], start_obj[1], wrap_angle(start_obj[2]))
    last = max((i for i, (k, _) in enumerate(merged) if k != "flip"), default=-1)
    segments: list[Segment] = []
    changes: list[FaceChange] = []
    for i, (kind, length) in enumerate(merged):
        if kind == "flip":
            changes.append(
                FaceChange(
                    len(segments) - 1,
                    obj,
                    PUSHED_FACES[face],
                    PUSHED_FACES[1 - face],
                    flip_duration,
                )
            )
            face = 1 - face
            ref = face_reference(obj, face, x_axle)
            continue
        kappa = {"straight": 0.0, "left": 1.0 / radius, "right": -1.0 / radius}[kind]
        ref = advance(ref, kappa, length)
        end = _object_of(ref, face, x_axle)
        if i == last and goal_obj is not None:
            end = (goal_obj[0], goal_obj[1], wrap_angle(goal_obj[2]))
        omega = speed * kappa
        # rear: the object's body twist is the formation's, moved to its centre; front: the same
        # seen from the object turned by pi (the body velocity changes sign, omega does not)
        sign = 1.0 if face == 0 else -1.0
        if kind == "straight":
            seg = Segment(
                kind, obj, end, length, None, (sign * speed, 0.0, 0.0), face=PUSHED_FACES[face]
            )
        else:
            seg = Segment(
                kind,
                obj,
                end,
                length * rho / radius,
                rho,
                (sign * speed, -sign * omega * x_axle, omega),
                face=PUSHED_FACES[face],
            )
        segments.append(seg)
        obj = end
    return tuple(segments), tuple(changes)


def face_change_cost(scenario: Scenario) -> tuple[float, float]:
    """``(cost m, estimated duration s)`` the search charges for one change of face:
    ``planner.face_change_weight`` times the lower bound of
    :func:`carpush_common.planning.repositioning.face_change_time_bound` for the cars spread over the face,
    as metres of pushing at ``car.push_speed`` that take as long."""
    obj = scenario.object
    car = scenario.robots.car
    off = max_lateral_offset(obj.size[1], car.bumper_width, scenario.allocation.corner_margin)
    lateral = spread_positions(obj.size[1], scenario.robots.count, car.bumper_width, off)
    duration = scenario.planner.face_change_weight * face_change_time_bound(obj.size, lateral, car)
    return duration * car.push_speed, duration


def _pieces_cost(pieces: list[tuple[str, float]], p: PlannerParams, flip_cost: float) -> float:
    """Search cost of a piece list: arcs times ``turn_penalty``, ``switch_penalty`` per change of
    kind, ``flip_cost`` per change of face."""
    cost = 0.0
    prev = None
    for kind, length in pieces:
        if kind == "flip":
            cost += flip_cost
            prev = None
            continue
        if length < _MIN_PIECE:
            continue
        cost += length * (1.0 if kind == "straight" else p.turn_penalty)
        if prev is not None and prev != kind:
            cost += p.switch_penalty
        prev = kind
    return cost


Key = tuple[int, int, int, int]  # closed-set cell: x, y, heading bin, pushed face
Pieces = list[tuple[str, float]]


def plan_object_path(
    scenario: Scenario,
    r_min_object: float,
    params: PlannerParams | None = None,
    flip: tuple[float, float] | None = None,
) -> PathPlan:
    """Plan the object's path from ``scenario.object.start`` to ``scenario.object.goal``.

    ``r_min_object``: smallest turning radius (m) of the formation's reference point (paper eq. 2,
    or the composite bound). ``params`` overrides ``scenario.planner``. With
    ``params.face_changes`` the search pushes from either long face: it may start on either, and
    change face in place (a cusp of the object's path, where the cars go round the object) where
    the object's footprint grown by ``face_change_room`` is free, for ``flip = (cost m, duration
    s)`` each (default :func:`face_change_cost`). Segments carry the object's poses (world frame),
    the pushed face and body-frame twists at the reference speed ``car.push_speed``; wrenches and
    contacts are left for allocation. Raises :class:`PlanningError` with reason "out_of_bounds",
    "start_in_collision", "goal_in_collision", "unreachable" or "budget_exhausted"; the search
    stops after ``params.max_expansions`` expansions or ``params.time_limit`` seconds.
    """
    return _ObjectSearch(scenario, r_min_object, params, flip).run()


class _ObjectSearch:
    """One hybrid A* search for :func:`plan_object_path`, in named steps: the ends checked, the
    obstacle-free answer tried, the heuristics built, then batches of nodes popped (goal reached,
    analytic shots, budget) and expanded by the motion primitives and changes of face. Poses are
    the formation's reference point (``x_axle`` behind the object's centre), world frame."""

    def __init__(
        self,
        scenario: Scenario,
        r_min_object: float,
        params: PlannerParams | None,
        flip: tuple[float, float] | None,
    ) -> None:
        self.t0 = time.perf_counter()
        self.scenario = scenario
        self.p = p = params if params is not None else scenario.planner
        if not (math.isfinite(r_min_object) and r_min_object > 0.0):
            raise PlanningError(
                "unreachable", f"r_min_object must be positive and finite, got {r_min_object}"
            )
        self.radius = r_min_object
        self.x_axle = x_axle = reference_offset(scenario)
        self.speed = scenario.robots.car.push_speed
        self.start_obj: Pose = tuple(float(v) for v in scenario.object.start)  # type: ignore[assignment]
        self.goal_obj: Pose = tuple(float(v) for v in scenario.object.goal)  # type: ignore[assignment]
        self.flips_on = p.face_changes
        faces = (0, 1) if self.flips_on else (0,)
        if self.flips_on:
            self.flip_cost, self.flip_duration = (
                face_change_cost(scenario) if flip is None else flip
            )
        else:
            self.flip_cost, self.flip_duration = math.inf, 0.0
        self.flip_rel = _flip_offset(x_axle)
        self.starts = {f: face_reference(self.start_obj, f, x_axle) for f in faces}
        self.goals = {f: face_reference(self.goal_obj, f, x_axle) for f in faces}
        self.col = _Collider(scenario, x_axle, self.t0 + p.time_limit)
        self.room_col: _Collider | None = None
        if self.flips_on:
            sx, sy = scenario.object.size[0], scenario.object.size[1]
            g = p.face_change_room
            room = rectangle(-sx / 2 - g, sx / 2 + g, -sy / 2 - g, sy / 2 + g)
            self.room_col = _Collider(scenario, x_axle, footprint=(room,), broad_phase=False)
        # Largest distance a footprint point moves between two samples is spacing * (1 + reach/R);
        # every point of the sweep is within half of that of a sampled footprint.
        self.spacing = p.collision_step
        self.margin = self.margin_at(self.spacing)
        self.unit = np.linspace(0.0, 1.0, 2 * _FINE + 1)
        self.incumbent: tuple[float, Pieces, int] | None = None
        self.expansions = 0
        # the open and closed sets: one entry per node in the lists
        self.xs: list[float] = []
        self.ys: list[float] = []
        self.ths: list[float] = []
        self.gs: list[float] = []
        self.parents: list[int] = []
        self.kinds: list[int] = []
        self.node_faces: list[int] = []
        self.best_g: dict[Key, float] = {}
        self.closed: set[Key] = set()
        self.heap: list[tuple[float, int]] = []
        self.blocked_shots: set[tuple[int, int, int, int, int]] = set()
        self.since_shot = 0

    def run(self) -> PathPlan:
        start_faces = self.check_end("start", self.starts)
        goal_faces = self.check_end("goal", self.goals)
        direct = self.direct_answer(start_faces, goal_faces)
        if direct is not None:
            return direct
        self.build_heuristics(start_faces, goal_faces)
        for f in start_faces:
            sx, sy, sth = self.starts[f]
            h0 = self.heuristic(sx, sy, sth, f)
            if math.isfinite(h0):
                self.push(self.cell(sx, sy, sth, f), sx, sy, sth, f, 0.0, h0, -1, -1)
        while self.heap:
            batch, found = self.pop_batch()
            if found is not None:
                return found
            if not batch:
                break
            self.expand(batch)
        if self.incumbent is not None:
            return self.from_incumbent()
        raise PlanningError(
            "unreachable",
            f"the search ran out of poses after {self.expansions} expansions without reaching "
            "the goal: at the planner's resolution it is enclosed by obstacles or walls for a "
            "formation of this size and turning radius (a finer planner.xy_resolution or "
            "heading_bins may help)",
        )

    # ---- the ends and the obstacle-free answer

    def check_end(self, name: str, poses: dict[int, Pose]) -> tuple[int, ...]:
        """Faces whose formation fits at the start (goal); the first face's error when none."""
        p, col = self.p, self.col
        ok = []
        first: PlanningError | None = None
        for f, pose in poses.items():
            arr = np.array([pose])
            if col.out_of_bounds(arr, p.clearance)[0]:
                err = PlanningError(
                    "out_of_bounds",
                    f"the formation's footprint at the {name} pose {pose} leaves arena.bounds "
                    f"{self.scenario.bounds} shrunk by clearance {p.clearance} m; move the "
                    f"{name} or enlarge the arena",
                )
            elif col.hits_obstacle(arr, 0.0)[0]:
                err = PlanningError(
                    f"{name}_in_collision",
                    f"the formation's footprint at the object {name} pose overlaps an obstacle; "
                    f"move the {name}",
                )
            elif col.hits_obstacle(arr, p.clearance)[0]:
                err = PlanningError(
                    f"{name}_in_collision",
                    f"the formation's footprint at the object {name} pose comes within clearance "
                    f"{p.clearance} m of an obstacle; move the {name} or reduce planner.clearance",
                )
            else:
                ok.append(f)
                continue
            first = first or err
        if not ok and first is not None:
            raise first
        return tuple(ok)

    def direct_answer(
        self, start_faces: tuple[int, ...], goal_faces: tuple[int, ...]
    ) -> PathPlan | None:
        """The obstacle-free answer (each face pushing the whole way), when collision-free, is
        the best path without a change of face; with changes of face it is the incumbent a
        search must beat, and the answer outright when it costs no more than one change of face.
        """
        direct = sorted(
            (
                (_pieces_cost(_dubins_pieces(path), self.p, self.flip_cost), f, path)
                for f in start_faces
                if f in goal_faces
                for path in dubins_all(self.starts[f], self.goals[f], self.radius, limit=1)
            ),
            key=lambda c: c[0],
        )
        if direct and self.shot_free(direct[0][2]):
            cost0, f0, path0 = direct[0]
            if not self.flips_on or cost0 <= self.flip_cost:
                return self.finish(_dubins_pieces(path0), f0, True, True)
            self.incumbent = (cost0, _dubins_pieces(path0), f0)
        return None

    # ---- collision checks of whole paths

    def margin_at(self, step: float) -> float:
        """The clearance a sample must keep when samples are ``step`` m apart."""
        return self.p.clearance + 0.5 * step * (1.0 + self.col.reach / self.radius)

    def sweep_free(
        self, path: DubinsPath, s: FloatArray, bad: NDArray[np.intp], step: float
    ) -> bool:
        """Shots may end by a wall (a goal's footprint need only keep the clearance): the sweep
        about the flagged samples ``bad`` of ``s`` (spacing ``step``) is checked again _FINE
        times finer, twice (margins shrink towards the clearance); a flagged sample that itself
        breaks the clearance ends it at once."""
        col, clearance, unit = self.col, self.p.clearance, self.unit
        for _ in range(_REFINE_LEVELS):
            if col.collides(path.sample_many(s[bad]), clearance).any():
                return False
            step /= _FINE
            lo = s[np.maximum(bad - 1, 0)]
            hi = s[np.minimum(bad + 1, len(s) - 1)]
            s = np.unique((lo[:, None] + (hi - lo)[:, None] * unit[None, :]).ravel())
            bad = np.nonzero(col.collides(path.sample_many(s), self.margin_at(step)))[0]
            if bad.size == 0:
                return True
        return False

    def shot_free(self, path: DubinsPath) -> bool:
        col = self.col
        # cheap screen: coarse samples that the broad phase alone proves in collision
        coarse = path.sample_many(np.arange(0.0, path.length, _SHOT_SCREEN_STEP))
        if col.classify(coarse, self.p.clearance)[1].any():
            return False
        n = max(1, math.ceil(path.length / self.spacing))
        s = np.linspace(0.0, path.length, n + 1)
        # most blocked shots are blocked early: test a short prefix before the rest
        lo = 0
        for hi in (16, 64, n + 1):
            if hi > lo:
                bad = np.nonzero(col.collides(path.sample_many(s[lo:hi]), self.margin))[0] + lo
                if bad.size and not self.sweep_free(path, s, bad, self.spacing):
                    return False
            lo = max(lo, hi)
        return True

    # ---- answers

    def finish(self, pieces: Pieces, start_face: int, analytic: bool, exact_goal: bool) -> PathPlan:
        segs, changes = _to_segments(
            pieces,
            self.start_obj,
            start_face,
            self.goal_obj if exact_goal else None,
            self.x_axle,
            self.radius,
            self.speed,
            self.flip_duration,
        )
        return PathPlan(
            segs, self.expansions, time.perf_counter() - self.t0, analytic, self.radius, changes
        )

    def from_incumbent(self) -> PathPlan:
        assert self.incumbent is not None
        return self.finish(self.incumbent[1], self.incumbent[2], True, True)

    def best_of(self, cost: float, pieces: Pieces, face0: int) -> PathPlan:
        if self.incumbent is not None and self.incumbent[0] < cost:
            return self.from_incumbent()
        return self.finish(pieces, face0, True, True)

    def chain(self, node: int) -> tuple[Pieces, int]:
        """The pieces from the start to ``node`` and the face the path starts on."""
        lengths = self.prims.lengths
        out: Pieces = []
        while self.parents[node] >= 0:
            k = self.kinds[node]
            out.append(("flip", 0.0) if k == _FLIP else (_KINDS[k], lengths[k]))
            node = self.parents[node]
        out.reverse()
        return out, self.node_faces[node]

    # ---- the heuristic and the open set

    def build_heuristics(self, start_faces: tuple[int, ...], goal_faces: tuple[int, ...]) -> None:
        p, radius = self.p, self.radius
        self.grids = {
            f: _GridHeuristic(
                self.col, self.goals[f], p.xy_resolution, p.clearance, radius, p.narrow_penalty
            )
            for f in goal_faces
        }
        starts, flip_rel = self.starts, self.flip_rel
        if all(
            not math.isfinite(
                self.grids[g](*(compose(starts[f], flip_rel) if g != f else starts[f]))
            )
            for f in start_faces
            for g in goal_faces
        ):
            raise PlanningError(
                "unreachable",
                "obstacles and arena walls separate the start from the goal: no gap is wide "
                "enough for even the formation's reference point",
            )
        self.res, self.bins = p.xy_resolution, p.heading_bins
        self.bin_width = 2.0 * math.pi / self.bins
        self.prims = _primitives(p.step, radius, self.spacing, self.res, self.bin_width)
        lengths = self.prims.lengths
        self.costs = (lengths[0], lengths[1] * p.turn_penalty, lengths[2] * p.turn_penalty)

    def cell(self, x: float, y: float, th: float, f: int) -> Key:
        res, bin_width = self.res, self.bin_width
        return (
            math.floor(x / res),
            math.floor(y / res),
            math.floor((wrap_angle(th) + math.pi) / bin_width) % self.bins,
            f,
        )

    def face_h(self, x: float, y: float, th: float, f: int) -> float:
        grid = self.grids.get(f)
        if grid is None:
            return math.inf
        return max(dubins_distance((x, y, th), self.goals[f], self.radius), grid(x, y, th))

    def heuristic(self, x: float, y: float, th: float, f: int) -> float:
        h = self.face_h(x, y, th, f)
        if self.flips_on:
            fx, fy, fth = compose((x, y, th), self.flip_rel)
            h = min(h, self.flip_cost + self.face_h(fx, fy, fth, 1 - f))
        return h

    def push(
        self,
        key: Key,
        x: float,
        y: float,
        th: float,
        face: int,
        g: float,
        h: float,
        parent: int,
        kind: int,
    ) -> None:
        """Open a node in cell ``key`` reached at cost ``g`` (heuristic ``h``) from ``parent``
        by primitive ``kind`` (-1: a start)."""
        self.best_g[key] = g
        self.xs.append(x)
        self.ys.append(y)
        self.ths.append(th)
        self.gs.append(g)
        self.parents.append(parent)
        self.kinds.append(kind)
        self.node_faces.append(face)
        heapq.heappush(self.heap, (g + self.p.heuristic_weight * h, len(self.xs) - 1))

    # ---- one batch: pop, then expand

    def pop_batch(self) -> tuple[list[int], PathPlan | None]:
        """Pop the best few nodes (their primitives are then checked in one vectorised call: the
        order within a batch barely matters to hybrid A*, the numpy call overhead does); an
        answer instead when one turns up: the goal reached, a free analytic shot, the incumbent
        proved good enough or left when the budget runs out."""
        p, heap = self.p, self.heap
        batch: list[int] = []
        while heap and len(batch) < p.expansion_batch:
            key_f, node = heapq.heappop(heap)
            x, y, th, g, fc = (
                self.xs[node],
                self.ys[node],
                self.ths[node],
                self.gs[node],
                self.node_faces[node],
            )
            key = self.cell(x, y, th, fc)
            if key in self.closed or g > self.best_g.get(key, math.inf) + 1e-12:
                continue
            if self.incumbent is not None and key_f >= self.incumbent[0]:
                # every open node's f is at least this: the incumbent is within the weight
                return batch, self.from_incumbent()
            self.closed.add(key)
            if self.expansions >= p.max_expansions or time.perf_counter() - self.t0 > p.time_limit:
                if self.incumbent is not None:
                    return batch, self.from_incumbent()
                raise PlanningError(
                    "budget_exhausted",
                    f"no path after {self.expansions} expansions in "
                    f"{time.perf_counter() - self.t0:.2f} s (max_expansions {p.max_expansions}, "
                    f"time_limit {p.time_limit} s); raise them, raise planner.heuristic_weight "
                    "or coarsen planner.xy_resolution",
                )
            self.expansions += 1
            self.since_shot += 1
            found = self.near_goal(node, x, y, th, g, fc)
            if found is not None:
                return batch, found
            batch.append(node)
        return batch, None

    def near_goal(
        self, node: int, x: float, y: float, th: float, g: float, fc: int
    ) -> PathPlan | None:
        """The answer through ``node``: it reached the goal within the tolerances, or an
        analytic shot from it to the goal is free; shots get more frequent near the goal."""
        goal = self.goals.get(fc)
        if goal is None:
            return None
        p, radius = self.p, self.radius
        dist_goal = math.hypot(goal[0] - x, goal[1] - y)
        # the tolerances apply to the object's centre, x_axle behind which the search runs
        obj_err = math.hypot(
            self.goal_obj[0] - (x - self.x_axle * math.cos(th)),
            self.goal_obj[1] - (y - self.x_axle * math.sin(th)),
        )
        if (
            obj_err <= p.goal_tolerance_xy
            and abs(wrap_angle(goal[2] - th)) <= p.goal_tolerance_heading
        ):
            pieces, face0 = self.chain(node)
            if self.incumbent is not None and self.incumbent[0] < g:
                return self.from_incumbent()
            return self.finish(pieces, face0, False, False)
        every = max(1, round(p.analytic_every * min(1.0, dist_goal / radius)))
        # A blocked shot from one pose is usually blocked from its neighbours too: shoot once per
        # coarse cell (finer near the goal, where the shot changes faster).
        near = dist_goal < 0.5 * radius
        scale = 0.5 if near else 1.0
        coarse = (
            math.floor(x / (_SHOT_CELL * scale)),
            math.floor(y / (_SHOT_CELL * scale)),
            math.floor((th + math.pi) / (_SHOT_BIN * scale)),
            int(near),
            fc,
        )
        if self.since_shot < every or coarse in self.blocked_shots:
            return None
        self.since_shot = 0
        for path in dubins_all((x, y, th), goal, radius, limit=2 if near else 1):
            if self.shot_free(path):
                pieces, face0 = self.chain(node)
                shot = _dubins_pieces(path)
                total = g + _pieces_cost(shot, p, self.flip_cost)
                return self.best_of(total, pieces + shot, face0)
        self.blocked_shots.add(coarse)
        return None

    def expand(self, batch: list[int]) -> None:
        """Open the children of ``batch``: the three primitives that keep the margin, and a
        change of face where the grown footprint is free (not twice in a row, not at a start)."""
        p, xs, ys, ths, gs, kinds, faces = (
            self.p,
            self.xs,
            self.ys,
            self.ths,
            self.gs,
            self.kinds,
            self.node_faces,
        )
        parents_arr = np.array([(xs[n], ys[n], ths[n]) for n in batch])
        children = _compose_batch(parents_arr, self.prims.samples)  # (b, 3, n, 3)
        bad = (
            self.col.collides(children.reshape(-1, 3), self.margin)
            .reshape(len(batch), 3, -1)
            .any(axis=2)
        )
        ends = children[:, :, -1, :].tolist()
        bad_list: list[list[bool]] = np.asarray(bad).tolist()
        flip_ok: list[bool] = [False] * len(batch)
        flip_to: list[list[float]] = []
        if self.room_col is not None:
            flipped = _compose_batch(parents_arr, np.array([self.flip_rel]))[:, 0, :]
            blocked = self.room_col.collides(parents_arr, p.clearance) | self.col.collides(
                flipped, self.margin
            )
            can = [kinds[n] not in (_FLIP, -1) for n in batch]
            flip_ok = [
                bool(c and not b) for c, b in zip(can, np.asarray(blocked).tolist(), strict=True)
            ]
            flip_to = flipped.tolist()
        closed, best_g, costs = self.closed, self.best_g, self.costs
        cell, heuristic, push = self.cell, self.heuristic, self.push  # the hot loop's lookups
        switch_penalty, flip_cost = p.switch_penalty, self.flip_cost
        for bi, node in enumerate(batch):
            g = gs[node]
            parent_kind = kinds[node]
            fc = faces[node]
            options: list[tuple[int, float, float, float, int, float]] = []
            for k in range(3):
                if bad_list[bi][k]:
                    continue
                cx, cy, cth = ends[bi][k]
                step_cost = costs[k]
                if parent_kind not in (-1, k, _FLIP):
                    step_cost += switch_penalty
                options.append((k, cx, cy, cth, fc, step_cost))
            if flip_ok[bi]:
                cx, cy, cth = flip_to[bi]
                options.append((_FLIP, cx, cy, cth, 1 - fc, flip_cost))
            for k, cx, cy, cth, cf, step_cost in options:
                cth = wrap_angle(cth)
                ckey = cell(cx, cy, cth, cf)
                if ckey in closed:
                    continue
                cg = g + step_cost
                if cg >= best_g.get(ckey, math.inf):
                    continue
                h = heuristic(cx, cy, cth, cf)
                if math.isfinite(h):
                    push(ckey, cx, cy, cth, cf, cg, h, node, k)


def _dubins_pieces(path: DubinsPath) -> Pieces:
    return [(pc.kind, pc.length) for pc in path.pieces(keep_empty=True)]
