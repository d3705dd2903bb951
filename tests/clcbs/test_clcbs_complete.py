"""CL-CBS claims "no solution" only with a proof, and solves what is solvable.

Two kinds of random small instances (seeded, via hypothesis):

- instances with a witness: the cars start at random poses and drive a few random, jointly
  collision-free moves (checked by the independent validator); their end poses are the goals, so
  a schedule exists and the solver must find one (never "no_solution" nor "exhausted");
- instances with random goals: every "no_solution" must be confirmed by an independent check
  (the validator finds the start or goal in collision, or two starts or goals overlapping, or a
  relaxed search - the rear axle's inner disc on a fine grid with exact segment tests - finds
  the goal enclosed).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from carpush_common.clcbs import BENCHMARK, ClcbsSearchParams, Instance, solve, validate_paths
from carpush_common.clcbs.cbs import _window, find_conflict
from carpush_common.clcbs.collision import Footprint, Obstacles, motion_free, swept_cover
from carpush_common.clcbs.lowlevel import AgentTask, LowLevelPlanner
from carpush_common.clcbs.model import AvoidConstraint, ForbidConstraint, TimedPath
from carpush_common.clcbs.moving import DynamicContext
from carpush_common.clcbs.static_map import StaticMap
from carpush_common.errors import ClcbsError
from carpush_common.kinematics import advance

CAR = BENCHMARK
FP = Footprint(CAR.length_front, CAR.length_back, CAR.width)
SIZE = 20.0
PARAMS = ClcbsSearchParams(time_limit=60.0)  # generous: a loaded machine must not fail these
MOVES = [(k / CAR.turning_radius, s * CAR.step) for s in (1.0, -1.0) for k in (1.0, 0.0, -1.0)] + [
    (0.0, 0.0)
]


def _inst(starts, goals, discs=(), size: float = 30.0) -> Instance:
    return Instance(
        starts=tuple(starts),
        goals=tuple(goals),
        bounds=(0.0, 0.0, size, size),
        discs=np.array(discs, dtype=float).reshape(-1, 3),
    )


def _face_to_face(gap: float, goals, discs=()) -> Instance:
    a = (10.0, 15.0, 0.0)
    b = (10.0 + 2.0 * CAR.length_front + gap, 15.0, math.pi)  # bumpers `gap` m apart
    return _inst([a, b], goals, discs)


@pytest.mark.parametrize(
    ("goals", "corridor"),
    [
        (((25.0, 15.0, 0.0), (3.0, 15.0, math.pi)), False),  # swap ends
        (((20.0, 15.0, 0.0), (5.0, 15.0, math.pi)), False),  # each drives on through the other
        (((25.0, 15.0, 0.0), (3.0, 15.0, math.pi)), True),  # in a 8 m wide corridor
    ],
)
def test_cars_face_to_face_1m_apart_are_solved(goals, corridor) -> None:
    # the old constraint (the other car's swept footprint, held for two more steps) covered each
    # car's own start, both children failed and the solver answered "no solution"
    discs = [(x, y, 0.8) for x in np.arange(0.0, 30.0, 1.5) for y in (11.0, 19.0)]
    inst = _face_to_face(1.0, goals, discs if corridor else ())
    sol = solve(inst, CAR, PARAMS)
    assert validate_paths(inst, CAR, [p.poses for p in sol.paths]) == []
    assert sol.high_level_expanded > 1  # the root conflicts at the first step


def test_constraints_never_exclude_a_cars_start() -> None:
    # both cars drive straight ahead: they collide in step 1. The constraint a car gets is the
    # other car's motion of that step, checked at every instant: backing away in step with it
    # satisfies it. The old region constraint (the other's swept footprint of the whole step)
    # covered the car's own start, so no motion from the start could satisfy it.
    inst = _face_to_face(1.0, ((25.0, 15.0, 0.0), (3.0, 15.0, math.pi)))
    ahead = [
        TimedPath((s, advance(s, 0.0, CAR.step)), (0.0,), (CAR.step,), CAR.step)
        for s in inst.starts
    ]
    for me, other in ((0, 1), (1, 0)):
        _, avoid, keep = _window(ahead[other], 1, CAR.constraint_extra_steps)
        con = AvoidConstraint(me, avoid.first, avoid.motions, avoid.forever)
        dyn = DynamicContext(FP, [con], [], 0.0, 1e-3)
        start = inst.starts[me]
        assert dyn.free((start, 0.0, -CAR.step), 1)  # back off in step with the other car
        assert not dyn.free((start, 0.0, 0.0), 1)  # waiting at the start is not enough
        region = swept_cover(FP, ahead[other].motion(1))
        assert not motion_free(FP, (start, 0.0, 0.0), Obstacles(np.zeros((0, 3)), region))
        assert isinstance(keep, ForbidConstraint)
        assert keep.first == 0 and keep.poses[0] == inst.starts[other]


# -- random instances ---------------------------------------------------------------------------


def _free_pose(rng: np.random.Generator, discs: np.ndarray, others: list) -> tuple | None:
    """A random pose near the middle of the map, clear of the discs and of ``others``."""
    for _ in range(100):
        p = (
            float(rng.uniform(5.0, SIZE - 5.0)),
            float(rng.uniform(5.0, SIZE - 5.0)),
            float(rng.choice([0.0, math.pi / 2, math.pi, -math.pi / 2])),
        )
        paths = [[p, p]] + [[q, q] for q in others]
        inst = _inst([q[0] for q in paths], [q[0] for q in paths], discs, SIZE)
        if not validate_paths(inst, CAR, paths):
            return p
    return None


def _independent_paths_conflict(inst: Instance) -> bool:
    smap = StaticMap(CAR, PARAMS, inst.bounds, inst.discs, inst.boxes)
    alone = DynamicContext(FP, [], [], 0.0, 1e-3)
    paths = []
    for s, g in zip(inst.starts, inst.goals, strict=True):
        r = LowLevelPlanner(smap, AgentTask(s, g)).plan(alone, math.inf)
        if r.path is None:
            return False
        paths.append(r.path)
    return find_conflict(FP, paths, 0.0) is not None


def _witness_instance(seed: int) -> tuple[Instance, list[list[tuple]]] | None:
    """Random starts near each other, then random moves per car, jointly collision-free: the
    end poses are the goals and the moves a schedule that reaches them. Only instances whose
    cars, planned one by one, would collide are kept (the search must resolve a conflict)."""
    rng = np.random.default_rng(seed)
    for _attempt in range(20):
        n_obs = int(rng.integers(0, 6))
        discs = np.column_stack(
            [rng.uniform(0, SIZE, n_obs), rng.uniform(0, SIZE, n_obs), np.full(n_obs, 0.8)]
        )
        n = int(rng.integers(2, 4))
        starts: list = []
        if rng.random() < 0.5:  # two cars face to face, 1 m apart
            a = (float(rng.uniform(5.0, 9.0)), float(rng.uniform(5.0, 15.0)), 0.0)
            starts = [a, (a[0] + 2.0 * CAR.length_front + 1.0, a[1], math.pi)]
            discs = discs[np.hypot(discs[:, 0] - a[0] - 2.5, discs[:, 1] - a[1]) > 6.0]
        while len(starts) < n:
            p = _free_pose(rng, discs, starts)
            if p is None:
                break
            starts.append(p)
        if len(starts) < n:
            continue
        for _ in range(30):
            paths = []
            for s in starts:
                poses = [s]
                for _k in range(int(rng.integers(2, 8))):
                    kk, ll = MOVES[int(rng.integers(0, len(MOVES)))]
                    poses.append(advance(poses[-1], kk, ll))
                paths.append(poses)
            inst = _inst(starts, [p[-1] for p in paths], discs, SIZE)
            if not validate_paths(inst, CAR, paths):
                if _independent_paths_conflict(inst):
                    return inst, paths
                break
    return None


SEEDS = st.integers(0, 2**31 - 1)
FEW = settings(
    max_examples=3, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
MANY = settings(
    max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)


@FEW
@given(seed=SEEDS)
@example(seed=3)  # seeds 3, 16, 28: the old constraint answered "no solution"
@example(seed=16)
@example(seed=28)
def test_instances_with_a_witness_schedule_are_solved(seed: int) -> None:
    _check_witness(seed)


@pytest.mark.slow
@MANY
@given(seed=SEEDS)
def test_many_instances_with_a_witness_schedule_are_solved(seed: int) -> None:
    _check_witness(seed)


def _check_witness(seed: int) -> None:
    made = _witness_instance(seed)
    if made is None:
        return
    inst, witness = made
    assert validate_paths(inst, CAR, witness) == []
    try:
        sol = solve(inst, CAR, PARAMS)
    except ClcbsError as err:
        assert err.reason not in ("no_solution", "exhausted"), (seed, str(err))
        raise  # a time limit on an instance this small is a failure too
    assert validate_paths(inst, CAR, [p.poses for p in sol.paths]) == []


def _relaxed_reachable(inst: Instance, i: int, spacing: float = 0.25) -> bool:
    """Can the disc of radius min(W/2, LB, LF) about the rear axle move from car i's start to
    its goal among the map's discs, staying in the map? BFS on a grid of points with every
    edge checked exactly (segment to disc centre distance)."""
    inner = min(CAR.width / 2.0, CAR.length_back, CAR.length_front)
    xmin, ymin, xmax, ymax = inst.bounds
    xs = np.arange(xmin, xmax + 1e-9, spacing)
    ys = np.arange(ymin, ymax + 1e-9, spacing)
    d = inst.discs

    def clear_segment(p, q) -> bool:
        if d.shape[0] == 0:
            return True
        a, b = np.asarray(p), np.asarray(q)
        ab = b - a
        t = np.clip(((d[:, :2] - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
        closest = a + t[:, None] * ab
        return bool(np.all(np.hypot(*(d[:, :2] - closest).T) > d[:, 2] + inner))

    def nearest(p) -> tuple[int, int]:
        return round((p[0] - xmin) / spacing), round((p[1] - ymin) / spacing)

    s, g = inst.starts[i][:2], inst.goals[i][:2]
    si, gi = nearest(s), nearest(g)
    if not (clear_segment(s, (xs[si[0]], ys[si[1]])) and clear_segment(g, (xs[gi[0]], ys[gi[1]]))):
        return True  # cannot tell on this grid: do not count it as refuted
    seen = {si}
    todo = deque([si])
    while todo:
        c = todo.popleft()
        if c == gi:
            return True
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                nb = (c[0] + di, c[1] + dj)
                if nb in seen or not (0 <= nb[0] < len(xs) and 0 <= nb[1] < len(ys)):
                    continue
                if clear_segment((xs[c[0]], ys[c[1]]), (xs[nb[0]], ys[nb[1]])):
                    seen.add(nb)
                    todo.append(nb)
    return False


def _proof_holds(inst: Instance, message: str) -> bool:
    """An independent check of a "no_solution" message."""
    for i, name in enumerate(inst.names):
        if message.startswith(f"{name}: the goal is enclosed"):
            return not _relaxed_reachable(inst, i)
        for which in ("start", "goal"):
            if message.startswith(f"{name}: {which} "):
                bad = validate_paths(inst, CAR, _parked(inst, which + "s"))
                return any(v.agent == name and v.kind in ("obstacle", "bounds") for v in bad)
    for which in ("starts", "goals"):
        if message.startswith(f"{which} of"):
            bad = validate_paths(inst, CAR, _parked(inst, which))
            return any(v.kind == "collision" for v in bad)
    return False


def _parked(inst: Instance, which: str) -> list[list[tuple]]:
    poses = inst.starts if which == "starts" else inst.goals
    return [[p, p] for p in poses]


@settings(
    max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
@given(seed=SEEDS)
def test_every_no_solution_answer_is_confirmed_independently(seed: int) -> None:
    _check_no_solution(seed)


@pytest.mark.slow
@settings(
    max_examples=400, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
@given(seed=SEEDS)
def test_many_no_solution_answers_are_confirmed_independently(seed: int) -> None:
    _check_no_solution(seed)


def _check_no_solution(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_obs = int(rng.integers(0, 90))
    discs = np.column_stack(
        [rng.uniform(0, SIZE, n_obs), rng.uniform(0, SIZE, n_obs), np.full(n_obs, 0.8)]
    )
    n = int(rng.integers(1, 4))
    poses: list = []
    for _ in range(2 * n):
        # mostly poses clear of the map (so that enclosed goals come up), some anywhere
        p = _free_pose(rng, discs, []) if rng.random() < 0.7 else None
        if p is None:
            p = tuple(float(v) for v in (*rng.uniform(1, SIZE - 1, 2), rng.uniform(-3, 3)))
        poses.append(p)
    if rng.random() < 0.3:
        # a ring of discs round car 0's goal, with 0, 1 or 2 of them left out: the inner disc
        # of the footprint passes only the double gap
        c = (float(rng.uniform(6, SIZE - 6)), float(rng.uniform(6, SIZE - 6)))
        ring = [
            (c[0] + 4.5 * math.cos(a), c[1] + 4.5 * math.sin(a), 0.8)
            for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)
        ]
        ring = ring[int(rng.integers(0, 3)) :]
        inner = np.hypot(discs[:, 0] - c[0], discs[:, 1] - c[1]) > 3.5
        discs = np.concatenate([discs[inner], np.array(ring)])
        poses[n] = (c[0], c[1], float(rng.uniform(-3, 3)))
    inst = _inst(poses[:n], poses[n:], discs, SIZE)
    try:
        sol = solve(inst, CAR, ClcbsSearchParams(time_limit=3.0))
    except ClcbsError as err:
        if err.reason == "no_solution":
            assert _proof_holds(inst, str(err).removeprefix("no_solution: ")), str(err)
        return
    assert validate_paths(inst, CAR, [p.poses for p in sol.paths]) == []
