"""The high level of CL-CBS: conflict-based search on the sum of costs, in batches.

A conflict is the first step in which two cars' footprints overlap at any instant of their swept
motions (parked cars included). A conflict between cars ``i`` and ``j`` at step ``k`` is split
into three children whose constraints together admit every collision-free schedule, so that
pruning a child never loses a solution (the split is sound, and the search complete up to the
low level's resolution):

- ``i`` keeps clear of ``j``'s motions of steps ``k .. k + e`` (``e`` =
  ``constraint_extra_steps``; for ever when ``j`` is parked at its goal by then);
- the same for ``j`` against ``i``'s motions;
- neither car drives exactly its own motions of steps ``k .. k + e`` (a parked car: it arrives
  at step ``k`` or later).

A schedule that violates the first two has ``j`` off its motions (otherwise ``i``, being clear of
``j``, would keep clear of them) and ``i`` off its own, so it satisfies the third. The first two
children never exclude a car's own start at step 0: the other car's motion starts where that car
stood at step ``k - 1``, clear of it. The child constraints are checked synchronously, at every
instant of a step, rather than against a region swept over several steps, which could cover a car
that has nowhere to go (two cars face to face 1 m apart).

The high level is a focal search (ECBS-style): among open nodes within ``focal_weight`` of the
lowest sum of costs, the one with the fewest conflicting pairs is expanded; a child whose path
costs no more than its parent's and has fewer conflicts replaces the parent's path instead of
branching (bypass, as in improved CBS).

In batch mode the cars are solved in groups in index order; a group treats the earlier groups'
timed paths as moving obstacles (parked for ever at their goals, and a car may only park where no
earlier car will pass later), and keeps off the later groups' start and goal footprints where it
can.

Exit reasons (``ClcbsError.reason``): "no_solution" only when proved (a start or goal in
collision with the map, two starts or two goals overlapping, a goal that the rear axle cannot
reach on the 2D grid); "time_limit" when the time limit is reached; "budget" when another bound
(high-level nodes, low-level expansions, the time of one low-level search) cut the search;
"exhausted" when every branch failed at the search's resolution (not a proof).
"""

from __future__ import annotations

import bisect
import heapq
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from carpush_common.clcbs.collision import (
    Footprint,
    Obstacles,
    first_hit,
    footprint_boxes,
    motion_free,
)
from carpush_common.clcbs.config import ClcbsCarConfig, ClcbsSearchParams
from carpush_common.clcbs.lowlevel import AgentTask, LowLevelPlanner, LowLevelResult
from carpush_common.clcbs.model import (
    ArrivalConstraint,
    AvoidConstraint,
    Constraint,
    ForbidConstraint,
    Instance,
    Solution,
    TimedPath,
)
from carpush_common.clcbs.moving import DynamicContext
from carpush_common.clcbs.static_map import StaticMap
from carpush_common.clcbs.validate import validate_paths
from carpush_common.errors import CarpushError, ClcbsError
from carpush_common.kinematics import advance_many

_NO_DISCS = np.zeros((0, 3))
_NO_BOXES = np.zeros((0, 5))


@dataclass
class SearchStats:
    """Counters of one solve. ``budget_hit`` names the first bound other than the time limit
    that cut a branch (None: none did); ``lower_bound`` sums each batch's lowest open sum of
    costs when it was solved."""

    high_level_expanded: int = 0
    low_level_expanded: int = 0
    low_level_calls: int = 0
    budget_hit: str | None = None
    lower_bound: float = 0.0
    bypasses: int = 0


class _Timeout(Exception):
    """The deadline of the current phase passed."""


# -- conflicts ----------------------------------------------------------------------------------


