"""The high level of CL-CBS: conflict-based search on the sum of costs, in batches.

A conflict is the first step in which two cars' footprints overlap at any instant of their swept
motions (parked cars included). Each child constrains one of the two cars to keep clear of the
other's swept footprint of that step for that step and ``constraint_extra_steps`` more, as the
paper does with its body constraints. In batch mode the cars are solved in groups in index order;
a group treats the earlier groups' timed paths as moving obstacles (parked for ever at their goals,
and a car may only park where no earlier car will pass later), and keeps off the later groups'
start and goal footprints where it can.

Unsolvable instances are reported at once when provable: a start or goal in collision with the
map, two starts or two goals overlapping, or a goal that the rear axle cannot reach on the
2D grid. Every search has a node and a time bound.
"""

from __future__ import annotations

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
    motion_pose,
    swept_cover,
)
from carpush_common.clcbs.config import ClcbsCarConfig, ClcbsSearchParams
from carpush_common.clcbs.lowlevel import (
    AgentTask,
    DynamicContext,
    LowLevelPlanner,
    LowLevelResult,
    StaticMap,
)
from carpush_common.clcbs.model import Constraint, Instance, Solution, TimedPath
from carpush_common.clcbs.validate import validate_paths
from carpush_common.errors import CarpushError, ClcbsError


@dataclass
class SearchStats:
    """Counters of one solve."""

    high_level_expanded: int = 0
    low_level_expanded: int = 0
    low_level_calls: int = 0
    budget_hit: bool = False


@dataclass(order=True)
class _Node:
    cost: float
    order: int
    paths: list[TimedPath] = field(compare=False)
    constraints: list[list[Constraint]] = field(compare=False)


