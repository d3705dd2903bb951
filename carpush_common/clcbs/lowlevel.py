"""The low level of CL-CBS: spatiotemporal hybrid A* over (x, y, heading, step) for one car.

Motion primitives take one step each: forward left / straight / right at the minimum turning
radius, the same backwards (when allowed), and wait. Near the goal, the analytic Reeds-Shepp path
(Dubins when reversing is not allowed) is cut into steps no longer than a primitive and checked
step by step, against the static map, the moving obstacles and the constraints; the car may only
arrive once nothing will touch it while it is parked at its goal.

What is shared and cached: :class:`StaticMap` holds, once per map, the blocked cells and the graph
of the 2D heuristic (a Dijkstra table per goal, computed once and shared by every search towards
that goal) and the static collision result of every primitive from every pose it has checked.
:class:`LowLevelPlanner` (one per car, reused by every high-level node) caches per pose the
statically free successors and their heuristic values, and the analytic shots. Dynamic checks
(other cars' motions) are vectorised over the primitives of one expansion and over the samples of
each motion, with the exact swept test only where the sampled bound cannot decide.

Every search is bounded by an expansion count and a deadline, and reports which one stopped it.
The closed set is keyed by exact integer tuples ``(ix, iy, iheading, step, phase, track)``: two
different states never share a key; the step is capped after the last moment anything changes in
time, which makes the search finite: an open list that runs empty means that no path exists at
the search's resolution (not a proof: the closed set keeps one pose per cell). ``track`` is the
set of :class:`ForbidConstraint` sequences the path is still following exactly.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import ompl.base as ob
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from carpush_common.clcbs.collision import (
    Footprint,
    MotionTuple,
    Obstacles,
    box_box_clearance,
    box_disc_clearance,
    motion_free,
    rect_disc_gap,
    rect_rect_gap,
)
from carpush_common.clcbs.config import ClcbsCarConfig, ClcbsSearchParams, step_cost
from carpush_common.clcbs.model import (
    ArrivalConstraint,
    AvoidConstraint,
    Constraint,
    ForbidConstraint,
    TimedPath,
)
from carpush_common.clcbs.reeds_shepp import reeds_shepp_shortest
from carpush_common.errors import ScenarioError
from carpush_common.geometry import FloatArray, Pose, wrap_angle
from carpush_common.kinematics import advance, advance_many, advance_samples
from carpush_common.planning.dubins import dubins_shortest

_NO_DISCS = np.zeros((0, 3))
_NO_BOXES = np.zeros((0, 5))
_EMPTY_IDX = np.zeros(0, dtype=int)
_SAMPLES = 16  # samples per primitive for the vectorised first pass of the swept check
_TAUS = np.linspace(0.0, 1.0, _SAMPLES + 1)
CONTACT_TOLERANCE = 0.005  # m a bumper may press into a touchable box at the ends of a path
MAX_GRID_CELLS = 20_000_000  # heuristic grid cells (160 MB of float64): bounds the memory
_TWO_PI = 2.0 * math.pi
SAME_POSE = 1e-9  # m and rad: two poses this close are the same (forbidden sequences)


def split_motion(kappa: float, length: float, step: float) -> list[tuple[float, float]]:
    """A piece of signed ``length`` cut into equal steps no longer than ``step``."""
    n = max(1, math.ceil(abs(length) / step - 1e-9))
    return [(kappa, length / n)] * n


def closed_set_key(
    pose: Sequence[float],
    t: int,
    phase: int,
    res: float,
    hbins: int,
    t_cap: int,
    track: int = 0,
) -> tuple[int, int, int, int, int, int]:
    """The closed-set cell of a search state: integer x and y cells of ``res`` m, heading bin
    (``hbins`` per turn), step capped at ``t_cap`` (nothing changes after it), phase (1 once
    the car has left its start contact) and ``track`` (the forbidden sequences it still
    follows). A tuple of integers: distinct cells never share a key, unlike a packed integer
    whose fields can overflow into each other."""
    return (
        math.floor(pose[0] / res),
        math.floor(pose[1] / res),
        math.floor((pose[2] % _TWO_PI) * (hbins / _TWO_PI)) % hbins,
        t if t < t_cap else t_cap,
        phase,
        track,
    )


def same_pose(a: Sequence[float], b: Sequence[float]) -> bool:
    """True when two poses agree within :data:`SAME_POSE` (heading compared on the circle)."""
    return (
        abs(a[0] - b[0]) <= SAME_POSE
        and abs(a[1] - b[1]) <= SAME_POSE
        and abs(wrap_angle(a[2] - b[2])) <= SAME_POSE
    )


def sample_motions(
    starts: FloatArray, kappas: FloatArray, lengths: FloatArray, taus: FloatArray = _TAUS
) -> FloatArray:
    """Poses ``(n, len(taus), 3)`` of ``n`` motions at the fractions ``taus`` of the step
    (:func:`carpush_common.kinematics.advance_samples`; headings not wrapped)."""
    return advance_samples(starts, kappas, lengths, taus)


def _certify(cl: FloatArray, v: FloatArray) -> tuple[np.ndarray, np.ndarray]:
    """From clearances ``(n, S, M)`` at ``S`` evenly spaced fractions and Lipschitz constants
    ``v`` ``(n, M)`` (or ``(n, 1)``): per motion, (clear at every sample, certified clear between
    the samples as well)."""
    ok = np.all(cl > 0.0, axis=(1, 2))
    dtau = 1.0 / (cl.shape[1] - 1)
    sure = np.all(cl[:, :-1] + cl[:, 1:] > (v * dtau)[:, None, :], axis=(1, 2))
    return ok, sure


class StaticMap:
    """Static obstacles, bounds and the heuristic tables of one instance, for one footprint.

    ``touchable`` boxes may be touched (within :data:`CONTACT_TOLERANCE`) by contact motions:
    the forced first and last moves of a car that starts or ends with its bumper on an object.
    ``extra_boxes`` ``(k, 5)``: more rectangles to keep clear of (e.g. later batches' starts and
    goals) that the heuristic tables of ``base`` ignore (they stay admissible), so a map that
    only adds such boxes shares ``base``'s tables.
    """

    def __init__(
        self,
        car: ClcbsCarConfig,
        params: ClcbsSearchParams,
        bounds: tuple[float, float, float, float],
        discs: np.ndarray,
        boxes: np.ndarray,
        touchable: np.ndarray | None = None,
        *,
        base: StaticMap | None = None,
        extra_boxes: np.ndarray | None = None,
    ) -> None:
        self.car = car
        self.params = params
        self.fp = Footprint(car.length_front, car.length_back, car.width)
        self.bounds = bounds
        xmin, ymin, xmax, ymax = bounds
        if not (all(math.isfinite(v) for v in bounds) and xmin < xmax and ymin < ymax):
            raise ScenarioError("bounds", f"need finite xmin < xmax and ymin < ymax, got {bounds}")
        nx, ny = self.grid_shape()
        self._shape = (nx, ny)
        self._inv_res = 1.0 / params.grid_resolution
        if nx * ny > MAX_GRID_CELLS:
            raise ScenarioError(
                "grid_resolution",
                f"the map {bounds} at {params.grid_resolution} m needs {nx} x {ny} heuristic "
                f"grid cells, more than {MAX_GRID_CELLS}: use a coarser grid or a smaller map",
            )
        self.margin = car.safety_margin
        self.discs = np.asarray(discs, dtype=float).reshape(-1, 3)
        touch = (
            np.zeros(np.asarray(boxes).reshape(-1, 5).shape[0], dtype=bool)
            if touchable is None
            else np.asarray(touchable, dtype=bool)
        )
        extra = np.zeros((0, 5)) if extra_boxes is None else np.asarray(extra_boxes, dtype=float)
        own = np.asarray(boxes, dtype=float).reshape(-1, 5)
        self._n_map_boxes = own.shape[0]  # the boxes that the heuristic tables account for
        self.boxes = np.concatenate([own, extra])
        touch = np.concatenate([touch, np.zeros(extra.shape[0], dtype=bool)])
        self.obstacles = Obstacles(self.discs, self.boxes, None, (), bounds, car.bounds_mode)
        contact_margin = np.where(touch, -CONTACT_TOLERANCE, self.margin)
        self.contact_obstacles = Obstacles(
            self.discs, self.boxes, contact_margin, (), bounds, car.bounds_mode
        )
        k = 1.0 / car.turning_radius
        s = car.step
        prims = [(k, s), (0.0, s), (-k, s)]
        if car.allow_reverse:
            prims += [(k, -s), (0.0, -s), (-k, -s)]
        self.primitives: list[tuple[float, float]] = prims
        self.moves: list[tuple[float, float]] = [*prims, (0.0, 0.0)]  # the primitives and wait
        self.deltas = [advance((0.0, 0.0, 0.0), kk, ll) for kk, ll in prims]
        self.move_kappa = np.array([m[0] for m in self.moves])
        self.move_length = np.array([m[1] for m in self.moves])
        self.move_v = np.array([abs(ll) * self.fp.speed_factor(kk) for kk, ll in self.moves])
        self._v = self.move_v[:-1]
        # every move sampled at _TAUS from the origin: rear axle, footprint centre, heading
        loc = advance_many(
            np.zeros(3),
            self.move_kappa[:, None],
            self.move_length[:, None] * _TAUS[None, :],
            wrap=False,
        )
        self._lx, self._ly = loc[..., 0], loc[..., 1]
        self._lc, self._ls = np.cos(loc[..., 2]), np.sin(loc[..., 2])
        self._lcx = self._lx + self.fp.offset * self._lc
        self._lcy = self._ly + self.fp.offset * self._ls
        self._hx, self._hy = self.fp.half_length, self.fp.half_width
        self._reach = s + self.fp.reach + self.margin
        self._disc_reach = float(self.discs[:, 2].max(initial=0.0))
        self._box_rad = np.hypot(self.boxes[:, 3], self.boxes[:, 4])
        # buckets of the obstacles within reach of any primitive from a pose in the bucket
        self._inv_bucket = 1.0 / max(self._reach, 0.5)
        self._disc_buckets = self._buckets(self.discs[:, :2], self.discs[:, 2])
        self._box_buckets = self._buckets(self.boxes[:, :2], self._box_rad)
        self._cache: dict[Pose, np.ndarray] = {}
        self.tol = params.collision_tolerance
        self.spacing = car.step / 8.0  # first-pass sample spacing of the swept checks (m)
        self._blocked: np.ndarray | None
        self._graph: object | None
        self._grids: dict[tuple[int, int], np.ndarray]
        self._grid_rows: dict[tuple[int, int], list[list[float]]]
        if base is not None:
            if base.bounds != bounds or base.params.grid_resolution != params.grid_resolution:
                raise ValueError("a map shares heuristic tables only with one of the same grid")
            base.blocked_cells()
            base._grid_graph()
            self._blocked = base._blocked
            self._graph = base._graph
            self._grids = base._grids
            self._grid_rows = base._grid_rows
        else:
            self._blocked = None
            self._graph = None
            self._grids = {}
            self._grid_rows = {}

    def _buckets(self, centres: np.ndarray, radii: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
        """Per bucket of side ``1 / _inv_bucket``, the indices of the shapes (centres, radii)
        that a primitive from a pose in that bucket can reach."""
        size = 1.0 / self._inv_bucket
        lists: dict[tuple[int, int], list[int]] = {}
        for k, ((x, y), r) in enumerate(zip(centres.tolist(), radii.tolist(), strict=True)):
            grow = self._reach + r
            i0 = math.floor((x - grow - self.bounds[0]) / size)
            i1 = math.floor((x + grow - self.bounds[0]) / size)
            j0 = math.floor((y - grow - self.bounds[1]) / size)
            j1 = math.floor((y + grow - self.bounds[1]) / size)
            for i in range(i0, i1 + 1):
                for j in range(j0, j1 + 1):
                    lists.setdefault((i, j), []).append(k)
        return {key: np.array(v, dtype=int) for key, v in lists.items()}

    def _bounds_far(self, pose: Sequence[float]) -> bool:
        """True when no primitive from ``pose`` can reach the map's bounds."""
        xmin, ymin, xmax, ymax = self.bounds
        d = self.car.step if self.car.bounds_mode == "pose" else self.car.step + self.fp.reach
        x, y = pose[0], pose[1]
        return x - xmin > d and xmax - x > d and y - ymin > d and ymax - y > d

    # -- static collision checks --------------------------------------------------------------

    def pose_free(self, pose: Sequence[float], contact: bool = False) -> bool:
        """True when the footprint at ``pose`` is clear of the static map."""
        obs = self.contact_obstacles if contact else self.obstacles
        still: MotionTuple = ((float(pose[0]), float(pose[1]), float(pose[2])), 0.0, 0.0)
        return motion_free(self.fp, still, obs, self.margin, self.tol, self.spacing)

    def motion_free(self, motion: MotionTuple, contact: bool = False) -> bool:
        obs = self.contact_obstacles if contact else self.obstacles
        return motion_free(self.fp, motion, obs, self.margin, self.tol, self.spacing)

    def own_samples(
        self, pose: Sequence[float], idx: slice | np.ndarray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Footprint centres and heading cosines and sines ``(n, S)`` of the moves ``idx`` of
        :attr:`moves` from ``pose``, at the fractions ``_TAUS`` (a rigid transform of the
        moves sampled once at the origin)."""
        c, s = math.cos(pose[2]), math.sin(pose[2])
        lcx, lcy, lc, ls = self._lcx[idx], self._lcy[idx], self._lc[idx], self._ls[idx]
        return (
            pose[0] + c * lcx - s * lcy,
            pose[1] + s * lcx + c * lcy,
            c * lc - s * ls,
            s * lc + c * ls,
        )

    def _gaps(
        self,
        cx: FloatArray,
        cy: FloatArray,
        ca: FloatArray,
        sa: FloatArray,
        axle: tuple[FloatArray, FloatArray] | None,
        x0: float,
        y0: float,
        reach: float,
        near_discs: np.ndarray | None = None,
        near_boxes: np.ndarray | None = None,
    ) -> FloatArray:
        """Clearances ``(n, S, M)`` (margin subtracted) of footprints (centres, cosines and
        sines ``(n, S)``; ``axle``: their rear-axle points, for the "pose" bounds) to the bounds
        and to the obstacles within ``reach`` of ``(x0, y0)`` (among ``near_discs`` and
        ``near_boxes`` when given: indices of candidates)."""
        xmin, ymin, xmax, ymax = self.bounds
        hx, hy = self._hx, self._hy
        if axle is not None:
            rx, ry = axle
            bound = np.minimum(np.minimum(rx - xmin, xmax - rx), np.minimum(ry - ymin, ymax - ry))
        else:
            ex = hx * np.abs(ca) + hy * np.abs(sa)
            ey = hx * np.abs(sa) + hy * np.abs(ca)
            bound = np.minimum(
                np.minimum(cx - ex - xmin, xmax - cx - ex),
                np.minimum(cy - ey - ymin, ymax - cy - ey),
            )
        parts = [bound[..., None]]
        d = self.discs if near_discs is None else self.discs[near_discs]
        if d.shape[0]:
            near = (d[:, 0] - x0) ** 2 + (d[:, 1] - y0) ** 2 <= (reach + d[:, 2]) ** 2
            if near.any():
                dn = d[near]
                parts.append(
                    rect_disc_gap(
                        cx[..., None],
                        cy[..., None],
                        ca[..., None],
                        sa[..., None],
                        hx,
                        hy,
                        dn[:, 0],
                        dn[:, 1],
                        dn[:, 2],
                    )
                    - self.margin
                )
        b = self.boxes if near_boxes is None else self.boxes[near_boxes]
        if b.shape[0]:
            rad = self._box_rad if near_boxes is None else self._box_rad[near_boxes]
            near = (b[:, 0] - x0) ** 2 + (b[:, 1] - y0) ** 2 <= (reach + rad) ** 2
            if near.any():
                own = np.stack(
                    [cx, cy, np.arctan2(sa, ca), np.full_like(cx, hx), np.full_like(cx, hy)],
                    axis=-1,
                )
                parts.append(box_box_clearance(own[..., None, :], b[near]) - self.margin)
        return np.concatenate(parts, axis=2) if len(parts) > 1 else parts[0]

    def primitives_free(self, pose: Pose) -> np.ndarray:
        """Per primitive: is its swept motion from ``pose`` clear of the static map (cached)."""
        hit = self._cache.get(pose)
        if hit is not None:
            return hit
        n = len(self.primitives)
        bkey = (
            math.floor((pose[0] - self.bounds[0]) * self._inv_bucket),
            math.floor((pose[1] - self.bounds[1]) * self._inv_bucket),
        )
        near_d = self._disc_buckets.get(bkey)
        near_b = self._box_buckets.get(bkey)
        if near_d is None and near_b is None and self._bounds_far(pose):
            out = np.ones(n, dtype=bool)  # nothing within reach of any primitive from here
            self._cache[pose] = out
            return out
        sl = slice(0, n)
        cx, cy, ca, sa = self.own_samples(pose, sl)
        axle = None
        if self.car.bounds_mode == "pose":
            c, s = math.cos(pose[2]), math.sin(pose[2])
            lx, ly = self._lx[sl], self._ly[sl]
            axle = (pose[0] + c * lx - s * ly, pose[1] + s * lx + c * ly)
        cl = self._gaps(
            cx,
            cy,
            ca,
            sa,
            axle,
            pose[0],
            pose[1],
            self._reach,
            _EMPTY_IDX if near_d is None else near_d,
            _EMPTY_IDX if near_b is None else near_b,
        )
        v = np.broadcast_to(self._v[:, None], (n, cl.shape[2])).copy()
        if axle is not None:
            v[:, 0] = np.abs(self.move_length[:n])  # the rear-axle point moves at arc speed
        ok, sure = _certify(cl, v)
        out = ok.copy()
        for i in np.nonzero(ok & ~sure)[0]:
            kk, ll = self.primitives[i]
            out[i] = self.motion_free((pose, kk, ll))
        self._cache[pose] = out
        return out

    def motions_free(self, motions: Sequence[MotionTuple]) -> bool:
        """True when every motion (start, curvature, length) is clear of the static map: one
        vectorised pass over all of them, the exact test where it cannot decide."""
        if not motions:
            return True
        starts = np.array([m[0] for m in motions], dtype=float)
        kap = np.array([m[1] for m in motions], dtype=float)
        lens = np.array([m[2] for m in motions], dtype=float)
        world = sample_motions(starts, kap, lens)
        x0, y0 = float(starts[:, 0].mean()), float(starts[:, 1].mean())
        spread = float(np.max(np.hypot(starts[:, 0] - x0, starts[:, 1] - y0)))
        reach = spread + float(np.max(np.abs(lens))) + self.fp.reach + self.margin
        th = world[..., 2]
        ca, sa = np.cos(th), np.sin(th)
        off = self.fp.offset
        axle = (world[..., 0], world[..., 1]) if self.car.bounds_mode == "pose" else None
        cl = self._gaps(
            world[..., 0] + off * ca, world[..., 1] + off * sa, ca, sa, axle, x0, y0, reach
        )
        v = np.array([abs(m[2]) * self.fp.speed_factor(m[1]) for m in motions])
        vv = np.broadcast_to(v[:, None], (len(motions), cl.shape[2])).copy()
        if self.car.bounds_mode == "pose":
            vv[:, 0] = np.abs(lens)
        ok, sure = _certify(cl, vv)
        if not ok.all():
            return False
        return all(self.motion_free(motions[i]) for i in np.flatnonzero(~sure).tolist())

    # -- heuristics ---------------------------------------------------------------------------

    def grid_shape(self) -> tuple[int, int]:
        res = self.params.grid_resolution
        xmin, ymin, xmax, ymax = self.bounds
        return (max(1, math.ceil((xmax - xmin) / res)), max(1, math.ceil((ymax - ymin) / res)))

    def blocked_cells(self) -> np.ndarray:
        """Cells ``(nx, ny)`` in which no rear-axle point can lie: every point of the cell puts
        the largest disc that the footprint holds about its rear axle into an obstacle (computed
        once per map)."""
        if self._blocked is not None:
            return self._blocked
        res = self.params.grid_resolution
        nx, ny = self.grid_shape()
        xmin, ymin = self.bounds[0], self.bounds[1]
        cx = xmin + (np.arange(nx) + 0.5) * res
        cy = ymin + (np.arange(ny) + 0.5) * res
        inner = min(self.car.width / 2.0, self.car.length_back, self.car.length_front)
        half_diag = res * math.sqrt(0.5)
        blocked = np.zeros((nx, ny), dtype=bool)
        for x, y, r in self.discs:
            # only the cells near the disc can be blocked by it
            rr = r + inner + half_diag
            i0, i1 = np.searchsorted(cx, [x - rr, x + rr])
            j0, j1 = np.searchsorted(cy, [y - rr, y + rr])
            if i0 >= i1 or j0 >= j1:
                continue
            gx, gy = np.meshgrid(cx[i0:i1], cy[j0:j1], indexing="ij")
            blocked[i0:i1, j0:j1] |= np.hypot(gx - x, gy - y) - r + half_diag < inner
        if self.boxes.shape[0]:
            gx, gy = np.meshgrid(cx, cy, indexing="ij")
            pts = np.stack([gx, gy, np.zeros_like(gx)], axis=-1)
            for b in self.boxes[: self._n_map_boxes]:
                # distance from a point to the box: the disc test with zero radius
                d = box_disc_clearance(np.broadcast_to(b, (*pts.shape[:-1], 5)), pts)
                blocked |= d + half_diag < inner
        self._blocked = blocked
        return blocked

    def _grid_graph(self) -> object:
        """The 8-connected graph of the free cells (CSR), built once per map."""
        if self._graph is not None:
            return self._graph
        blocked = self.blocked_cells()
        nx, ny = blocked.shape
        res = self.params.grid_resolution
        idx = np.arange(nx * ny).reshape(nx, ny)
        free = ~blocked
        rows, cols, w = [], [], []
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            a_i = slice(0, nx - di)
            b_i = slice(di, nx)
            a_j = slice(max(0, -dj), ny - max(0, dj))
            b_j = slice(max(0, dj), ny - max(0, -dj))
            both = free[a_i, a_j] & free[b_i, b_j]
            ra, rb = idx[a_i, a_j][both], idx[b_i, b_j][both]
            wt = res * math.hypot(di, dj)
            rows += [ra, rb]
            cols += [rb, ra]
            w += [np.full(ra.shape, wt), np.full(ra.shape, wt)]
        graph = coo_matrix(
            (np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
            shape=(nx * ny, nx * ny),
        ).tocsr()
        self._graph = graph
        return graph

    def cell(self, x: float, y: float) -> tuple[int, int]:
        """The heuristic grid cell of a point (clamped to the grid)."""
        i = int((x - self.bounds[0]) * self._inv_res)
        j = int((y - self.bounds[1]) * self._inv_res)
        nx, ny = self._shape
        return (i if 0 <= i < nx else (0 if i < 0 else nx - 1)), (
            j if 0 <= j < ny else (0 if j < 0 else ny - 1)
        )

    def holonomic_rows(self, goal: Pose) -> list[list[float]]:
        """:meth:`holonomic` as nested lists (fast to index from Python), shared per goal cell."""
        key = self.cell(goal[0], goal[1])
        rows = self._grid_rows.get(key)
        if rows is None:
            rows = self._grid_rows[key] = self.holonomic(goal).tolist()
        return rows

    def holonomic(self, goal: Pose) -> np.ndarray:
        """Dijkstra distance (m) from each grid cell ``(nx, ny)`` to the goal's cell over free
        cells (8-way); +inf where the goal cannot be reached even by a point that ignores the
        heading. Computed once per goal cell and shared."""
        gi, gj = self.cell(goal[0], goal[1])
        hit = self._grids.get((gi, gj))
        if hit is not None:
            return hit
        nx, ny = self.grid_shape()
        graph = self._grid_graph()
        blocked = self.blocked_cells()
        if not blocked[gi, gj]:
            out = np.asarray(dijkstra(graph, indices=gi * ny + gj), dtype=float)
        else:  # a goal in a cell judged blocked (a contact pose): start from its free neighbours
            out = np.full(nx * ny, np.inf)
            out[gi * ny + gj] = 0.0
            res = self.params.grid_resolution
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    a, b = gi + di, gj + dj
                    if (di or dj) and 0 <= a < nx and 0 <= b < ny and not blocked[a, b]:
                        d = np.asarray(dijkstra(graph, indices=a * ny + b), dtype=float)
                        out = np.minimum(out, d + res * math.hypot(di, dj))
        out = out.reshape(nx, ny)
        self._grids[(gi, gj)] = out
        return out


class _Step:
    """The moving obstacles of one step: motions, their bounding circles, and their footprints
    (centres, heading cosines and sines ``(S, M)``) at the fractions ``_TAUS``."""

    __slots__ = ("bc", "bs", "bx", "by", "mid_x", "mid_y", "motions", "rad", "v")

    def __init__(self, fp: Footprint, motions: list[MotionTuple], margin: float) -> None:
        self.motions = motions
        starts = np.array([m[0] for m in motions], dtype=float)
        kap = np.array([m[1] for m in motions], dtype=float)
        lens = np.array([m[2] for m in motions], dtype=float)
        mids = advance_many(starts, kap, 0.5 * lens, wrap=False)
        self.mid_x = mids[:, 0]
        self.mid_y = mids[:, 1]
        # the rear axle stays within half the arc length of the arc's middle
        self.rad = 0.5 * np.abs(lens) + fp.reach + margin
        self.v = np.array([abs(m[2]) * fp.speed_factor(m[1]) for m in motions])
        world = sample_motions(starts, kap, lens)  # (M, S, 3)
        c, s = np.cos(world[..., 2]).T, np.sin(world[..., 2]).T
        self.bx = world[..., 0].T + fp.offset * c
        self.by = world[..., 1].T + fp.offset * s
        self.bc, self.bs = c, s


_STEPS: dict[tuple[Footprint, float, tuple[MotionTuple, ...]], _Step] = {}
_MAX_STEPS = 20_000  # cached steps of moving obstacles (a few kB each)


class DynamicContext:
    """Everything that changes with time for one car's search: its constraints, and the timed
    paths of cars planned earlier (moving during their paths, parked afterwards).

    Per step the other cars' motions that the car must keep clear of (the motions of
    :class:`AvoidConstraint` and of ``others``) are checked synchronously: at fraction ``tau`` of
    the step both footprints are where their motions put them at ``tau``. :class:`ForbidConstraint`
    and :class:`ArrivalConstraint` are applied by the planner (:attr:`forbids`,
    :attr:`earliest_arrival`)."""

    def __init__(
        self,
        fp: Footprint,
        constraints: Sequence[Constraint],
        others: Sequence[TimedPath],
        margin: float,
        tol: float,
        spacing: float = 0.25,
    ) -> None:
        self.fp = fp
        self.spacing = spacing
        self.margin = margin
        self.tol = tol
        self.constraints = list(constraints)
        self.others = list(others)
        timed: dict[int, list[MotionTuple]] = {}
        forever: list[tuple[int, MotionTuple]] = []  # (from this step on, a parked car)
        self.forbids: list[tuple[int, tuple[Pose, ...]]] = []
        self.earliest_arrival = 0
        last = 0
        for c in self.constraints:
            if isinstance(c, AvoidConstraint):
                for o, m in enumerate(c.motions):
                    timed.setdefault(c.first + o, []).append(m)
                last = max(last, c.last)
                if c.forever:
                    forever.append((c.last + 1, c.motions[-1]))
            elif isinstance(c, ForbidConstraint):
                if len(c.poses) < 2:
                    raise ValueError("a forbidden sequence needs at least two poses")
                self.forbids.append((c.first, c.poses))
                last = max(last, c.last)
            elif isinstance(c, ArrivalConstraint):
                self.earliest_arrival = max(self.earliest_arrival, c.earliest)
                last = max(last, c.earliest)
        for p in self.others:
            for k in range(1, p.arrival + 1):
                timed.setdefault(k, []).append(p.motion(k))
            forever.append((p.arrival + 1, p.motion(p.arrival + 1)))
            last = max(last, p.arrival)
        self._timed = timed
        self._forever = forever
        self.horizon = last
        self._cache: dict[int, _Step | None] = {}
        self.empty = not timed and not forever

    def _step(self, k: int) -> _Step | None:
        kk = min(k, self.horizon + 1)
        if kk in self._cache:
            return self._cache[kk]
        motions = list(self._timed.get(kk, ()))
        motions += [m for s, m in self._forever if s <= kk]
        entry = None
        if motions:
            # searches under related constraints meet the same steps again: share them
            key = (self.fp, self.margin, tuple(motions))
            entry = _STEPS.get(key)
            if entry is None:
                if len(_STEPS) > _MAX_STEPS:
                    _STEPS.clear()
                entry = _STEPS[key] = _Step(self.fp, motions, self.margin)
        self._cache[kk] = entry
        return entry

    def _decide(
        self,
        entry: _Step,
        sel: np.ndarray,
        cx: FloatArray,
        cy: FloatArray,
        ca: FloatArray,
        sa: FloatArray,
        v: FloatArray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sampled first pass for own footprints ``(n, S)`` (Lipschitz constants ``v`` ``(n,)``)
        against the movers ``sel``: (clear at every sample, certified clear throughout)."""
        g = rect_rect_gap(
            cx[:, :, None],
            cy[:, :, None],
            ca[:, :, None],
            sa[:, :, None],
            entry.bx[None, :, sel],
            entry.by[None, :, sel],
            entry.bc[None, :, sel],
            entry.bs[None, :, sel],
            self.fp.half_length,
            self.fp.half_width,
        )
        if self.margin:
            g = g - self.margin
        return _certify(g, v[:, None] + entry.v[sel][None, :])

    def _exact(self, motion: MotionTuple, entry: _Step, sel: np.ndarray) -> bool:
        movers = [entry.motions[i] for i in sel.tolist()]
        obs = Obstacles(_NO_DISCS, _NO_BOXES, None, movers, None)
        return motion_free(self.fp, motion, obs, self.margin, self.tol, self.spacing)

    def free(self, motion: MotionTuple, k: int) -> bool:
        """True when ``motion`` in step ``k`` keeps clear of every moving obstacle (exact)."""
        entry = self._step(k)
        if entry is None:
            return True
        start, kappa, length = motion
        mid = advance(start, kappa, 0.5 * length, wrap=False) if length else start
        r = 0.5 * abs(length) + self.fp.reach
        near = (entry.mid_x - mid[0]) ** 2 + (entry.mid_y - mid[1]) ** 2 <= (entry.rad + r) ** 2
        if not near.any():
            return True
        sel = np.flatnonzero(near)
        world = sample_motions(
            np.asarray(start, dtype=float), np.array([kappa]), np.array([length])
        )
        ca, sa = np.cos(world[..., 2]), np.sin(world[..., 2])
        off = self.fp.offset
        v = np.array([abs(length) * self.fp.speed_factor(kappa)])
        ok, sure = self._decide(
            entry, sel, world[..., 0] + off * ca, world[..., 1] + off * sa, ca, sa, v
        )
        if not ok[0]:
            return False
        return bool(sure[0]) or self._exact(motion, entry, sel)

    def free_moves(self, pose: Pose, k: int, smap: StaticMap, moves: Sequence[int]) -> list[bool]:
        """:meth:`free` for several of ``smap.moves`` (indices ``moves``) from one ``pose`` in
        step ``k`` at once: a vectorised pass over the moves, the samples and the near obstacles
        decides most; the rest go through the exact test."""
        entry = self._step(k)
        if entry is None or not moves:
            return [True] * len(moves)
        reach = smap.car.step + self.fp.reach
        near = (entry.mid_x - pose[0]) ** 2 + (entry.mid_y - pose[1]) ** 2 <= (
            entry.rad + reach
        ) ** 2
        if not near.any():
            return [True] * len(moves)
        sel = np.flatnonzero(near)
        idx = np.asarray(moves)
        cx, cy, ca, sa = smap.own_samples(pose, idx)
        ok, sure = self._decide(entry, sel, cx, cy, ca, sa, smap.move_v[idx])
        out = []
        for q, i in enumerate(moves):
            if not ok[q]:
                out.append(False)
            elif sure[q]:
                out.append(True)
            else:
                kk, ll = smap.moves[i]
                out.append(self._exact((pose, kk, ll), entry, sel))
        return out

    def goal_ready(self, goal: Pose) -> int | None:
        """First step from which the car may park at ``goal`` for ever (its last motion must
        end at that step or later); None if never."""
        parked = (goal, 0.0, 0.0)
        ready = self.earliest_arrival
        for k in range(1, self.horizon + 1):
            if not self.free(parked, k):
                ready = max(ready, k)
        if not self.free(parked, self.horizon + 1):
            return None
        return ready