class ConflictFinder:
    """First conflicts between pairs of timed paths, cached per pair of path objects.

    Per path and step it keeps the middle of the rear axle's arc and half its length: the rear
    axle stays within that distance of the middle, so two footprints can only meet in a step
    when the middles are within the two half lengths plus twice the footprint's reach; only
    those steps get the exact swept test."""

    def __init__(self, fp: Footprint, margin: float, tol: float = 1e-3, spacing: float = 0.25):
        self.fp = fp
        self.margin = margin
        self.tol = tol
        self.spacing = spacing
        self._arrays: dict[int, tuple[TimedPath, np.ndarray, np.ndarray]] = {}
        self._pairs: dict[tuple[int, int], tuple[TimedPath, TimedPath, tuple[int, float] | None]]
        self._pairs = {}

    def _of(self, p: TimedPath) -> tuple[np.ndarray, np.ndarray]:
        hit = self._arrays.get(id(p))
        if hit is not None:
            return hit[1], hit[2]
        if p.arrival:
            starts = np.array(p.poses[:-1], dtype=float)
            lens = np.array(p.lengths, dtype=float)
            mids = advance_many(starts, np.array(p.curvatures, dtype=float), 0.5 * lens)
            mid = np.concatenate([mids[:, :2], np.array([p.poses[-1][:2]])])
            half = np.concatenate([0.5 * np.abs(lens), [0.0]])
        else:
            mid = np.array([p.poses[-1][:2]], dtype=float)
            half = np.zeros(1)
        self._arrays[id(p)] = (p, mid, half)
        return mid, half

    def pair(self, a: TimedPath, b: TimedPath) -> tuple[int, float] | None:
        """The first step ``k`` (>= 1) at which ``a`` and ``b`` conflict and the fraction of the
        step up to which they are certified clear; None when they never do."""
        key = (id(a), id(b))
        hit = self._pairs.get(key)
        if hit is not None:
            return hit[2]
        out = self._pair(a, b)
        self._pairs[key] = (a, b, out)
        return out

    def _pair(self, a: TimedPath, b: TimedPath) -> tuple[int, float] | None:
        horizon = max(a.arrival, b.arrival, 1)
        ma, ha = self._of(a)
        mb, hb = self._of(b)
        # per step k = 1..horizon: row k-1 (the last row repeats: the car is parked)
        ia = np.minimum(np.arange(horizon), ma.shape[0] - 1)
        ib = np.minimum(np.arange(horizon), mb.shape[0] - 1)
        d = ma[ia] - mb[ib]
        lim = ha[ia] + hb[ib] + 2.0 * self.fp.reach + self.margin
        near = np.flatnonzero(d[:, 0] ** 2 + d[:, 1] ** 2 <= lim**2)
        for k0 in near.tolist():
            k = k0 + 1
            obs = Obstacles(_NO_DISCS, _NO_BOXES, None, [b.motion(k)], None)
            tau = first_hit(self.fp, a.motion(k), obs, self.margin, self.tol, self.spacing)
            if tau is not None:
                return (k, tau)
        return None

    def all_pairs(
        self, paths: Sequence[TimedPath], deadline: float = math.inf
    ) -> dict[tuple[int, int], tuple[int, float]]:
        """Every conflicting pair ``(i, j)``, ``i < j``, with its first conflict."""
        out = {}
        for i in range(len(paths)):
            if time.monotonic() > deadline:
                raise _Timeout
            for j in range(i + 1, len(paths)):
                c = self.pair(paths[i], paths[j])
                if c is not None:
                    out[(i, j)] = c
        return out

    def update(
        self,
        conflicts: dict[tuple[int, int], tuple[int, float]],
        paths: Sequence[TimedPath],
        changed: Sequence[int],
    ) -> dict[tuple[int, int], tuple[int, float]]:
        """``conflicts`` after the paths of cars ``changed`` were replaced in ``paths``."""
        ch = set(changed)
        out = {p: c for p, c in conflicts.items() if p[0] not in ch and p[1] not in ch}
        for a in ch:
            for j in range(len(paths)):
                if j == a or (j in ch and j < a):
                    continue
                i, jj = (a, j) if a < j else (j, a)
                c = self.pair(paths[i], paths[jj])
                if c is not None:
                    out[(i, jj)] = c
        return out


