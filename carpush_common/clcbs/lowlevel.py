"""The low level of CL-CBS: spatiotemporal hybrid A* over (x, y, heading, step) for one car.

Motion primitives take one step each: forward left / straight / right at the minimum turning
radius, the same backwards (when allowed), and wait. Near the goal, the analytic Reeds-Shepp path
(Dubins when reversing is not allowed) is cut into steps no longer than a primitive and checked
step by step, against the static map, the moving obstacles and the constraints; the car may only
arrive once nothing will touch it while it is parked at its goal.

Every search is bounded by an expansion count and a deadline. The closed set is keyed by exact
integer tuples ``(ix, iy, iheading, step)``, so two different states never share a key; the step
is capped after the last moment anything changes in time, which makes the search finite: an open
list that runs empty means no path exists at the search's resolution.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import ompl.base as ob

from carpush_common.clcbs.collision import (
    Footprint,
    MotionTuple,
    Obstacles,
    box_bounds_clearance,
    box_box_clearance,
    box_disc_clearance,
    footprint_boxes,
    motion_free,
    motion_pose,
    motion_poses,
    point_bounds_clearance,
)
from carpush_common.clcbs.config import ClcbsCarConfig, ClcbsSearchParams
from carpush_common.clcbs.model import Constraint, TimedPath
from carpush_common.clcbs.reeds_shepp import reeds_shepp_shortest
from carpush_common.dubins import dubins_shortest
from carpush_common.errors import ScenarioError
from carpush_common.geometry import Pose, compose, wrap_angle
from carpush_common.kinematics import advance

_NO_DISCS = np.zeros((0, 3))
_SAMPLES = 8  # samples per primitive for the vectorised first pass of the swept check
CONTACT_TOLERANCE = 0.005  # m a bumper may press into a touchable box at the ends of a path
MAX_GRID_CELLS = 20_000_000  # heuristic grid cells (160 MB of float64): bounds the memory


def split_motion(kappa: float, length: float, step: float) -> list[tuple[float, float]]:
    """A piece of signed ``length`` cut into equal steps no longer than ``step``."""
    n = max(1, math.ceil(abs(length) / step - 1e-9))
    return [(kappa, length / n)] * n


def closed_set_key(
    pose: Sequence[float], t: int, phase: int, res: float, hbins: int, t_cap: int
) -> tuple[int, int, int, int, int]:
    """The closed-set cell of a search state: integer x and y cells of ``res`` m, heading bin
    (``hbins`` per turn), step capped at ``t_cap`` (nothing changes after it) and phase (1 once
    the car has left its start contact). A tuple of integers: distinct cells never share a key,
    unlike a packed integer whose fields can overflow into each other."""
    return (
        math.floor(pose[0] / res),
        math.floor(pose[1] / res),
        math.floor((pose[2] % (2.0 * math.pi)) * (hbins / (2.0 * math.pi))) % hbins,
        min(t, t_cap),
        phase,
    )


class StaticMap:
    """Static obstacles, bounds and the heuristic grids of one instance, for one footprint.

    ``touchable`` boxes may be touched (within :data:`CONTACT_TOLERANCE`) by contact motions:
    the forced first and last moves of a car that starts or ends with its bumper on an object.
    """

    def __init__(
        self,
        car: ClcbsCarConfig,
        params: ClcbsSearchParams,
        bounds: tuple[float, float, float, float],
        discs: np.ndarray,
        boxes: np.ndarray,
        touchable: np.ndarray | None = None,
    ) -> None:
        self.car = car
        self.params = params
        self.fp = Footprint(car.length_front, car.length_back, car.width)
        self.bounds = bounds
        xmin, ymin, xmax, ymax = bounds
        if not (all(math.isfinite(v) for v in bounds) and xmin < xmax and ymin < ymax):
            raise ScenarioError("bounds", f"need finite xmin < xmax and ymin < ymax, got {bounds}")
        nx, ny = self.grid_shape()
        if nx * ny > MAX_GRID_CELLS:
            raise ScenarioError(
                "grid_resolution",
                f"the map {bounds} at {params.grid_resolution} m needs {nx} x {ny} heuristic "
                f"grid cells, more than {MAX_GRID_CELLS}: use a coarser grid or a smaller map",
            )
        self.margin = car.safety_margin
        self.discs = np.asarray(discs, dtype=float).reshape(-1, 3)
        self.boxes = np.asarray(boxes, dtype=float).reshape(-1, 5)
        touch = (
            np.zeros(self.boxes.shape[0], dtype=bool)
            if touchable is None
            else np.asarray(touchable, dtype=bool)
        )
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
        origin = (0.0, 0.0, 0.0)
        self.deltas = [advance(origin, kk, ll) for kk, ll in prims]
        taus = np.linspace(0.0, 1.0, _SAMPLES + 1)
        self._local = np.stack([motion_poses((origin, kk, ll), taus) for kk, ll in prims])
        self._v = np.array([abs(ll) * self.fp.speed_factor(kk) for kk, ll in prims])
        self._reach = s + self.fp.reach + self.margin
        self._cache: dict[Pose, np.ndarray] = {}
        self._grids: dict[Pose, np.ndarray] = {}
        self.tol = params.collision_tolerance
        self.spacing = car.step / 8.0  # first-pass sample spacing of the swept checks (m)

    # -- static collision checks --------------------------------------------------------------

    def pose_free(self, pose: Sequence[float], contact: bool = False) -> bool:
        """True when the footprint at ``pose`` is clear of the static map."""
        obs = self.contact_obstacles if contact else self.obstacles
        still: MotionTuple = ((float(pose[0]), float(pose[1]), float(pose[2])), 0.0, 0.0)
        return motion_free(self.fp, still, obs, self.margin, self.tol, self.spacing)

    def motion_free(self, motion: MotionTuple, contact: bool = False) -> bool:
        obs = self.contact_obstacles if contact else self.obstacles
        return motion_free(self.fp, motion, obs, self.margin, self.tol, self.spacing)

    def primitives_free(self, pose: Pose) -> np.ndarray:
        """Per primitive: is its swept motion from ``pose`` clear of the static map (cached)."""
        hit = self._cache.get(pose)
        if hit is not None:
            return hit
        x0, y0, th0 = pose
        c, s = math.cos(th0), math.sin(th0)
        loc = self._local
        world = np.empty_like(loc)
        world[..., 0] = x0 + c * loc[..., 0] - s * loc[..., 1]
        world[..., 1] = y0 + s * loc[..., 0] + c * loc[..., 1]
        world[..., 2] = th0 + loc[..., 2]
        boxes = footprint_boxes(self.fp, world)  # (P, K+1, 5)
        parts = []
        if self.car.bounds_mode == "pose":
            parts.append(point_bounds_clearance(world, self.bounds)[..., None])
        else:
            parts.append(box_bounds_clearance(boxes, self.bounds)[..., None])
        if self.discs.shape[0]:
            d = self.discs
            near = np.hypot(d[:, 0] - x0, d[:, 1] - y0) <= self._reach + d[:, 2]
            if near.any():
                parts.append(box_disc_clearance(boxes[..., None, :], d[near]) - self.margin)
        if self.boxes.shape[0]:
            b = self.boxes
            near = np.hypot(b[:, 0] - x0, b[:, 1] - y0) <= self._reach + np.hypot(b[:, 3], b[:, 4])
            if near.any():
                parts.append(box_box_clearance(boxes[..., None, :], b[near]) - self.margin)
        cl = np.concatenate(parts, axis=2)  # (P, K+1, M)
        ok = np.all(cl > 0.0, axis=(1, 2))
        sure = np.all(cl[:, :-1] + cl[:, 1:] > (self._v / _SAMPLES)[:, None, None], axis=(1, 2))
        out = ok.copy()
        for i in np.nonzero(ok & ~sure)[0]:
            kk, ll = self.primitives[i]
            out[i] = self.motion_free((pose, kk, ll))
        self._cache[pose] = out
        return out

    # -- heuristics ---------------------------------------------------------------------------

    def grid_shape(self) -> tuple[int, int]:
        res = self.params.grid_resolution
        xmin, ymin, xmax, ymax = self.bounds
        return (max(1, math.ceil((xmax - xmin) / res)), max(1, math.ceil((ymax - ymin) / res)))

    def blocked_cells(self) -> np.ndarray:
        """Cells ``(nx, ny)`` in which no rear-axle point can lie: every point of the cell puts
        the largest disc that the footprint holds about its rear axle into an obstacle."""
        res = self.params.grid_resolution
        nx, ny = self.grid_shape()
        xmin, ymin = self.bounds[0], self.bounds[1]
        cx = xmin + (np.arange(nx) + 0.5) * res
        cy = ymin + (np.arange(ny) + 0.5) * res
        gx, gy = np.meshgrid(cx, cy, indexing="ij")
        inner = min(self.car.width / 2.0, self.car.length_back, self.car.length_front)
        half_diag = res * math.sqrt(0.5)
        blocked = np.zeros((nx, ny), dtype=bool)
        for x, y, r in self.discs:
            blocked |= np.hypot(gx - x, gy - y) - r + half_diag < inner
        pts = np.stack([gx, gy, np.zeros_like(gx)], axis=-1)
        for b in self.boxes:
            # distance from a point to the box: the disc test with zero radius
            d = box_disc_clearance(np.broadcast_to(b, (*pts.shape[:-1], 5)), pts)
            blocked |= d + half_diag < inner
        return blocked

    def cell(self, x: float, y: float) -> tuple[int, int]:
        res = self.params.grid_resolution
        nx, ny = self.grid_shape()
        i = min(max(int((x - self.bounds[0]) / res), 0), nx - 1)
        j = min(max(int((y - self.bounds[1]) / res), 0), ny - 1)
        return i, j

    def holonomic(self, goal: Pose) -> np.ndarray:
        """Dijkstra distance (m) from each grid cell to the goal's cell over free cells (8-way);
        +inf where the goal cannot be reached even by a point that ignores the heading."""
        key = (goal[0], goal[1], 0.0)
        hit = self._grids.get(key)
        if hit is not None:
            return hit
        blocked = self.blocked_cells()
        nx, ny = blocked.shape
        res = self.params.grid_resolution
        dist = np.full((nx, ny), np.inf)
        gi, gj = self.cell(goal[0], goal[1])
        dist[gi, gj] = 0.0
        heap = [(0.0, gi, gj)]
        diag = res * math.sqrt(2.0)
        steps = [(-1, 0, res), (1, 0, res), (0, -1, res), (0, 1, res)]
        steps += [(-1, -1, diag), (-1, 1, diag), (1, -1, diag), (1, 1, diag)]
        dl = dist.tolist()
        bl = blocked.tolist()
        while heap:
            d, i, j = heapq.heappop(heap)
            if d > dl[i][j]:
                continue
            for di, dj, w in steps:
                a, b = i + di, j + dj
                if 0 <= a < nx and 0 <= b < ny and not bl[a][b]:
                    nd = d + w
                    if nd < dl[a][b]:
                        dl[a][b] = nd
                        heapq.heappush(heap, (nd, a, b))
        out = np.array(dl)
        self._grids[key] = out
        return out


class DynamicContext:
    """Everything that changes with time for one car's search: its constraints, and the
    timed paths of cars planned earlier (moving during their paths, parked afterwards)."""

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
        self.constraints = list(constraints)
        self.others = list(others)
        self.margin = margin
        self.tol = tol
        last_c = max((c.last for c in self.constraints), default=0)
        last_o = max((p.arrival for p in self.others), default=0)
        self.horizon = max(last_c, last_o)
        self._cache: dict[int, tuple[Obstacles, list[tuple[float, float, float]]] | None] = {}
        self._partial: dict[int, list[Constraint]] = {}
        for c in self.constraints:
            if c.tau > 0.0:
                self._partial.setdefault(c.first, []).append(c)
        self.empty = not self.constraints and not self.others

    def obstacles(self, k: int) -> Obstacles | None:
        """What step ``k`` (motion from step k-1 to k) must keep clear of; None if nothing."""
        entry = self._step(k)
        return entry[0] if entry is not None else None

    def _step(self, k: int) -> tuple[Obstacles, list[tuple[float, float, float]]] | None:
        kk = min(k, self.horizon + 1)
        if kk in self._cache:
            return self._cache[kk]
        boxes = [
            c.boxes
            for c in self.constraints
            if (c.first < kk <= c.last) or (c.first == kk and c.tau <= 0.0)
        ]
        movers = []
        for p in self.others:
            if p.arrival < kk:
                boxes.append(footprint_boxes(self.fp, np.array([p.poses[-1]])))
            else:
                movers.append(p.motion(kk))
        entry: tuple[Obstacles, list[tuple[float, float, float]]] | None
        if not boxes and not movers:
            entry = None
        else:
            allb = np.concatenate(boxes, axis=0) if boxes else np.zeros((0, 5))
            # bounding circles (centre, radius) of everything, for a quick distance test
            circles = [(float(b[0]), float(b[1]), math.hypot(b[3], b[4])) for b in allb]
            circles += [(m[0][0], m[0][1], abs(m[2]) + self.fp.reach) for m in movers]
            entry = (Obstacles(np.zeros((0, 3)), allb, None, movers, None), circles)
        self._cache[kk] = entry
        return entry

    def _step_all(self, k: int) -> tuple[Obstacles, list[tuple[float, float, float]]] | None:
        """:meth:`_step` with the constraints that start within step ``k`` counted for the
        whole step (a superset, for the vectorised first pass)."""
        partial = self._partial.get(k)
        if not partial:
            return self._step(k)
        key = -k
        if key in self._cache:
            return self._cache[key]
        base = self._step(k)
        extra = np.concatenate([c.boxes for c in partial], axis=0)
        circles = [(float(b[0]), float(b[1]), math.hypot(b[3], b[4])) for b in extra]
        if base is None:
            obs = Obstacles(np.zeros((0, 3)), extra, None, (), None)
            entry = (obs, circles)
        else:
            o, c0 = base
            obs = Obstacles(
                np.zeros((0, 3)), np.concatenate([o.boxes, extra]), None, o.movers, None
            )
            entry = (obs, c0 + circles)
        self._cache[key] = entry
        return entry

    def free(self, motion: MotionTuple, k: int) -> bool:
        x, y = motion[0][0], motion[0][1]
        reach = abs(motion[2]) + self.fp.reach + self.margin
        for c in self._partial.get(k, ()):
            # a constraint that starts within the step: only the rest of the motion counts
            rest = (motion_pose(motion, c.tau), motion[1], motion[2] * (1.0 - c.tau))
            if not motion_free(
                self.fp, rest, Obstacles(_NO_DISCS, c.boxes), self.margin, self.tol, self.spacing
            ):
                return False
        entry = self._step(k)
        if entry is None:
            return True
        obs, circles = entry
        for cx, cy, r in circles:
            if (cx - x) ** 2 + (cy - y) ** 2 <= (reach + r) ** 2:
                return motion_free(self.fp, motion, obs, self.margin, self.tol, self.spacing)
        return True

    def free_all(
        self,
        pose: Pose,
        k: int,
        motions: Sequence[tuple[float, float]],
        local: np.ndarray,
        v: np.ndarray,
    ) -> list[bool]:
        """:meth:`free` for several motions from one ``pose`` at step ``k`` at once.

        ``local`` ``(P, K+1, 3)``: the motions' poses at ``K+1`` evenly spaced fractions in the
        frame of their start; ``v`` ``(P,)`` their Lipschitz constants. A first vectorised pass
        certifies most motions; the others go through :meth:`free`."""
        entry = self._step_all(k)
        if entry is None:
            return [True] * len(motions)
        obs, circles = entry
        x, y = pose[0], pose[1]
        reach = float(np.max(np.abs([ll for _, ll in motions]))) + self.fp.reach + self.margin
        if not any((cx - x) ** 2 + (cy - y) ** 2 <= (reach + r) ** 2 for cx, cy, r in circles):
            return [True] * len(motions)
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        world = np.empty_like(local)
        world[..., 0] = x + c * local[..., 0] - s_ * local[..., 1]
        world[..., 1] = y + s_ * local[..., 0] + c * local[..., 1]
        world[..., 2] = pose[2] + local[..., 2]
        own = footprint_boxes(self.fp, world)  # (P, K+1, 5)
        n_s = local.shape[1]
        taus = np.linspace(0.0, 1.0, n_s)
        parts = []
        vs = []
        if obs.boxes.shape[0]:
            parts.append(box_box_clearance(own[..., None, :], obs.boxes))
            vs.append(np.broadcast_to(v[:, None], (len(motions), obs.boxes.shape[0])))
        if obs.movers:
            mb = np.stack(
                [footprint_boxes(self.fp, motion_poses(m, taus)) for m in obs.movers], axis=1
            )
            parts.append(box_box_clearance(own[..., None, :], mb[None]))
            vm = np.array([abs(m[2]) * self.fp.speed_factor(m[1]) for m in obs.movers])
            vs.append(v[:, None] + vm[None, :])
        cl = np.concatenate(parts, axis=2) - self.margin  # (P, K+1, M)
        vv = np.concatenate(vs, axis=1)  # (P, M)
        ok = np.all(cl > 0.0, axis=(1, 2))
        sure = np.all(cl[:, :-1] + cl[:, 1:] > (vv / (n_s - 1))[:, None, :], axis=(1, 2))
        out = []
        exact_fail = k not in self._partial  # with partial constraints a hit is not conclusive
        for i, (kk, ll) in enumerate(motions):
            if not ok[i] and exact_fail:
                out.append(False)
            elif ok[i] and sure[i]:
                out.append(True)
            else:
                out.append(self.free((pose, kk, ll), k))
        return out

    def goal_ready(self, goal: Pose) -> int | None:
        """First step from which the car may park at ``goal`` for ever; None if never."""
        parked = (goal, 0.0, 0.0)
        ready = 0
        for k in range(1, self.horizon + 1):
            if not self.free(parked, k):
                ready = k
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


@dataclass
class LowLevelResult:
    """``path`` when found; else ``reason``: "exhausted" (no path at this resolution),
    "budget" (expansion or time bound), "goal_blocked" (something parks on the goal for ever)."""

    path: TimedPath | None
    reason: str
    expanded: int


class LowLevelPlanner:
    """Hybrid A* for one car on a :class:`StaticMap`; keeps per-goal heuristic caches."""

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
        self.grid = smap.holonomic(self.search_goal)
        space = ob.ReedsSheppStateSpace if self.car.allow_reverse else ob.DubinsStateSpace
        self._space = space(self.car.turning_radius)
        self._a = self._space.allocState()
        self._b = self._space.allocState()
        self._b.setX(self.search_goal[0])
        self._b.setY(self.search_goal[1])
        self._b.setYaw(self.search_goal[2])
        self._h: dict[Pose, float] = {}
        self._shots: dict[Pose, list[tuple[float, float]] | None] = {}
        self._arrival_ok: bool | None = None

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
        grid = self.grid[i, j] - self.params.grid_resolution * math.sqrt(2.0)
        h = max(curve, eucl, grid) * self.params.heuristic_weight
        self._h[pose] = h
        return h

    def _cost(self, kappa: float, length: float, last_dir: int) -> tuple[float, int]:
        car = self.car
        if length == 0.0:
            return car.wait_cost, last_dir
        c = abs(length)
        if kappa != 0.0:
            c *= car.penalty_turning
        d = 1 if length > 0 else -1
        if d < 0:
            c *= car.penalty_reversing
        if last_dir != 0 and d != last_dir:
            c *= car.penalty_direction_change
        return c, d

    def plan(
        self,
        dyn: DynamicContext,
        deadline: float,
        max_expansions: int | None = None,
    ) -> LowLevelResult:
        """Search a timed path from the task's start to its goal under ``dyn``."""
        smap, car = self.smap, self.car
        max_exp = max_expansions or self.params.low_level_max_expansions
        ready = dyn.goal_ready(self.task.goal)
        if ready is None:
            return LowLevelResult(None, "goal_blocked", 0)
        if self.unreachable():
            return LowLevelResult(None, "exhausted", 0)
        horizon = max(dyn.horizon, ready)
        t_cap = horizon + 1
        res = self.params.xy_resolution
        hbins = self.params.heading_bins
        radius = self.params.analytic_radius
        goal = self.search_goal
        prims = smap.primitives
        deltas = smap.deltas
        moves = [*prims, (0.0, 0.0)]
        local = np.concatenate([smap._local, np.zeros((1, smap._local.shape[1], 3))])
        vmoves = np.concatenate([smap._v, [0.0]])
        all_free = [True] * len(moves)

        # node arrays
        poses: list[Pose] = [self.task.start]
        times = [0]
        gs = [0.0]
        parents = [-1]
        motions: list[tuple[float, float]] = [(0.0, 0.0)]
        dirs = [0]
        phases = [0 if self.departure else 1]
        best: dict[tuple[int, int, int, int, int], float] = {}
        closed: set[tuple[int, int, int, int, int]] = set()
        counter = 0
        heap: list[tuple[float, int, int]] = []

        def key(pose: Pose, t: int, phase: int) -> tuple[int, int, int, int, int]:
            return closed_set_key(pose, t, phase, res, hbins, t_cap)

        def push(
            parent: int, pose: Pose, t: int, g: float, m: tuple[float, float], d: int, ph: int
        ) -> None:
            nonlocal counter
            k = key(pose, t, ph)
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
            counter += 1
            h = self.heuristic(pose) if ph == 1 else self.heuristic(self.search_start)
            heapq.heappush(heap, (g + h, counter, len(poses) - 1))

        heapq.heappush(heap, (self.heuristic(self.search_start), 0, 0))
        expanded = 0
        while heap:
            _, _, n = heapq.heappop(heap)
            pose, t, ph = poses[n], times[n], phases[n]
            k = key(pose, t, ph)
            if k in closed:
                continue
            closed.add(k)
            expanded += 1
            if expanded > max_exp or (expanded & 31 == 0 and time.monotonic() > deadline):
                return LowLevelResult(None, "budget", expanded)
            g = gs[n]
            if ph == 0:
                # still touching the object at the start: wait, or take the departure moves
                if t < horizon and dyn.free((pose, 0.0, 0.0), t + 1):
                    push(n, pose, t + 1, g + car.wait_cost, (0.0, 0.0), dirs[n], 0)
                chain = self._chain(n, pose, t, g, dirs[n], self.departure, dyn, True)
                if chain is not None:
                    for q, (cp, ct, cg, cm, cd) in enumerate(chain):
                        last = q == len(chain) - 1
                        if last:
                            push(len(poses) - 1 if q else n, cp, ct, cg, cm, cd, 1)
                        else:
                            poses.append(cp)
                            times.append(ct)
                            gs.append(cg)
                            parents.append(len(poses) - 2 if q else n)
                            motions.append(cm)
                            dirs.append(cd)
                            phases.append(0)
                continue
            # analytic shot to the goal
            if math.hypot(pose[0] - goal[0], pose[1] - goal[1]) <= radius:
                found = self._shot(n, pose, t, g, dirs[n], dyn, ready)
                if found is not None:
                    return LowLevelResult(
                        self._build(n, found, poses, parents, motions, gs), "ok", expanded
                    )
            free = smap.primitives_free(pose)
            dfree = all_free if dyn.empty else dyn.free_all(pose, t + 1, moves, local, vmoves)
            for i, (kk, ll) in enumerate(prims):
                if not free[i] or not dfree[i]:
                    continue
                nxt = compose(pose, deltas[i])
                c, d = self._cost(kk, ll, dirs[n])
                push(n, nxt, t + 1, g + c, (kk, ll), d, 1)
            if t < horizon and dfree[-1]:
                push(n, pose, t + 1, g + car.wait_cost, (0.0, 0.0), dirs[n], 1)
        return LowLevelResult(None, "exhausted", expanded)

    def _chain(
        self,
        n: int,
        pose: Pose,
        t: int,
        g: float,
        d: int,
        steps: Sequence[tuple[float, float]],
        dyn: DynamicContext,
        contact: bool | None,
    ) -> list[tuple[Pose, int, float, tuple[float, float], int]] | None:
        """Drive ``steps`` from ``pose`` at step ``t``; None when one of them collides
        (``contact`` None: the static map was checked already)."""
        out = []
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
            out.append((pose, t, g, (kk, ll), d))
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
        steps: list[tuple[float, float]] | None = []
        q = pose
        for kk, ll in pieces:
            if abs(ll) < 1e-6:  # rounding residue of the analytic solution: not worth a step
                continue
            for st in split_motion(kk, ll, car.step):
                if not self.smap.motion_free((q, st[0], st[1])):
                    steps = None
                    break
                steps.append(st)  # type: ignore[union-attr]
                q = advance(q, st[0], st[1])
            if steps is None:
                break
        self._shots[pose] = steps
        return steps

    def _shot(
        self, n: int, pose: Pose, t: int, g: float, d: int, dyn: DynamicContext, ready: int
    ) -> list[tuple[Pose, int, float, tuple[float, float], int]] | None:
        steps = self._shot_steps(pose)
        if steps is None or t + len(steps) + len(self.arrival) < ready:
            return None
        if self._arrival_ok is None:
            self._arrival_ok = self._chain_static(self.search_goal, self.arrival, True)
        if not self._arrival_ok:
            return None
        out = self._chain(n, pose, t, g, d, steps, dyn, None) if steps else []
        if out is None:
            return None
        if out:
            # land exactly on the goal despite rounding in the piecewise integration
            _, tt, gg, m, dd = out[-1]
            out[-1] = (self.search_goal, tt, gg, m, dd)
        if self.arrival:
            p0, t0, g0, d0 = (
                (out[-1][0], out[-1][1], out[-1][2], out[-1][4]) if out else (pose, t, g, d)
            )
            tail = self._chain(n, p0, t0, g0, d0, self.arrival, dyn, None)
            if tail is None:
                return None
            _p, tt, gg, m, dd = tail[-1]
            tail[-1] = (self.task.goal, tt, gg, m, dd)
            out += tail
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
        tail: list[tuple[Pose, int, float, tuple[float, float], int]],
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
        ms = [motions[i] for i in chain[1:]] + [m for _, _, _, m, _ in tail]
        cost = tail[-1][2] if tail else gs[chain[-1]]
        return TimedPath(
            poses=tuple(ps),
            curvatures=tuple(m[0] for m in ms),
            lengths=tuple(m[1] for m in ms),
            cost=cost,
        )
