"""The low level of CL-CBS: spatiotemporal hybrid A* over (x, y, heading, step) for one car.

Motion primitives take one step each: forward left / straight / right at the minimum turning
radius, the same backwards (when allowed), and wait. Near the goal, the analytic Reeds-Shepp path
(Dubins when reversing is not allowed) is cut into steps no longer than a primitive and checked
step by step, against the static map, the moving obstacles and the constraints; the car may only
arrive once nothing will touch it while it is parked at its goal.

What is shared and cached: :class:`~carpush_common.clcbs.static_map.StaticMap` holds, once per map, the blocked cells and the graph
of the 2D heuristic (a Dijkstra table per goal, computed once and shared by every search towards
that goal) and the static collision result of every primitive from every pose it has checked.
:class:`LowLevelPlanner` (one per car, reused by every high-level node) caches per pose the
statically free successors and their heuristic values, and the analytic shots. Dynamic checks
(other cars' motions) are vectorised over the primitives of one expansion and over the samples of
each motion, with the exact swept test only where the sampled bound cannot decide
(:class:`~carpush_common.clcbs.moving.DynamicContext`).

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import ompl.base as ob

from carpush_common.clcbs.collision import (
    MotionTuple,
)
from carpush_common.clcbs.config import step_cost
from carpush_common.clcbs.model import (
    TimedPath,
)
from carpush_common.clcbs.moving import DynamicContext
from carpush_common.clcbs.static_map import StaticMap, closed_set_key, same_pose, split_motion
from carpush_common.curves.dubins import dubins_shortest
from carpush_common.curves.reeds_shepp import reeds_shepp_shortest
from carpush_common.geometry import Pose, wrap_angle
from carpush_common.kinematics import advance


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


class _Tree:
    """The search tree as parallel lists indexed by node: pose (rear axle, m, m, rad), step,
    cost so far, parent index (-1: the root), the motion that reached it (curvature 1/m,
    signed length m), direction (1 forward, -1 backwards, 0 none yet), phase (0: still on the
    departure from a start contact, 1 after) and track (see :class:`_Tracker`)."""

    def __init__(self, start: Pose, phase: int, track: int) -> None:
        self.poses: list[Pose] = [start]
        self.times = [0]
        self.gs = [0.0]
        self.parents = [-1]
        self.motions: list[tuple[float, float]] = [(0.0, 0.0)]
        self.dirs = [0]
        self.phases = [phase]
        self.tracks = [track]

    def append(
        self,
        parent: int,
        pose: Pose,
        t: int,
        g: float,
        m: tuple[float, float],
        d: int,
        ph: int,
        track: int,
    ) -> int:
        """Add a node that is not for the open list (a step inside a chain); its index."""
        self.poses.append(pose)
        self.times.append(t)
        self.gs.append(g)
        self.parents.append(parent)
        self.motions.append(m)
        self.dirs.append(d)
        self.phases.append(ph)
        self.tracks.append(track)
        return len(self.poses) - 1


_AddNode = Callable[[int, Pose, int, float, tuple[float, float], int, int, int, float], None]
"""``add(parent, pose, step, g, motion, direction, phase, track, h)``: see :func:`_node_adder`."""


def _node_adder(
    tree: _Tree,
    heap: list[tuple[float, int, int]],
    closed: set[tuple[int, ...]],
    res: float,
    hbins: int,
    t_cap: int,
    ready: int,
    step_floor: float,
) -> _AddNode:
    """The function that adds a node to ``tree`` and pushes it on ``heap`` as (g + h, order,
    index), unless its closed-set cell (``res`` m, ``hbins``, steps capped at ``t_cap``) is
    closed or was reached as cheaply. Before step ``ready`` (when the goal becomes free for
    good) ``h`` is raised to the steps that remain times ``step_floor``. A closure over the
    tree's lists: it runs once per successor, where attribute look-ups would cost."""
    poses, times, gs, parents = tree.poses, tree.times, tree.gs, tree.parents
    motions, dirs, phases, tracks = tree.motions, tree.dirs, tree.phases, tree.tracks
    best: dict[tuple[int, ...], float] = {}
    counter = 0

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

    return add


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
        """One hybrid A* at closed-set resolution ``res`` m and ``hbins`` headings per turn,
        under the moving obstacles and constraints ``dyn``, until ``deadline``
        (``time.monotonic()``) or ``max_exp`` expansions; the car may park at its goal from
        step ``ready`` on."""
        smap, car = self.smap, self.car
        if max_exp <= 0:
            return LowLevelResult(None, "expansions", 0)
        tracker = _Tracker(dyn.forbids)
        horizon = max(dyn.horizon, ready, tracker.last)
        radius2 = self.params.analytic_radius**2
        goal = self.search_goal
        wait_idx = len(smap.primitives)
        wait_cost = car.wait_cost
        # the least cost of one step (analytic steps can be shorter: not admissible there, as
        # the weighted spatial heuristic is not)
        step_floor = min(wait_cost, car.step) * self.params.heuristic_weight
        penalty_cod = car.penalty_direction_change
        prim_cost = self._prim_cost
        empty = dyn.empty
        tracking = bool(tracker.forbids)
        start_track = tracker.step(0, self.task.start, 0) if tracking else 0
        tree = _Tree(self.task.start, 0 if self.departure else 1, start_track)
        poses, times, gs, dirs, phases, tracks = (
            tree.poses,
            tree.times,
            tree.gs,
            tree.dirs,
            tree.phases,
            tree.tracks,
        )
        closed: set[tuple[int, ...]] = set()
        heap = [(self.heuristic(self.search_start), 0, 0)]
        t_cap = horizon + 1
        add = _node_adder(tree, heap, closed, res, hbins, t_cap, ready, step_floor)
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
            if ph == 0:
                self._expand_departure(n, tree, add, dyn, tracker, horizon)
                continue
            g = gs[n]
            # analytic shot to the goal
            if (pose[0] - goal[0]) ** 2 + (pose[1] - goal[1]) ** 2 <= radius2:
                found = self._shot(pose, t, g, dirs[n], tr, dyn, tracker, ready)
                if found is not None:
                    path = self._build(n, found, poses, tree.parents, tree.motions, gs)
                    return LowLevelResult(path, "ok", expanded)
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

    def _expand_departure(
        self,
        n: int,
        tree: _Tree,
        add: _AddNode,
        dyn: DynamicContext,
        tracker: _Tracker,
        horizon: int,
    ) -> None:
        """Expand node ``n`` while the car still touches the object at its start: wait there, or
        drive the whole departure (its inner steps join the tree but not the open list)."""
        pose, t, g, d, tr = tree.poses[n], tree.times[n], tree.gs[n], tree.dirs[n], tree.tracks[n]
        h0 = self.heuristic(self.search_start)
        if t < horizon and dyn.free((pose, 0.0, 0.0), t + 1):
            tw = tracker.step(tr, pose, t + 1) if tracker.forbids else 0
            if tw >= 0:
                add(n, pose, t + 1, g + self.car.wait_cost, (0.0, 0.0), d, 0, tw, h0)
        chain = self._chain(pose, t, g, d, tr, self.departure, dyn, tracker, True)
        if not chain:
            return
        parent = n
        for cp, ct, cg, cm, cd, ctr in chain[:-1]:
            parent = tree.append(parent, cp, ct, cg, cm, cd, 0, ctr)
        cp, ct, cg, cm, cd, ctr = chain[-1]
        add(parent, cp, ct, cg, cm, cd, 1, ctr, self.heuristic(cp))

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