def find_conflict(
    fp: Footprint, paths: Sequence[TimedPath], margin: float, spacing: float = 0.25
) -> tuple[int, int, int, float] | None:
    """The first step ``k`` and cars ``(i, j)`` whose swept footprints come within ``margin``
    (overlap when 0) during step k, with the fraction of the step up to which they are certified
    clear; None when the paths are conflict-free."""
    conflicts = ConflictFinder(fp, margin, spacing=spacing).all_pairs(paths)
    if not conflicts:
        return None
    (i, j), (k, tau) = min(conflicts.items(), key=lambda item: (item[1][0], item[0]))
    return (k, i, j, tau)


# -- the open list ------------------------------------------------------------------------------


@dataclass(eq=False)
class _Node:
    cost: float
    order: int
    paths: list[TimedPath]
    constraints: list[tuple[Constraint, ...]]
    conflicts: dict[tuple[int, int], tuple[int, float]]
    done: bool = field(default=False)

    @property
    def n_conflicts(self) -> int:
        return len(self.conflicts)

    def first_conflict(self) -> tuple[int, int, int]:
        (i, j), (k, _tau) = min(self.conflicts.items(), key=lambda item: (item[1][0], item[0]))
        return k, i, j


class _FocalOpen:
    """Open nodes sorted by sum of costs, and the focal heap: the nodes within ``weight`` of
    the lowest sum of costs, by fewest conflicts, then cost, then age."""

    def __init__(self, weight: float) -> None:
        self.weight = weight
        self._sorted: list[tuple[float, int, _Node]] = []
        self._head = 0
        self._focal: list[tuple[int, float, int, _Node]] = []
        self._threshold = -math.inf

    def push(self, node: _Node) -> None:
        bisect.insort(self._sorted, (node.cost, node.order, node), lo=self._head)
        if node.cost <= self._threshold:
            heapq.heappush(self._focal, (node.n_conflicts, node.cost, node.order, node))

    def lowest_cost(self) -> float | None:
        while self._head < len(self._sorted) and self._sorted[self._head][2].done:
            self._head += 1
        if self._head >= len(self._sorted):
            return None
        return self._sorted[self._head][0]

    def pop(self) -> _Node | None:
        fmin = self.lowest_cost()
        if fmin is None:
            return None
        thr = self.weight * fmin + 1e-9 * max(1.0, fmin)
        if thr < self._threshold:  # a cheaper node arrived (the low level is not optimal)
            self._focal = []
            self._threshold = -math.inf
        if thr > self._threshold:
            lo = bisect.bisect_right(self._sorted, (self._threshold, math.inf), lo=self._head)
            hi = bisect.bisect_right(self._sorted, (thr, math.inf), lo=self._head)
            for cost, order, node in self._sorted[max(lo, self._head) : hi]:
                if not node.done:
                    heapq.heappush(self._focal, (node.n_conflicts, cost, order, node))
            self._threshold = thr
        while self._focal:
            _, _, _, node = heapq.heappop(self._focal)
            if not node.done:
                node.done = True
                return node
        return None  # unreachable: the lowest-cost node is always in focal


# -- solving ------------------------------------------------------------------------------------


def _soft_boxes(
    fp: Footprint, later: Sequence[AgentTask], own: Sequence[AgentTask], margin: float
) -> np.ndarray:
    """Footprints of later cars' starts and goals, except those that touch this batch's own
    starts or goals (keeping off those would make the batch unsolvable)."""
    cand = []
    for t in later:
        cand.append(t.start)
        cand.append(t.goal)
    if not cand:
        return np.zeros((0, 5))
    boxes = footprint_boxes(fp, np.array(cand))
    keep = []
    own_poses = [t.start for t in own] + [t.goal for t in own]
    own_boxes = footprint_boxes(fp, np.array(own_poses))
    for b in boxes:
        obs = Obstacles(np.zeros((0, 3)), own_boxes, None, (), None)
        fake_pose = (b[0] - fp.offset * math.cos(b[2]), b[1] - fp.offset * math.sin(b[2]), b[2])
        if motion_free(fp, (fake_pose, 0.0, 0.0), obs, margin):
            keep.append(b)
    return np.array(keep).reshape(-1, 5)


