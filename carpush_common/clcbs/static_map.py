"""The static side of CL-CBS's low level: the map a car searches in, built once per map.

:class:`StaticMap` holds the obstacles (discs and boxes, the object's touchable boxes among them),
the blocked cells and the graph of the 2D heuristic (a Dijkstra table per goal, computed once and
shared by every search towards that goal) and the static collision result of every motion
primitive from every pose it has checked. The helpers here (motions cut into steps, closed-set
keys, pose equality, sampled motions) are shared with the moving obstacles and the search.
Frames: world poses (m, m, rad) of the rear axle; lengths in m, curvatures in 1/m.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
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
)
from carpush_common.clcbs.config import ClcbsCarConfig, ClcbsSearchParams
from carpush_common.errors import ScenarioError
from carpush_common.geometry import FloatArray, Pose, wrap_angle
from carpush_common.kinematics import advance, advance_many, advance_samples

NO_DISCS = np.zeros((0, 3))
NO_BOXES = np.zeros((0, 5))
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


def certify_clear(cl: FloatArray, v: FloatArray) -> tuple[np.ndarray, np.ndarray]:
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
        ok, sure = certify_clear(cl, v)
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
        ok, sure = certify_clear(cl, vv)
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