def find_conflict(
    fp: Footprint, paths: Sequence[TimedPath], margin: float, spacing: float = 0.25
) -> tuple[int, int, int, float] | None:
    """The first step ``k`` and cars ``(i, j)`` whose swept footprints come within ``margin``
    (overlap when 0) during step k, with the fraction of the step up to which they are certified
    clear; None when the paths are conflict-free."""
    n = len(paths)
    horizon = max((p.arrival for p in paths), default=0)
    reach = 2.0 * fp.reach + margin
    for k in range(1, horizon + 1):
        ms = [p.motion(k) for p in paths]
        for i in range(n):
            mi = ms[i]
            for j in range(i + 1, n):
                mj = ms[j]
                if (
                    math.hypot(mi[0][0] - mj[0][0], mi[0][1] - mj[0][1])
                    > abs(mi[2]) + abs(mj[2]) + reach
                ):
                    continue
                obs = Obstacles(np.zeros((0, 3)), np.zeros((0, 5)), None, [mj])
                tau = first_hit(fp, mi, obs, margin, spacing=spacing)
                if tau is not None:
                    return (k, i, j, tau)
    return None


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
) -> None:
    """Raise ``ClcbsError("no_solution")`` when the instance provably has no solution: a start or
    goal not finite or in collision (with the map, out of bounds, or overlapping another car's),
    or a goal whose grid cell the start's cannot reach."""
    tasks = _tasks_for(instance, tasks)
    smap = smap or StaticMap(
        car, params, instance.bounds, instance.discs, instance.boxes, instance.touchable
    )
    fp = smap.fp
    names = instance.names
    for i, t in enumerate(tasks):
        if not all(math.isfinite(v) for v in (*t.start, *t.goal)):
            # NaN compares false: such a pose would pass every collision check
            raise ClcbsError(
                "no_solution", f"{names[i]}: start {t.start} and goal {t.goal} must be finite"
            )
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
        for i in range(len(poses)):
            for j in range(i + 1, len(poses)):
                obs = Obstacles(np.zeros((0, 3)), boxes[j : j + 1], None, (), None)
                if not motion_free(fp, (poses[i], 0.0, 0.0), obs, 0.0):
                    raise ClcbsError("no_solution", f"{label} of {names[i]} and {names[j]} overlap")
    for i, t in enumerate(tasks):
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
    """Collision-free timed paths for every car of ``instance``.

    Raises ``ClcbsError`` with reason "no_solution" (proved, or every branch of the search ran
    out of options at its resolution) or "time_limit" (the time or node bound was reached).
    """
    params = params or ClcbsSearchParams()
    limit = params.time_limit if time_limit is None else time_limit
    t0 = time.monotonic()
    deadline = t0 + limit
    tasks = _tasks_for(instance, tasks)
    base = StaticMap(
        car, params, instance.bounds, instance.discs, instance.boxes, instance.touchable
    )
    check_solvable(instance, car, params, tasks, base)
    n = instance.n_agents
    stats = SearchStats()
    fallback = params.fallback_batch_size
    if params.batch_size == 0 and 0 < fallback < n:
        # all cars at once first; on running out of time, batches of `fallback` cars
        first_deadline = t0 + params.fallback_after * limit
        try:
            solved = _batches(instance, car, params, tasks, base, n, first_deadline, stats, limit)
        except ClcbsError as err:
            if err.reason != "time_limit":
                raise
            stats.budget_hit = False
            solved = _batches(instance, car, params, tasks, base, fallback, deadline, stats, limit)
    else:
        b = params.batch_size if params.batch_size > 0 else n
        solved = _batches(instance, car, params, tasks, base, b, deadline, stats, limit)
    sol = Solution(
        paths=tuple(solved),
        runtime=time.monotonic() - t0,
        high_level_expanded=stats.high_level_expanded,
        low_level_expanded=stats.low_level_expanded,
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
        reason = "no_solution"
        for extra in attempts:
            if extra.shape[0]:
                boxes = np.concatenate([instance.boxes, extra])
                touch = np.concatenate([instance.touchable, np.zeros(extra.shape[0], dtype=bool)])
                smap = StaticMap(car, params, instance.bounds, instance.discs, boxes, touch)
            else:
                smap = base
            try:
                result = _cbs(smap, own, solved, car, params, deadline, stats)
                break
            except ClcbsError as err:
                reason = err.reason
                if time.monotonic() > deadline:
                    break
        if result is None:
            names = ", ".join(instance.names[i] for i in ids)
            if reason == "time_limit" or stats.budget_hit:
                raise ClcbsError("time_limit", f"no solution for [{names}] within {limit:.1f} s")
            raise ClcbsError(
                "no_solution",
                f"the search for [{names}] exhausted every branch"
                + (" given the earlier batches" if first else ""),
            )
        solved.extend(result)
    return solved


def _cbs(
    smap: StaticMap,
    tasks: Sequence[AgentTask],
    earlier: Sequence[TimedPath],
    car: ClcbsCarConfig,
    params: ClcbsSearchParams,
    deadline: float,
    stats: SearchStats,
) -> list[TimedPath]:
    fp = smap.fp
    n = len(tasks)
    planners = [LowLevelPlanner(smap, t) for t in tasks]

    def low(i: int, cons: list[Constraint]) -> LowLevelResult:
        dyn = DynamicContext(
            fp, cons, earlier, car.agent_margin, params.collision_tolerance, smap.spacing
        )
        lim = min(deadline, time.monotonic() + params.low_level_time_limit)
        r = planners[i].plan(dyn, lim)
        stats.low_level_calls += 1
        stats.low_level_expanded += r.expanded
        if r.reason == "budget":
            stats.budget_hit = True
        return r

    paths: list[TimedPath] = []
    for i in range(n):
        r = low(i, [])
        if r.path is None:
            raise ClcbsError(
                "time_limit" if r.reason == "budget" else "no_solution", f"car {i}: {r.reason}"
            )
        paths.append(r.path)
    order = 0
    root = _Node(sum(p.cost for p in paths), order, paths, [[] for _ in range(n)])
    heap = [root]
    expanded = 0  # this batch's high-level nodes (the bound is per batch)
    while heap:
        if time.monotonic() > deadline or expanded >= params.high_level_max_nodes:
            stats.budget_hit = True
            raise ClcbsError("time_limit", "high-level bound reached")
        node = heapq.heappop(heap)
        expanded += 1
        stats.high_level_expanded += 1
        conflict = find_conflict(fp, node.paths, car.agent_margin, smap.spacing)
        if conflict is None:
            return node.paths
        k, i, j, tau = conflict
        for a, other in ((i, j), (j, i)):
            # the other car's footprints from the moment of contact to the end of the step
            m = node.paths[other].motion(k)
            rest = (motion_pose(m, tau), m[1], m[2] * (1.0 - tau))
            region = swept_cover(fp, rest)
            con = Constraint(a, k, k + car.constraint_extra_steps, region, tau)
            cons = [list(c) for c in node.constraints]
            cons[a].append(con)
            r = low(a, cons[a])
            if r.path is None:
                continue
            paths = list(node.paths)
            paths[a] = r.path
            order += 1
            heapq.heappush(heap, _Node(sum(p.cost for p in paths), order, paths, cons))
    raise ClcbsError("time_limit" if stats.budget_hit else "no_solution", "every branch failed")