def _tasks_for(instance: Instance, tasks: Sequence[AgentTask] | None) -> list[AgentTask]:
    if tasks is not None:
        if len(tasks) != instance.n_agents:
            raise ValueError("one AgentTask per instance car is needed")
        return list(tasks)
    return [AgentTask(s, g) for s, g in zip(instance.starts, instance.goals, strict=True)]


def _fmt(pose: Sequence[float]) -> str:
    return f"(x {pose[0]:.3f}, y {pose[1]:.3f}, heading {pose[2]:.3f} rad counter-clockwise)"


def check_solvable(
    instance: Instance,
    car: ClcbsCarConfig,
    params: ClcbsSearchParams,
    tasks: Sequence[AgentTask] | None = None,
    smap: StaticMap | None = None,
    deadline: float = math.inf,
) -> None:
    """Raise ``ClcbsError("no_solution")`` when the instance provably has no solution: a start or
    goal not finite or in collision (with the map, out of bounds, or overlapping another car's),
    or a goal whose grid cell the start's cannot reach. ``ClcbsError("time_limit")`` when
    ``deadline`` (``time.monotonic()``) passes first."""

    def on_time() -> None:
        if time.monotonic() > deadline:
            raise ClcbsError("time_limit", "the time limit was reached while checking the instance")

    tasks = _tasks_for(instance, tasks)
    names = instance.names
    for i, t in enumerate(tasks):
        if not all(math.isfinite(v) for v in (*t.start, *t.goal)):
            # NaN compares false: such a pose would pass every collision check
            raise ClcbsError(
                "no_solution", f"{names[i]}: start {t.start} and goal {t.goal} must be finite"
            )
    smap = smap or StaticMap(
        car, params, instance.bounds, instance.discs, instance.boxes, instance.touchable
    )
    fp = smap.fp
    for i, t in enumerate(tasks):
        on_time()
        contact_s = t.standoff_start is not None
        contact_g = t.standoff_goal is not None
        if not smap.pose_free(t.start, contact_s):
            raise ClcbsError(
                "no_solution",
                f"{names[i]}: start {_fmt(t.start)} is in collision with the map or out of its bounds",
            )
        if not smap.pose_free(t.goal, contact_g):
            raise ClcbsError(
                "no_solution",
                f"{names[i]}: goal {_fmt(t.goal)} is in collision with the map or out of its bounds",
            )
        for label, p in (("standoff start", t.standoff_start), ("standoff goal", t.standoff_goal)):
            if p is not None and not smap.pose_free(p):
                raise ClcbsError(
                    "no_solution",
                    f"{names[i]}: {label} {_fmt(p)} is in collision with the map or out of its bounds",
                )
    for label, poses in (("starts", [t.start for t in tasks]), ("goals", [t.goal for t in tasks])):
        boxes = footprint_boxes(fp, np.array(poses))
        centres = boxes[:, :2]
        rad = math.hypot(fp.half_length, fp.half_width)
        for i in range(len(poses)):
            d2 = np.sum((centres[i + 1 :] - centres[i]) ** 2, axis=1)
            for j in (np.flatnonzero(d2 <= (2.0 * rad) ** 2) + i + 1).tolist():
                obs = Obstacles(np.zeros((0, 3)), boxes[j : j + 1], None, (), None)
                if not motion_free(fp, (poses[i], 0.0, 0.0), obs, 0.0):
                    raise ClcbsError("no_solution", f"{label} of {names[i]} and {names[j]} overlap")
    for i, t in enumerate(tasks):
        on_time()  # (each goal's heuristic table is computed here, once)
        if LowLevelPlanner(smap, t).unreachable():
            raise ClcbsError(
                "no_solution",
                f"{names[i]}: the goal is enclosed: no rear-axle path reaches it from the start",
            )