@dataclass(frozen=True)
class AgentTask:
    """One car's start and goal. When ``standoff_start`` is given the car first backs (or
    drives) straight from ``start`` to it; when ``standoff_goal`` is given it ends with a straight
    approach from there to ``goal``. Those two moves may touch the instance's touchable boxes."""

    start: Pose
    goal: Pose
    standoff_start: Pose | None = None
    standoff_goal: Pose | None = None


def _straight(a: Pose, b: Pose, step: float) -> list[tuple[float, float]]:
    """Straight steps from ``a`` to ``b`` (b must lie on a's heading line)."""
    d = (b[0] - a[0]) * math.cos(a[2]) + (b[1] - a[1]) * math.sin(a[2])
    if abs(d) < 1e-12:
        return []
    return split_motion(0.0, d, step)


LowLevelReason = Literal["ok", "exhausted", "expansions", "time", "goal_blocked"]


@dataclass
class LowLevelResult:
    """``path`` when found (``reason`` "ok"); else ``reason``: "exhausted" (no path at this resolution),
    "expansions" (the expansion bound), "time" (the deadline), "goal_blocked" (something parks
    on the goal for ever)."""

    path: TimedPath | None
    reason: LowLevelReason
    expanded: int


_Chain = list[tuple[Pose, int, float, tuple[float, float], int, int]]
"""Successive (pose, step, cost so far, (curvature, length), direction, track) of a chain."""


