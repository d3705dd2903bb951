"""Repositioning the whole team between two legs of a push, including a change of pushed face.

Between legs whose contacts differ, every car drives from its pose (bumper on the object) to its
next contact pose with CL-CBS (:func:`carpush_common.clcbs.plan_repositioning`). For two moving
cars that is one joint CL-CBS problem. With more, all at once took CL-CBS more than 30 s for three
or four cars round 1.2 m and 1.8 m objects, so they move in *waves* (:func:`repositioning_waves`):
for a change of face (the cars go round the object from one long face to the opposite one) the two
outermost cars go first, each round its own end of the object, then the next two; within a face
one car at a time. In a wave its cars back straight out of their slots, CL-CBS takes them to just
in front of their new slots, with the waiting cars as static boxes, and they drive straight in.
Each wave is a small problem (measured 0.2-5 s); the waves run one after the other, so the
repositioning takes the sum of their makespans.

:func:`face_change_time_bound` is the planner's cheap estimate of that time: for each wave the
longest of its cars' lower bounds (the Reeds-Shepp length at the CL-CBS turning radius, and the
shortest way of its rear-axle point round the object, over the CL-CBS speed, plus the straight
moves). It is a lower bound on the makespan of the waves CL-CBS plans
(tests/planning/test_repositioning.py checks it against them; the planner charges
``planner.face_change_weight`` times it).

Frames: world poses (m, m, rad), rear-axle poses for cars, the object's centre for the object.
No I/O.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from carpush_common.clcbs import (
    CarTimedPath,
    ClcbsCarConfig,
    ClcbsSearchParams,
    RepositioningPlan,
    mushr_config,
    mushr_search_params,
    plan_repositioning,
)
from carpush_common.config import CarModel, Obstacle
from carpush_common.curves.reeds_shepp import path_length, reeds_shepp_shortest
from carpush_common.geometry import FloatArray, Pose, compose, relative

# m taken off each side of a waiting car's box: a neighbour may park 2 cm away (allocation's
# min_gap), closer than CL-CBS's 3 cm safety margin; the mover still keeps 1.5 cm from it
PARKED_SHRINK = 0.015
# m beyond the car's length that a car backs out of its slot (and starts its straight drive into
# the new one) in a face change: clear of every parked neighbour's body
SLOT_CLEARANCE = 0.1
# m: a car whose bumper is this close to a long face, heading into it, rests in a slot there
SLOT_TOLERANCE = 0.05
# closed-set cell (m, headings per turn) of the first search for cars arriving from away
ARRIVAL_CELL = (0.2, 24)
# (m, rad): a car this close to its goal stays where it is (the mission's straight approach and
# the push's formation control take up the rest; its position tolerance is 4 cm)
STAY_TOLERANCE = (0.03, 0.05)


@dataclass(frozen=True)
class Waves:
    """Which cars move when. ``joint``: every car in one CL-CBS problem from its start to its
    goal (``waves`` is then that one group). Otherwise ``waves[k]`` lists the cars moving in wave
    k, each backing out of its slot, driven by CL-CBS and driving into its new slot; cars in no
    wave stay where they are (within :data:`STAY_TOLERANCE` of their goal)."""

    waves: tuple[tuple[int, ...], ...]
    joint: bool = False

    @property
    def count(self) -> int:
        return len(self.waves)


def _pose(p: Sequence[float] | FloatArray) -> Pose:
    return (float(p[0]), float(p[1]), float(p[2]))


def _slot(
    object_pose: Sequence[float],
    object_size: Sequence[float],
    car: CarModel,
    pose: Sequence[float] | FloatArray,
) -> tuple[int, float] | None:
    """``(side, lateral)`` of a car whose bumper rests on a long face (side -1: the rear face,
    +1: the front face; lateral: its bumper middle's body y, m), None when it is elsewhere."""
    x, y, th = relative(object_pose, _pose(pose))
    bx, by = x + car.bumper_front * math.cos(th), y + car.bumper_front * math.sin(th)
    hx, hy = object_size[0] / 2.0, object_size[1] / 2.0
    for side in (-1, 1):
        facing = math.cos(th) * -side  # +1 when the car heads into the face
        if abs(bx - side * hx) <= SLOT_TOLERANCE and facing >= 0.99 and abs(by) <= hy:
            return side, by
    return None


def repositioning_waves(
    object_pose: Sequence[float],
    object_size: Sequence[float],
    car: CarModel,
    starts: FloatArray,
    goals: FloatArray,
) -> Waves:
    """Which cars move when, from ``starts`` (N, 3) to ``goals`` (N, 3) round the object at
    ``object_pose``.

    One joint CL-CBS problem whenever a car ends away from a long face. Otherwise the cars
    within :data:`STAY_TOLERANCE` of their goal stay, and the others move in waves: when some
    arrive from away (start off every long face), one car per wave, the outermost goal slots
    first along the face, then inwards. Else one joint problem for teams of up to two cars;
    for more, when some change face, those outermost first along the object's body y, two per
    wave (one round each end of the object), the others in the first wave; within one face, two
    movers together, more one at a time: those moving towards +y from the +y end first, then
    those moving towards -y from the -y end (each finds its new slot already free: the cars keep
    their order)."""
    n = len(starts)
    joint = Waves((tuple(range(n)),), joint=True)
    maybe_from = [_slot(object_pose, object_size, car, p) for p in starts]
    maybe_to = [_slot(object_pose, object_size, car, p) for p in goals]
    slots = [v for v in maybe_from if v is not None]
    ends = [v for v in maybe_to if v is not None]
    if len(ends) < n:
        return joint
    moving = [
        i
        for i in range(n)
        if math.dist(starts[i][:2], goals[i][:2]) > STAY_TOLERANCE[0]
        or abs(math.remainder(float(starts[i][2] - goals[i][2]), 2 * math.pi)) > STAY_TOLERANCE[1]
    ]
    if len(slots) < n:
        # cars arriving from away (a mission from wherever they are): one car per wave, the
        # outermost slots first, each later car straight in between its parked neighbours; it
        # plans 5-30 times faster than all at once and still plans on a starved machine, where
        # the joint problem mostly ran out of time (benchmarks/bench_anywhere.py), at 2-4 times
        # the makespan
        order = sorted(moving, key=lambda i: maybe_to[i][1])  # type: ignore[index]
        return Waves(tuple((i,) for wave in _outermost_pairs(order) for i in wave))
    if n <= 2:
        return joint
    changing = [i for i in moving if slots[i][0] != ends[i][0]]
    if changing:
        staying = [i for i in moving if i not in changing]
        waves = list(_outermost_pairs(sorted(changing, key=lambda i: slots[i][1])))
        waves[0] = tuple(sorted((*waves[0], *staying)))
        return Waves(tuple(waves))
    if len(moving) <= 2:
        return Waves((tuple(moving),) if moving else ())
    up = sorted((i for i in moving if ends[i][1] >= slots[i][1]), key=lambda i: -slots[i][1])
    down = sorted((i for i in moving if ends[i][1] < slots[i][1]), key=lambda i: slots[i][1])
    return Waves(tuple((i,) for i in (*up, *down)))


def arrival_search_params(time_limit: float) -> ClcbsSearchParams:
    """CL-CBS's search for cars arriving from away (the first contacts of a mission from
    wherever the cars are): closed-set cells of 0.2 m and 24 headings first, the usual 0.1 m and
    36 only when those run out. At the usual cells alone a single car 2-3 m away took 4-12 s to
    find its way round a 1.2 m object, or ran out of time; at these 0.3-1.5 s, with paths up to a
    third longer (five seeded draws round scenarios/three_cars_turn.toml, a loaded machine)."""
    # one car per problem: no conflicts to branch on, so its one search may use all the time
    return dataclasses.replace(
        mushr_search_params(time_limit),
        xy_resolution=ARRIVAL_CELL[0],
        heading_bins=ARRIVAL_CELL[1],
        low_level_time_limit=time_limit,
    )


def _arriving(
    object_pose: Sequence[float], object_size: Sequence[float], car: CarModel, starts: FloatArray
) -> bool:
    """True when some car starts away from every long face of the object (not in a slot)."""
    return any(_slot(object_pose, object_size, car, p) is None for p in starts)


def _outermost_pairs(order: Sequence[int]) -> tuple[tuple[int, ...], ...]:
    """Waves of the cars ``order`` (sorted along the face): its two ends, then the next two
    inwards, ..., the middle one alone."""
    waves: list[tuple[int, ...]] = []
    lo, hi = 0, len(order) - 1
    while lo <= hi:
        waves.append((order[lo],) if lo == hi else (order[lo], order[hi]))
        lo, hi = lo + 1, hi - 1
    return tuple(waves)


def _segment_crosses_box(a: FloatArray, b: FloatArray, hx: float, hy: float) -> bool:
    """True when segment a-b (object frame) passes through the open box |x| < hx, |y| < hy."""
    d = b - a
    t0, t1 = 0.0, 1.0
    for k, h in ((0, hx), (1, hy)):
        if abs(d[k]) < 1e-12:
            if not -h < a[k] < h:
                return False
            continue
        u0, u1 = (-h - a[k]) / d[k], (h - a[k]) / d[k]
        if u0 > u1:
            u0, u1 = u1, u0
        t0, t1 = max(t0, u0), min(t1, u1)
        if t0 >= t1 - 1e-12:
            return False
    return True


def around_object_length(
    start: Sequence[float], goal: Sequence[float], half: tuple[float, float]
) -> float:
    """Shortest length (m) of a path for a point from ``start`` to ``goal`` (object-frame x, y)
    outside the box of half extents ``half`` about the origin (a visibility graph over its four
    corners); the straight distance when nothing is in the way."""
    hx, hy = half
    pts = [np.asarray(start[:2], dtype=float), np.asarray(goal[:2], dtype=float)]
    pts += [np.array([sx * hx, sy * hy]) for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)]
    n = len(pts)
    # corners are shrunk by a hair for the crossing test so that edges along the box count free
    eps = 1e-9
    dist = [math.inf] * n
    dist[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        d, i = heapq.heappop(heap)
        if d > dist[i]:
            continue
        if i == 1:
            return d
        for j in range(n):
            if j == i or _segment_crosses_box(pts[i], pts[j], hx - eps, hy - eps):
                continue
            nd = d + float(np.hypot(*(pts[j] - pts[i])))
            if nd < dist[j]:
                dist[j] = nd
                heapq.heappush(heap, (nd, j))
    return dist[1]


def car_move_bound(
    object_pose: Sequence[float],
    object_size: Sequence[float],
    start: Sequence[float] | FloatArray,
    goal: Sequence[float] | FloatArray,
    car: CarModel,
    config: ClcbsCarConfig,
) -> float:
    """Lower bound (m) on the path length of a car from ``start`` to ``goal`` (rear-axle world
    poses) that never overlaps the object: the Reeds-Shepp length at ``config``'s turning radius,
    and the shortest way round the object of its rear-axle point, which stays at least
    ``min(chassis_rear, chassis_width / 2)`` outside the object."""
    rs = path_length(reeds_shepp_shortest(_pose(start), _pose(goal), config.turning_radius))
    keep = min(car.chassis_rear, car.chassis_width / 2.0)
    half = (object_size[0] / 2.0 + keep, object_size[1] / 2.0 + keep)
    s = relative(object_pose, _pose(start))
    g = relative(object_pose, _pose(goal))
    return max(rs, around_object_length(s, g, half))


def repositioning_time_bound(
    object_pose: Sequence[float],
    object_size: Sequence[float],
    starts: FloatArray,
    goals: FloatArray,
    car: CarModel,
    config: ClcbsCarConfig | None = None,
) -> float:
    """Lower bound (s) on the makespan of :func:`plan_team_repositioning` for these cars, at the
    CL-CBS speed: one joint problem, the longest :func:`car_move_bound` of the cars; waves, per
    wave the straight moves out of and into the slots plus the longest bound between their ends,
    summed over the waves."""
    cfg = config if config is not None else mushr_config(car)
    s = np.asarray(starts, dtype=float).reshape(-1, 3)
    g = np.asarray(goals, dtype=float).reshape(-1, 3)
    waves = repositioning_waves(object_pose, object_size, car, s, g)
    if waves.joint:
        longest = max(
            car_move_bound(object_pose, object_size, s[i], g[i], car, cfg) for i in range(len(s))
        )
        return longest / cfg.speed
    out_dist = car.length + SLOT_CLEARANCE
    total = 0.0
    for wave in waves.waves:
        longest = max(
            car_move_bound(
                object_pose, object_size, _back(s[i], out_dist), _back(g[i], out_dist), car, cfg
            )
            for i in wave
        )
        total += (longest + 2.0 * out_dist) / cfg.speed
    return total


def face_change_time_bound(
    object_size: Sequence[float], lateral: Sequence[float] | FloatArray, car: CarModel
) -> float:
    """:func:`repositioning_time_bound` (s) of a change from the rear face to the front face for
    bumpers at body-y ``lateral`` (m) on both faces (each car keeps its side): the estimate the
    planner charges per face change, the same at every object pose."""
    hx = object_size[0] / 2.0
    obj: Pose = (0.0, 0.0, 0.0)
    starts = np.array([compose(obj, (-hx - car.bumper_front, y, 0.0)) for y in lateral])
    goals = np.array([compose(obj, (hx + car.bumper_front, y, math.pi)) for y in lateral])
    return repositioning_time_bound(obj, object_size, starts, goals, car)


def _parked_box(pose: Sequence[float], car: CarModel) -> Obstacle:
    """A waiting car's chassis as a box obstacle, shrunk by :data:`PARKED_SHRINK` per side."""
    length = car.chassis_rear + car.bumper_front - 2.0 * PARKED_SHRINK
    centre = compose(pose, ((car.bumper_front - car.chassis_rear) / 2.0, 0.0, 0.0))
    return Obstacle(
        kind="box",
        center=(centre[0], centre[1]),
        size=(length, car.chassis_width - 2.0 * PARKED_SHRINK),
        yaw=centre[2],
    )


def _straight(
    a: FloatArray, b: FloatArray, step: float, direction: float
) -> list[tuple[FloatArray, float]]:
    """Poses from ``a`` (excluded) to ``b`` (included) along the straight line, at most ``step``
    m apart, each with ``direction`` (+1 forward, -1 backward)."""
    dist = float(np.hypot(*(b[:2] - a[:2])))
    k = max(1, math.ceil(dist / step - 1e-9))
    return [(a + (b - a) * (j / k), direction) for j in range(1, k + 1)]


def plan_team_repositioning(
    object_pose: Sequence[float],
    object_size: Sequence[float],
    obstacles: Sequence[Obstacle],
    bounds: Sequence[float],
    starts: FloatArray,
    goals: FloatArray,
    car: CarModel,
    time_limit: float = 10.0,
) -> RepositioningPlan:
    """Timed paths for every car from ``starts`` (N, 3) to ``goals`` (N, 3) round the object at
    ``object_pose`` (static).

    For a joint problem (two cars changing slots, or cars bound for somewhere else than a long
    face) this is one :func:`~carpush_common.clcbs.plan_repositioning` call.
    Otherwise the cars move in the waves of :func:`repositioning_waves`. In a wave its cars back
    straight out of their slots by :data:`SLOT_CLEARANCE` beyond the car length (a car arriving
    from away starts where it is), CL-CBS
    (``time_limit`` s per wave) takes them from there to the same distance in front of their new
    slots, with the waiting cars as boxes, and they drive straight in: CL-CBS then never has to
    thread a car into a slot between parked neighbours, which took it tens of seconds. Each car's
    path waits in place (direction 0) while it is not moving; a straight move takes one CL-CBS
    time step per ``step`` of length (at most the CL-CBS speed), so every time lies on its ``dt``
    grid (:func:`steps_of`). Raises ``ClcbsError`` as ``plan_repositioning`` does.
    """
    cur = np.asarray(starts, dtype=float).reshape(-1, 3).copy()
    target = np.asarray(goals, dtype=float).reshape(-1, 3)
    waves = repositioning_waves(object_pose, object_size, car, cur, target)
    params = (
        arrival_search_params(time_limit) if _arriving(object_pose, object_size, car, cur) else None
    )
    if waves.joint:
        return plan_repositioning(
            object_pose,
            object_size,
            obstacles,
            bounds,
            cur,
            target,
            car=car,
            params=params,
            time_limit=time_limit,
        )
    cfg = mushr_config(car)
    timeline = _Timeline(cur, cfg.dt)
    cost = runtime = 0.0
    for wave in waves.waves:
        ids = list(wave)
        # a car resting in a slot backs straight out of it first; one away from the object
        # (arriving) starts where it is
        in_slot = [_slot(object_pose, object_size, car, cur[i]) is not None for i in ids]
        out_dist = car.length + SLOT_CLEARANCE
        outs = np.array(
            [_back(cur[i], out_dist) if in_slot[k] else cur[i] for k, i in enumerate(ids)]
        )
        ins = np.array([_back(target[i], out_dist) for i in ids])
        timeline.drive_all(
            {i: _straight(cur[i], outs[k], cfg.step, -1.0) for k, i in enumerate(ids) if in_slot[k]}
        )
        parked = [_parked_box(cur[i], car) for i in range(len(cur)) if i not in ids]
        plan = plan_repositioning(
            object_pose,
            object_size,
            (*obstacles, *parked),
            bounds,
            outs,
            ins,
            car=car,
            params=params,
            time_limit=time_limit,
        )
        cost += plan.cost
        runtime += plan.runtime
        timeline.follow(ids, plan)
        timeline.drive_all(
            {i: _straight(ins[k], target[i], cfg.step, 1.0) for k, i in enumerate(ids)}
        )
        cur[ids] = target[ids]
    return RepositioningPlan(timeline.paths(), cfg.dt, cost, runtime)


class _Timeline:
    """The cars' repositioning paths as they are put together, wave by wave: per car the times
    (s from the start), rear-axle poses (m, m, rad, world) and directions (+1, -1, 0 waiting).
    ``t`` is when the last move so far ends; a car not moving waits in place until then."""

    def __init__(self, starts: FloatArray, dt: float) -> None:
        n = len(starts)
        self.dt = dt
        self.t = 0.0
        self.times: list[list[float]] = [[0.0] for _ in range(n)]
        self.poses: list[list[FloatArray]] = [[starts[i].copy()] for i in range(n)]
        self.dirs: list[list[float]] = [[0.0] for _ in range(n)]

    def hold_all(self, until: float) -> None:
        """Every car that stopped before ``until`` (s) waits in place until then."""
        for i in range(len(self.times)):
            if self.times[i][-1] < until - 1e-9:
                self.times[i].append(until)
                self.poses[i].append(self.poses[i][-1].copy())
                self.dirs[i].append(0.0)

    def drive_all(self, moves: dict[int, list[tuple[FloatArray, float]]]) -> None:
        """Car ``i`` drives ``moves[i]`` (pose, direction), all from ``t``, one CL-CBS time
        step per move (each at most one step long), so that every time is on the ``dt`` grid;
        then every car waits for the last to finish."""
        end = self.t
        for i, path in moves.items():
            clock = self.t
            for pose, direction in path:
                clock += self.dt
                self.times[i].append(clock)
                self.poses[i].append(pose)
                self.dirs[i].append(direction)
            end = max(end, clock)
        self.hold_all(end)
        self.t = end

    def follow(self, ids: Sequence[int], plan: RepositioningPlan) -> None:
        """Car ``ids[k]`` follows ``plan.paths[k]`` from ``t``; then every car waits for the
        plan's end."""
        for k, i in enumerate(ids):
            p = plan.paths[k]
            for j in range(1, len(p.times)):
                self.times[i].append(self.t + float(p.times[j]))
                self.poses[i].append(np.asarray(p.poses[j], dtype=float))
                self.dirs[i].append(float(p.direction[j]))
        self.t += plan.duration
        self.hold_all(self.t)

    def paths(self) -> tuple[CarTimedPath, ...]:
        """The paths so far, one per car."""
        return tuple(
            CarTimedPath(np.array(ts), np.array(ps).reshape(-1, 3), np.array(ds))
            for ts, ps, ds in zip(self.times, self.poses, self.dirs, strict=True)
        )


def _back(pose: Sequence[float], d: float) -> FloatArray:
    """``pose`` moved ``d`` m backwards along its heading."""
    return np.array([pose[0] - d * math.cos(pose[2]), pose[1] - d * math.sin(pose[2]), pose[2]])


def steps_of(plan: RepositioningPlan) -> list[FloatArray]:
    """Each car's poses at every time step ``k * plan.dt`` up to the plan's duration, ``(T + 1,
    3)`` each (a car holds its pose while waiting and after it arrives): the form CL-CBS's
    validator (:func:`carpush_common.clcbs.validate_paths`) checks."""
    if plan.dt <= 0.0:
        raise ValueError(f"plan.dt must be positive, got {plan.dt}")
    steps = round(plan.duration / plan.dt)
    out = []
    for p in plan.paths:
        k = np.rint(np.asarray(p.times) / plan.dt).astype(int)
        poses = np.empty((steps + 1, 3))
        j = 0
        for step in range(steps + 1):
            while j + 1 < len(k) and k[j + 1] <= step:
                j += 1
            poses[step] = p.poses[j]
        out.append(poses)
    return out