def solve(
    instance: Instance,
    car: ClcbsCarConfig,
    params: ClcbsSearchParams | None = None,
    *,
    tasks: Sequence[AgentTask] | None = None,
    time_limit: float | None = None,
    validate: bool = True,
) -> Solution:
    """Collision-free timed paths for every car of ``instance``, found within ``time_limit`` s
    (default ``params.time_limit``), the final validation (``validate``) included.

    Raises ``ClcbsError`` with reason "no_solution" (proved), "time_limit" (the time limit was
    reached), "budget" (another search bound was reached first) or "exhausted" (every branch of
    the search ran out of options at its resolution; not a proof).
    """
    params = params or ClcbsSearchParams()
    limit = params.time_limit if time_limit is None else time_limit
    t0 = time.monotonic()
    c0 = time.process_time()
    # the final validation runs after the search: keep a little of the limit for it
    deadline = t0 + limit - (min(0.5, 0.05 * limit) if validate else 0.0)
    tasks = _tasks_for(instance, tasks)
    base = StaticMap(
        car, params, instance.bounds, instance.discs, instance.boxes, instance.touchable
    )
    check_solvable(instance, car, params, tasks, base, deadline)
    n = instance.n_agents
    stats = SearchStats()
    fallback = params.fallback_batch_size
    if params.batch_size == 0 and 0 < fallback < n:
        # all cars at once first; when that fails (in time or otherwise), batches of `fallback`
        first_deadline = t0 + params.fallback_after * limit
        try:
            solved = _batches(instance, car, params, tasks, base, n, first_deadline, stats, limit)
        except ClcbsError as err:
            if err.reason == "no_solution" or time.monotonic() > deadline:
                raise
            stats.budget_hit = None
            stats.lower_bound = 0.0
            solved = _batches(instance, car, params, tasks, base, fallback, deadline, stats, limit)
    else:
        b = params.batch_size if params.batch_size > 0 else n
        solved = _batches(instance, car, params, tasks, base, b, deadline, stats, limit)
    sol = Solution(
        paths=tuple(solved),
        runtime=time.monotonic() - t0,
        high_level_expanded=stats.high_level_expanded,
        low_level_expanded=stats.low_level_expanded,
        lower_bound=stats.lower_bound,
        focal_weight=params.focal_weight,
        cpu_time=time.process_time() - c0,
    )
    if validate:
        bad = validate_paths(instance, car, [p.poses for p in sol.paths])
        if bad:  # a bug: the planner's own checks are stricter than the validator's
            raise CarpushError(
                "internal error: planned paths failed validation: " + "; ".join(map(str, bad[:5]))
            )
    return sol


def _batches(
    instance: Instance,
    car: ClcbsCarConfig,
    params: ClcbsSearchParams,
    tasks: Sequence[AgentTask],
    base: StaticMap,
    b: int,
    deadline: float,
    stats: SearchStats,
    limit: float,
) -> list[TimedPath]:
    """Solve the cars in batches of ``b`` in index order (one batch when ``b`` >= the count)."""
    n = instance.n_agents
    fp = base.fp
    solved: list[TimedPath] = []
    for first in range(0, n, b):
        ids = list(range(first, min(first + b, n)))
        own = [tasks[i] for i in ids]
        later = tasks[first + b :]
        soft = _soft_boxes(fp, later, own, car.safety_margin)
        attempts = [soft, np.zeros((0, 5))] if soft.shape[0] else [soft]
        result: list[TimedPath] | None = None
        reason = "exhausted"
        for extra in attempts:
            if extra.shape[0]:
                smap = StaticMap(
                    car,
                    params,
                    instance.bounds,
                    instance.discs,
                    instance.boxes,
                    instance.touchable,
                    base=base,
                    extra_boxes=extra,
                )
            else:
                smap = base
            try:
                result = _HighLevel(smap, own, solved, car, params, deadline, stats).solve()
                break
            except ClcbsError as err:
                reason = err.reason
                if reason == "time_limit":
                    break
        if result is None:
            names = ", ".join(instance.names[i] for i in ids)
            if reason == "time_limit":
                raise ClcbsError("time_limit", f"no solution for [{names}] within {limit:.1f} s")
            if stats.budget_hit is not None:
                raise ClcbsError(
                    "budget",
                    f"no solution for [{names}] before the {stats.budget_hit} bound was reached",
                )
            raise ClcbsError(
                "exhausted",
                f"the search for [{names}] exhausted every branch at its resolution"
                + (" given the earlier batches" if first else "")
                + " (not a proof that no solution exists)",
            )
        solved.extend(result)
    return solved