class _Tracker:
    """Which :class:`ForbidConstraint` sequences a path still follows (a bit set per node)."""

    def __init__(self, forbids: Sequence[tuple[int, tuple[Pose, ...]]]) -> None:
        self.forbids = list(forbids)
        self.at: dict[int, list[tuple[int, Pose, bool, bool]]] = {}
        self.last = 0
        for b, (first, poses) in enumerate(self.forbids):
            for o, p in enumerate(poses):
                self.at.setdefault(first + o, []).append((1 << b, p, o == 0, o == len(poses) - 1))
            self.last = max(self.last, first + len(poses) - 1)

    def step(self, track: int, pose: Pose, t: int) -> int:
        """The bit set after reaching ``pose`` at step ``t`` from ``track``; -1 when that
        completes a forbidden sequence."""
        entries = self.at.get(t)
        if not entries:
            return 0
        new = 0
        for bit, p, first, last in entries:
            if (first or track & bit) and same_pose(pose, p):
                if last:
                    return -1
                new |= bit
        return new

    def arrival_allowed(self, track: int, goal: Pose, t: int) -> bool:
        """False when parking at ``goal`` from step ``t`` on would follow a forbidden sequence
        (its remaining poses are all the goal)."""
        for b, (first, poses) in enumerate(self.forbids):
            last = first + len(poses) - 1
            if t > last:
                continue
            if t < first:
                follows = all(same_pose(p, goal) for p in poses)
            else:
                follows = bool(track & (1 << b)) and all(
                    same_pose(p, goal) for p in poses[t - first + 1 :]
                )
            if follows:
                return False
        return True