def _window(path: TimedPath, k: int, extra: int) -> tuple[bool, AvoidConstraint, Constraint]:
    """For car ``path`` in a conflict at step ``k``: whether it is parked by then, the motions
    the other car must keep clear of, and the constraint that keeps this car off them."""
    if k > path.arrival:  # parked at its goal for ever
        return (
            True,
            AvoidConstraint(-1, k, (path.motion(k),), forever=True),
            ArrivalConstraint(-1, k),
        )
    motions = tuple(path.motion(s) for s in range(k, k + extra + 1))
    poses = tuple(path.pose_at(s) for s in range(k - 1, k + extra + 1))
    return False, AvoidConstraint(-1, k, motions), ForbidConstraint(-1, k - 1, poses)


def _for(c: Constraint, agent: int) -> Constraint:
    if isinstance(c, AvoidConstraint):
        return AvoidConstraint(agent, c.first, c.motions, c.forever)
    if isinstance(c, ForbidConstraint):
        return ForbidConstraint(agent, c.first, c.poses)
    return ArrivalConstraint(agent, c.earliest)


_Child = tuple[dict[int, Constraint], dict[int, TimedPath]]
"""A child of a high-level node: the constraint added per car, and that car's new path."""


def _time_limit() -> ClcbsError:
    return ClcbsError("time_limit", "the time limit was reached")


class _HighLevel:
    """The focal CBS of one batch: ``tasks`` are the batch's cars, ``earlier`` the timed paths
    of the earlier batches (moving obstacles); ``deadline`` is ``time.monotonic()`` time.
    Counters go to ``stats``; the high-level node bound is per batch."""

    def __init__(
        self,
        smap: StaticMap,
        tasks: Sequence[AgentTask],
        earlier: Sequence[TimedPath],
        car: ClcbsCarConfig,
        params: ClcbsSearchParams,
        deadline: float,
        stats: SearchStats,
    ) -> None:
        self.smap = smap
        self.earlier = earlier
        self.car = car
        self.params = params
        self.deadline = deadline
        self.stats = stats
        self.planners = [LowLevelPlanner(smap, t) for t in tasks]
        self.finder = ConflictFinder(
            smap.fp, car.agent_margin, params.collision_tolerance, smap.spacing
        )
        self.order = 0  # creation order of the nodes: the last tie-break of the open list

    def low(self, i: int, cons: Sequence[Constraint]) -> TimedPath | None:
        """Car ``i``'s path under ``cons`` (None: none found), noting which bound cut it."""
        if time.monotonic() > self.deadline:
            raise _time_limit()
        smap, car, params, stats = self.smap, self.car, self.params, self.stats
        dyn = DynamicContext(
            smap.fp, cons, self.earlier, car.agent_margin, params.collision_tolerance, smap.spacing
        )
        lim = min(self.deadline, time.monotonic() + params.low_level_time_limit)
        r: LowLevelResult = self.planners[i].plan(dyn, lim)
        stats.low_level_calls += 1
        stats.low_level_expanded += r.expanded
        if r.reason == "time":
            if time.monotonic() > self.deadline:
                raise _time_limit()
            stats.budget_hit = stats.budget_hit or "low-level search time"
        elif r.reason == "expansions":
            stats.budget_hit = stats.budget_hit or "low-level expansion"
        return r.path

    def root(self) -> _Node:
        """Every car on its own path, without constraints."""
        paths: list[TimedPath] = []
        for i in range(len(self.planners)):
            p = self.low(i, [])
            if p is None:
                raise ClcbsError("exhausted", f"car {i} has no path on its own")
            paths.append(p)
        try:
            conflicts = self.finder.all_pairs(paths, self.deadline)
        except _Timeout:
            raise _time_limit() from None
        return _Node(sum(p.cost for p in paths), self.order, paths, [() for _ in paths], conflicts)

    def solve(self) -> list[TimedPath]:
        """The first conflict-free node's paths, expanding nodes in focal order."""
        open_ = _FocalOpen(self.params.focal_weight)
        open_.push(self.root())
        expanded = 0
        while True:
            lowest = open_.lowest_cost()
            node = open_.pop()
            if node is None:
                break
            if time.monotonic() > self.deadline:
                raise _time_limit()
            if expanded >= self.params.high_level_max_nodes:
                self.stats.budget_hit = self.stats.budget_hit or "high-level node"
                raise ClcbsError("budget", "the high-level node bound was reached")
            expanded += 1
            self.stats.high_level_expanded += 1
            children = self.children(node)
            if not node.conflicts:
                # (a bypass may have made the node cheaper than the lowest open cost was)
                self.stats.lower_bound += min(node.cost, node.cost if lowest is None else lowest)
                return node.paths
            for cons, new_paths in children:
                open_.push(self.child(node, cons, new_paths))
        if self.stats.budget_hit is not None:
            raise ClcbsError(
                "budget", f"every branch failed or hit the {self.stats.budget_hit} bound"
            )
        raise ClcbsError("exhausted", "every branch failed")

    def children(self, node: _Node) -> list[_Child]:
        """The children of ``node``'s first conflict that have paths. A bypass is adopted into
        ``node`` itself (its paths change) and the node is split again; none are returned once
        ``node`` is conflict-free."""
        extra = self.car.constraint_extra_steps
        while node.conflicts:
            k, i, j = node.first_conflict()
            _pi, avoid_i, keep_i = _window(node.paths[i], k, extra)
            _pj, avoid_j, keep_j = _window(node.paths[j], k, extra)
            children: list[_Child] = []
            bypassed = False
            for a, con in ((i, _for(avoid_j, i)), (j, _for(avoid_i, j))):
                p = self.low(a, (*node.constraints[a], con))
                if p is None:
                    continue
                if self.bypass(node, a, p):
                    bypassed = True
                    break
                children.append(({a: con}, {a: p}))
            if bypassed:
                continue
            # neither car drives its own motions of the conflict's steps
            pair = {i: _for(keep_i, i), j: _for(keep_j, j)}
            new: dict[int, TimedPath] = {}
            for a, con in pair.items():
                p = self.low(a, (*node.constraints[a], con))
                if p is None:
                    break
                new[a] = p
            else:
                children.append((pair, new))
            return children
        return []

    def bypass(self, node: _Node, a: int, p: TimedPath) -> bool:
        """Adopt ``p`` as car ``a``'s path in ``node`` when it costs no more and leaves fewer
        conflicting pairs (it satisfies the node's own constraints too)."""
        if not (self.params.bypass and p.cost <= node.paths[a].cost + 1e-9):
            return False
        new_paths = list(node.paths)
        new_paths[a] = p
        new_conf = self.finder.update(node.conflicts, new_paths, [a])
        if len(new_conf) >= node.n_conflicts:
            return False
        node.paths = new_paths
        node.conflicts = new_conf
        node.cost = sum(q.cost for q in new_paths)
        self.stats.bypasses += 1
        return True

    def child(self, node: _Node, cons: dict[int, Constraint], paths: dict[int, TimedPath]) -> _Node:
        """``node`` with the constraints ``cons`` added and the paths ``paths`` replaced."""
        constraints = list(node.constraints)
        for a, con in cons.items():
            constraints[a] = (*constraints[a], con)
        child_paths = list(node.paths)
        for a, p in paths.items():
            child_paths[a] = p
        self.order += 1
        return _Node(
            sum(q.cost for q in child_paths),
            self.order,
            child_paths,
            constraints,
            self.finder.update(node.conflicts, child_paths, list(paths)),
        )