class LowLevelPlanner:
    """Hybrid A* for one car on a :class:`StaticMap`; keeps its per-pose caches across calls."""

    def __init__(self, smap: StaticMap, task: AgentTask) -> None:
        self.smap = smap
        self.car = smap.car
        self.params = smap.params
        self.task = task
        step = self.car.step
        self.departure = (
            _straight(task.start, task.standoff_start, step) if task.standoff_start else []
        )
        self.arrival = _straight(task.standoff_goal, task.goal, step) if task.standoff_goal else []
        pose = task.start
        for kk, ll in self.departure:
            pose = advance(pose, kk, ll)
        self.search_start = pose
        self.search_goal = task.standoff_goal if task.standoff_goal else task.goal
        grid = smap.holonomic(self.search_goal)
        self.grid = grid
        self._grid_rows = smap.holonomic_rows(self.search_goal)
        self._grid_offset = self.params.grid_resolution * math.sqrt(2.0)
        space = ob.ReedsSheppStateSpace if self.car.allow_reverse else ob.DubinsStateSpace
        self._space = space(self.car.turning_radius)
        self._a = self._space.allocState()
        self._b = self._space.allocState()
        self._b.setX(self.search_goal[0])
        self._b.setY(self.search_goal[1])
        self._b.setYaw(self.search_goal[2])
        self._h: dict[Pose, float] = {}
        self._succ: dict[Pose, list[tuple[int, Pose, float]]] = {}
        self._shots: dict[Pose, list[tuple[float, float]] | None] = {}
        self._arrival_ok: bool | None = None
        # per-primitive cost and direction (before the change-of-direction penalty)
        self._prim_cost: list[tuple[float, int]] = []
        for kk, ll in smap.primitives:
            c = abs(ll) * (self.car.penalty_turning if kk != 0.0 else 1.0)
            d = 1 if ll > 0 else -1
            if d < 0:
                c *= self.car.penalty_reversing
            self._prim_cost.append((c, d))

    def unreachable(self) -> bool:
        """True when the 2D grid proves that no rear-axle path joins start and goal."""
        i, j = self.smap.cell(self.search_start[0], self.search_start[1])
        return not math.isfinite(self.grid[i, j])

    def heuristic(self, pose: Pose) -> float:
        h = self._h.get(pose)
        if h is not None:
            return h
        a = self._a
        a.setX(pose[0])
        a.setY(pose[1])
        a.setYaw(pose[2])
        curve = self._space.distance(a, self._b)
        g = self.search_goal
        eucl = math.hypot(pose[0] - g[0], pose[1] - g[1])
        i, j = self.smap.cell(pose[0], pose[1])
        grid = self._grid_rows[i][j] - self._grid_offset
        h = float(max(curve, eucl, grid)) * self.params.heuristic_weight
        self._h[pose] = h
        return h

    def _successors(self, pose: Pose) -> list[tuple[int, Pose, float]]:
        """(primitive index, end pose, heuristic there) of the statically free primitives from
        ``pose`` (cached: it does not depend on time or on the other cars)."""
        hit = self._succ.get(pose)
        if hit is not None:
            return hit
        smap = self.smap
        free = smap.primitives_free(pose).tolist()
        out: list[tuple[int, Pose, float]] = []
        x, y, th = pose
        c, s = math.cos(th), math.sin(th)
        for i, (dx, dy, dth) in enumerate(smap.deltas):
            if free[i]:
                # the primitive's end pose (kinematics.advance from the origin, moved to `pose`)
                q = (x + c * dx - s * dy, y + s * dx + c * dy, wrap_angle(th + dth))
                out.append((i, q, self.heuristic(q)))
        self._succ[pose] = out
        return out

    def _cost(self, kappa: float, length: float, last_dir: int) -> tuple[float, int]:
        return step_cost(self.car, kappa, length, last_dir)

    def plan(
        self,
        dyn: DynamicContext,
        deadline: float,
        max_expansions: int | None = None,
    ) -> LowLevelResult:
        """Search a timed path from the task's start to its goal under ``dyn``: at the coarse
        resolution, then, if that runs out of states, at the fine one. ``max_expansions``
        bounds the two together."""
        max_exp = max_expansions or self.params.low_level_max_expansions
        ready = dyn.goal_ready(self.task.goal)
        if ready is None:
            return LowLevelResult(None, "goal_blocked", 0)
        if self.unreachable():
            return LowLevelResult(None, "exhausted", 0)
        p = self.params
        r = self._search(dyn, deadline, max_exp, ready, p.xy_resolution, p.heading_bins)
        if r.reason != "exhausted" or (
            p.fine_xy_resolution == p.xy_resolution and p.fine_heading_bins == p.heading_bins
        ):
            return r
        fine = self._search(
            dyn, deadline, max_exp - r.expanded, ready, p.fine_xy_resolution, p.fine_heading_bins
        )
        fine.expanded += r.expanded
        return fine

    def _search(
        self,
        dyn: DynamicContext,
        deadline: float,
        max_exp: int,
        ready: int,
        res: float,
        hbins: int,
    ) -> LowLevelResult:
        smap, car = self.smap, self.car
        if max_exp <= 0:
            return LowLevelResult(None, "expansions", 0)
        tracker = _Tracker(dyn.forbids)
        horizon = max(dyn.horizon, ready, tracker.last)
        t_cap = horizon + 1
        radius2 = self.params.analytic_radius**2
        goal = self.search_goal
        n_prims = len(smap.primitives)
        wait_idx = n_prims
        wait_cost = car.wait_cost
        # the least cost of one step (analytic steps can be shorter: not admissible there, as
        # the weighted spatial heuristic is not)
        step_floor = min(wait_cost, car.step) * self.params.heuristic_weight
        penalty_cod = car.penalty_direction_change
        prim_cost = self._prim_cost
        empty = dyn.empty
        tracking = bool(tracker.forbids)

        # node arrays
        poses: list[Pose] = [self.task.start]
        times = [0]
        gs = [0.0]
        parents = [-1]
        motions: list[tuple[float, float]] = [(0.0, 0.0)]
        dirs = [0]
        phases = [0 if self.departure else 1]
        start_track = tracker.step(0, self.task.start, 0) if tracking else 0
        tracks = [start_track]
        best: dict[tuple[int, ...], float] = {}
        closed: set[tuple[int, ...]] = set()
        counter = 0
        heap: list[tuple[float, int, int]] = []

        def add(
            parent: int,
            pose: Pose,
            t: int,
            g: float,
            m: tuple[float, float],
            d: int,
            ph: int,
            track: int,
            h: float,
        ) -> None:
            nonlocal counter
            k = closed_set_key(pose, t, ph, res, hbins, t_cap, track)
            if k in closed:
                return
            old = best.get(k)
            if old is not None and old <= g:
                return
            best[k] = g
            poses.append(pose)
            times.append(t)
            gs.append(g)
            parents.append(parent)
            motions.append(m)
            dirs.append(d)
            phases.append(ph)
            tracks.append(track)
            counter += 1
            if t < ready:  # it cannot park at the goal before `ready`: that many steps remain
                h = max(h, (ready - t) * step_floor)
            heapq.heappush(heap, (g + h, counter, len(poses) - 1))

        heapq.heappush(heap, (self.heuristic(self.search_start), 0, 0))
        expanded = 0
        while heap:
            _, _, n = heapq.heappop(heap)
            pose, t, ph, tr = poses[n], times[n], phases[n], tracks[n]
            k = closed_set_key(pose, t, ph, res, hbins, t_cap, tr)
            if k in closed:
                continue
            closed.add(k)
            expanded += 1
            if expanded > max_exp:
                return LowLevelResult(None, "expansions", expanded)
            if expanded & 31 == 0 and time.monotonic() > deadline:
                return LowLevelResult(None, "time", expanded)
            g = gs[n]
            if ph == 0:
                # still touching the object at the start: wait, or take the departure moves
                h0 = self.heuristic(self.search_start)
                if t < horizon and dyn.free((pose, 0.0, 0.0), t + 1):
                    tw = tracker.step(tr, pose, t + 1) if tracking else 0
                    if tw >= 0:
                        add(n, pose, t + 1, g + wait_cost, (0.0, 0.0), dirs[n], 0, tw, h0)
                chain = self._chain(pose, t, g, dirs[n], tr, self.departure, dyn, tracker, True)
                if chain is not None:
                    parent = n
                    for q, (cp, ct, cg, cm, cd, ctr) in enumerate(chain):
                        if q == len(chain) - 1:
                            add(parent, cp, ct, cg, cm, cd, 1, ctr, self.heuristic(cp))
                        else:
                            poses.append(cp)
                            times.append(ct)
                            gs.append(cg)
                            parents.append(parent)
                            motions.append(cm)
                            dirs.append(cd)
                            phases.append(0)
                            tracks.append(ctr)
                            parent = len(poses) - 1
                continue
            # analytic shot to the goal
            if (pose[0] - goal[0]) ** 2 + (pose[1] - goal[1]) ** 2 <= radius2:
                found = self._shot(pose, t, g, dirs[n], tr, dyn, tracker, ready)
                if found is not None:
                    return LowLevelResult(
                        self._build(n, found, poses, parents, motions, gs), "ok", expanded
                    )
            succ = self._successors(pose)
            if empty:
                dfree = None
            else:
                idx = [s[0] for s in succ]
                if t < horizon:
                    idx.append(wait_idx)
                dfree = dyn.free_moves(pose, t + 1, smap, idx)
            d0 = dirs[n]
            t1 = t + 1
            for q, (i, nxt, h) in enumerate(succ):
                if dfree is not None and not dfree[q]:
                    continue
                c, d = prim_cost[i]
                if d0 != 0 and d != d0:
                    c *= penalty_cod
                tn = tracker.step(tr, nxt, t1) if tracking else 0
                if tn < 0:
                    continue
                add(n, nxt, t1, g + c, smap.moves[i], d, 1, tn, h)
            if t < horizon and (dfree is None or dfree[-1]):
                tw = tracker.step(tr, pose, t1) if tracking else 0
                if tw >= 0:
                    add(n, pose, t1, g + wait_cost, (0.0, 0.0), d0, 1, tw, self.heuristic(pose))
        return LowLevelResult(None, "exhausted", expanded)

    def _chain(
        self,
        pose: Pose,
        t: int,
        g: float,
        d: int,
        track: int,
        steps: Sequence[tuple[float, float]],
        dyn: DynamicContext,
        tracker: _Tracker,
        contact: bool | None,
    ) -> _Chain | None:
        """Drive ``steps`` from ``pose`` at step ``t``; None when one of them collides or
        completes a forbidden sequence (``contact`` None: the static map was checked already)."""
        out: _Chain = []
        for kk, ll in steps:
            m = (pose, kk, ll)
            if contact is not None and not self.smap.motion_free(m, contact):
                return None
            if not dyn.free(m, t + 1):
                return None
            c, d = self._cost(kk, ll, d)
            pose = advance(pose, kk, ll)
            t += 1
            g += c
            track = tracker.step(track, pose, t)
            if track < 0:
                return None
            out.append((pose, t, g, (kk, ll), d, track))
        return out

    def _shot_steps(self, pose: Pose) -> list[tuple[float, float]] | None:
        """The analytic path from ``pose`` to the search goal cut into steps, if it is clear of
        the static map (cached per pose: it does not depend on time)."""
        if pose in self._shots:
            return self._shots[pose]
        car = self.car
        goal = self.search_goal
        if (
            math.hypot(pose[0] - goal[0], pose[1] - goal[1]) < 1e-9
            and abs(wrap_angle(pose[2] - goal[2])) < 1e-9
        ):
            pieces: list[tuple[float, float]] = []
        elif car.allow_reverse:
            pieces = [
                (steer / car.turning_radius, length)
                for steer, length in reeds_shepp_shortest(pose, goal, car.turning_radius)
            ]
        else:
            pieces = [
                (p.curvature, p.length)
                for p in dubins_shortest(pose, goal, car.turning_radius).pieces()
            ]
        steps: list[tuple[float, float]] = []
        motions: list[MotionTuple] = []
        q = pose
        for kk, ll in pieces:
            if abs(ll) < 1e-6:  # rounding residue of the analytic solution: not worth a step
                continue
            for st in split_motion(kk, ll, car.step):
                motions.append((q, st[0], st[1]))
                steps.append(st)
                q = advance(q, st[0], st[1])
        result = steps if self.smap.motions_free(motions) else None
        self._shots[pose] = result
        return result

    def _shot(
        self,
        pose: Pose,
        t: int,
        g: float,
        d: int,
        track: int,
        dyn: DynamicContext,
        tracker: _Tracker,
        ready: int,
    ) -> _Chain | None:
        steps = self._shot_steps(pose)
        if steps is None or t + len(steps) + len(self.arrival) < ready:
            return None
        if self._arrival_ok is None:
            self._arrival_ok = self._chain_static(self.search_goal, self.arrival, True)
        if not self._arrival_ok:
            return None
        out = self._chain(pose, t, g, d, track, steps, dyn, tracker, None) if steps else []
        if out is None:
            return None
        if out:
            # land exactly on the goal despite rounding in the piecewise integration
            _, tt, gg, m, dd, tr = out[-1]
            out[-1] = (self.search_goal, tt, gg, m, dd, tr)
        if self.arrival:
            p0, t0, g0, d0, tr0 = (
                (out[-1][0], out[-1][1], out[-1][2], out[-1][4], out[-1][5])
                if out
                else (pose, t, g, d, track)
            )
            tail = self._chain(p0, t0, g0, d0, tr0, self.arrival, dyn, tracker, None)
            if tail is None:
                return None
            _p, tt, gg, m, dd, tr = tail[-1]
            tail[-1] = (self.task.goal, tt, gg, m, dd, tr)
            out += tail
        t_end, tr_end = (out[-1][1], out[-1][5]) if out else (t, track)
        if tracker.forbids and not tracker.arrival_allowed(tr_end, self.task.goal, t_end):
            return None
        return out

    def _chain_static(
        self, pose: Pose, steps: Sequence[tuple[float, float]], contact: bool
    ) -> bool:
        for kk, ll in steps:
            if not self.smap.motion_free((pose, kk, ll), contact):
                return False
            pose = advance(pose, kk, ll)
        return True

    def _build(
        self,
        n: int,
        tail: _Chain,
        poses: list[Pose],
        parents: list[int],
        motions: list[tuple[float, float]],
        gs: list[float],
    ) -> TimedPath:
        chain = []
        while n >= 0:
            chain.append(n)
            n = parents[n]
        chain.reverse()
        ps = [poses[i] for i in chain] + [p for p, *_ in tail]
        ms = [motions[i] for i in chain[1:]] + [c[3] for c in tail]
        cost = tail[-1][2] if tail else gs[chain[-1]]
        return TimedPath(
            poses=tuple(ps),
            curvatures=tuple(m[0] for m in ms),
            lengths=tuple(m[1] for m in ms),
            cost=cost,
        )
