"""CL-CBS search on small handmade instances with known answers, unsolvable instances, batches,
and random instances whose solutions must pass the independent validator."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from carpush_common.clcbs import (
    BENCHMARK,
    ClcbsSearchParams,
    Instance,
    find_conflict,
    solve,
    validate_paths,
)
from carpush_common.clcbs.collision import Footprint, Obstacles, footprint_boxes, motion_free
from carpush_common.clcbs.lowlevel import AgentTask, LowLevelPlanner
from carpush_common.clcbs.moving import DynamicContext
from carpush_common.clcbs.static_map import StaticMap
from carpush_common.errors import ClcbsError

FP = Footprint(2.0, 1.0, 2.0)
PARAMS = ClcbsSearchParams(time_limit=20.0)


def _inst(starts, goals, discs=(), bounds=(0.0, 0.0, 30.0, 30.0)) -> Instance:
    return Instance(
        starts=tuple(starts),
        goals=tuple(goals),
        bounds=bounds,
        discs=np.array(discs, dtype=float).reshape(-1, 3),
    )


def test_single_car_straight_ahead_costs_the_distance() -> None:
    inst = _inst([(5.0, 10.0, 0.0)], [(15.0, 10.0, 0.0)])
    sol = solve(inst, BENCHMARK, PARAMS)
    p = sol.paths[0]
    assert p.cost == pytest.approx(10.0, abs=1e-6)
    assert p.arrival == math.ceil(10.0 / BENCHMARK.step)
    assert all(k == 0.0 for k in p.curvatures) and all(v > 0 for v in p.lengths)
    assert p.poses[-1] == (15.0, 10.0, 0.0)


def test_single_car_behind_itself_reverses_when_allowed_and_loops_when_not() -> None:
    inst = _inst([(15.0, 15.0, 0.0)], [(11.0, 15.0, 0.0)])
    back = solve(inst, BENCHMARK, PARAMS).paths[0]
    assert all(v < 0 for v in back.lengths)  # straight back: 4 m at the reversing penalty
    assert back.cost == pytest.approx(4.0 * BENCHMARK.penalty_reversing, abs=1e-6)
    forward = dataclasses.replace(BENCHMARK, allow_reverse=False)
    loop = solve(inst, forward, PARAMS).paths[0]
    assert all(v >= 0 for v in loop.lengths)
    assert loop.travelled > 2 * math.pi * BENCHMARK.turning_radius  # a full loop at least
    assert validate_paths(inst, forward, [loop.poses]) == []


def test_head_on_cars_are_separated_and_the_paths_validate() -> None:
    # two cars facing each other on one line must swap ends: independent plans collide
    starts = [(4.0, 15.0, 0.0), (26.0, 15.0, math.pi)]
    goals = [(26.0, 15.0, 0.0), (4.0, 15.0, math.pi)]
    inst = _inst(starts, goals)
    smap = StaticMap(BENCHMARK, PARAMS, inst.bounds, inst.discs, inst.boxes)
    alone = [
        LowLevelPlanner(smap, AgentTask(s, g))
        .plan(DynamicContext(FP, [], [], 0.0, 1e-3), time.monotonic() + 10)
        .path
        for s, g in zip(starts, goals, strict=True)
    ]
    found = [p for p in alone if p is not None]
    assert len(found) == len(alone)
    assert find_conflict(FP, found, 0.0) is not None  # straight lines meet in the middle
    sol = solve(inst, BENCHMARK, PARAMS)
    assert sol.high_level_expanded > 1
    assert find_conflict(FP, list(sol.paths), 0.0) is None
    assert validate_paths(inst, BENCHMARK, [p.poses for p in sol.paths]) == []
    assert sol.cost > sum(p.cost for p in found)


@pytest.mark.parametrize(
    ("starts", "goals", "discs", "what"),
    [
        ([(5.0, 5.0, 0.0)], [(20.0, 20.0, 0.0)], [(21.0, 20.0, 0.8)], "goal"),
        ([(5.0, 5.0, 0.0)], [(20.0, 20.0, 0.0)], [(5.5, 5.0, 0.8)], "start"),
        ([(5.0, 5.0, 0.0), (6.0, 5.5, 0.3)], [(20.0, 5.0, 0.0), (20.0, 20.0, 0.0)], [], "starts"),
        ([(5.0, 5.0, 0.0), (5.0, 20.0, 0.0)], [(20.0, 20.0, 0.0), (21.0, 20.5, 0.0)], [], "goals"),
        ([(5.0, 5.0, 0.0)], [(35.0, 20.0, 0.0)], [], "goal"),  # goal out of the map (pose bounds)
        ([(5.0, 5.0, 0.0)], [(20.0, float("nan"), 0.0)], [], "finite"),  # NaN looks collision-free
    ],
)
def test_unsolvable_starts_and_goals_are_reported_at_once(starts, goals, discs, what) -> None:
    inst = _inst(starts, goals, discs)
    t0 = time.monotonic()
    with pytest.raises(ClcbsError) as err:
        solve(inst, BENCHMARK, PARAMS)
    assert err.value.reason == "no_solution"
    assert time.monotonic() - t0 < 0.5
    assert ("goal" in str(err.value)) or ("start" in str(err.value))
    assert what.rstrip("s") in str(err.value)


def test_enclosed_goal_is_proved_unreachable_quickly() -> None:
    # a ring of obstacle discs around the goal, too tight for the car's 1 m inner disc to pass
    ring = [
        (20 + 4.5 * math.cos(a), 20 + 4.5 * math.sin(a), 0.8)
        for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)
    ]
    inst = _inst([(5.0, 5.0, 0.0)], [(20.0, 20.0, 0.0)], ring)
    t0 = time.monotonic()
    with pytest.raises(ClcbsError) as err:
        solve(inst, BENCHMARK, PARAMS)
    assert err.value.reason == "no_solution" and "enclosed" in str(err.value)
    assert time.monotonic() - t0 < 1.0


def test_time_limit_is_reported_as_such() -> None:
    rng = np.random.default_rng(1)
    starts = [(3.0 + 5 * i, 3.0, math.pi / 2) for i in range(5)]
    goals = [(23.0 - 5 * i, 27.0, math.pi / 2) for i in range(5)]
    inst = _inst(starts, goals, [(float(x), float(y), 0.8) for x, y in rng.uniform(8, 22, (6, 2))])
    with pytest.raises(ClcbsError) as err:
        solve(inst, BENCHMARK, PARAMS, time_limit=0.01)
    assert err.value.reason == "time_limit"


def test_a_later_car_does_not_park_across_an_earlier_cars_path() -> None:
    # car 0 (planned first) drives along y = 15 and passes x = 20 late. Car 1 could reach its
    # goal, which straddles that line, in a few steps; planned against car 0's timed path it may
    # only arrive after car 0 has passed (the reference parks it there and car 0 drives through).
    starts = [(2.0, 15.0, 0.0), (20.0, 5.0, math.pi / 2)]
    goals = [(28.0, 15.0, 0.0), (20.0, 13.0, math.pi / 2)]
    inst = _inst(starts, goals)
    smap = StaticMap(BENCHMARK, PARAMS, inst.bounds, inst.discs, inst.boxes)
    free_ctx = DynamicContext(FP, [], [], 0.0, 1e-3)
    p0 = (
        LowLevelPlanner(smap, AgentTask(starts[0], goals[0]))
        .plan(free_ctx, time.monotonic() + 10)
        .path
    )
    assert p0 is not None
    goal_box = footprint_boxes(FP, np.array([goals[1]]))
    passing = [
        k
        for k in range(1, p0.arrival + 1)
        if not motion_free(FP, p0.motion(k), Obstacles(np.zeros((0, 3)), goal_box))
    ]
    assert passing and min(passing) > 3  # car 0 crosses car 1's goal, late
    alone = (
        LowLevelPlanner(smap, AgentTask(starts[1], goals[1]))
        .plan(free_ctx, time.monotonic() + 10)
        .path
    )
    assert alone is not None and alone.arrival < max(passing)
    ctx = DynamicContext(FP, [], [p0], 0.0, 1e-3)
    assert ctx.goal_ready(goals[1]) == max(passing)
    p1 = LowLevelPlanner(smap, AgentTask(starts[1], goals[1])).plan(ctx, time.monotonic() + 10).path
    assert p1 is not None and p1.arrival >= max(passing)
    assert validate_paths(inst, BENCHMARK, [p0.poses, p1.poses]) == []
    # and the batch mode of the solver gives a valid plan for the pair
    sol = solve(inst, BENCHMARK, dataclasses.replace(PARAMS, batch_size=1))
    assert validate_paths(inst, BENCHMARK, [p.poses for p in sol.paths]) == []


def _random_instance(
    rng: np.random.Generator, n: int, n_obs: int, size: float = 30.0
) -> Instance | None:
    discs = np.column_stack(
        [rng.uniform(0, size, n_obs), rng.uniform(0, size, n_obs), np.full(n_obs, 0.8)]
    )
    smap = StaticMap(BENCHMARK, PARAMS, (0.0, 0.0, size, size), discs, np.zeros((0, 5)))
    poses: list[tuple[float, float, float]] = []
    for _ in range(200):
        if len(poses) == 2 * n:
            break
        p = (
            float(rng.uniform(2, size - 2)),
            float(rng.uniform(2, size - 2)),
            float(rng.choice([0, 1.57, -1.57, 3.14])),
        )
        if not smap.pose_free(p):
            continue
        boxes = footprint_boxes(FP, np.array(poses)) if poses else np.zeros((0, 5))
        if poses and not motion_free(FP, (p, 0.0, 0.0), Obstacles(np.zeros((0, 3)), boxes), 0.5):
            continue
        poses.append(p)
    if len(poses) < 2 * n:
        return None
    return _inst(poses[:n], poses[n:], discs, (0.0, 0.0, size, size))


def test_random_solved_instances_pass_the_validator() -> None:
    rng = np.random.default_rng(2024)
    solved = 0
    for _ in range(6):
        inst = _random_instance(rng, 3, 6)
        if inst is None:
            continue
        try:
            sol = solve(inst, BENCHMARK, PARAMS, time_limit=10.0, validate=False)
        except ClcbsError:
            continue
        solved += 1
        assert validate_paths(inst, BENCHMARK, [p.poses for p in sol.paths]) == []
        for p, s, g in zip(sol.paths, inst.starts, inst.goals, strict=True):
            assert p.poses[0] == s and p.poses[-1] == g
    assert solved >= 4


def test_closed_set_keys_separate_every_cell_and_merge_within_one() -> None:
    from carpush_common.clcbs.static_map import closed_set_key

    rng = np.random.default_rng(9)
    seen: dict[tuple, tuple] = {}
    for _ in range(5000):
        cell = (
            int(rng.integers(-5, 300)),
            int(rng.integers(-5, 300)),
            int(rng.integers(0, 36)),
            int(rng.integers(0, 40)),
        )
        # a state anywhere inside the cell
        pose = (
            (cell[0] + rng.uniform(0.01, 0.99)) * 1.0,
            (cell[1] + rng.uniform(0.01, 0.99)) * 1.0,
            (cell[2] + rng.uniform(0.01, 0.99)) * 2 * math.pi / 36
            - 2 * math.pi * int(rng.integers(0, 2)),
        )
        k = closed_set_key(pose, cell[3], 1, 1.0, 36, 1000)
        assert k[:4] == cell and k[4:] == (1, 0)
        assert seen.setdefault(k, cell) == cell
    # steps beyond the cap share a key: nothing changes in time after it
    assert closed_set_key((1.5, 2.5, 0.1), 50, 1, 1.0, 36, 12) == closed_set_key(
        (1.5, 2.5, 0.1), 13, 1, 1.0, 36, 12
    )


def test_many_cars_fall_back_to_batches_when_all_at_once_runs_out() -> None:
    # head-on pair: all at once needs a second high-level node, which the bound forbids; the
    # fallback plans the cars one by one (the second around the first) and succeeds
    starts = [(4.0, 15.0, 0.0), (26.0, 15.0, math.pi)]
    goals = [(26.0, 15.0, 0.0), (4.0, 15.0, math.pi)]
    inst = _inst(starts, goals)
    strict = dataclasses.replace(PARAMS, high_level_max_nodes=1, fallback_batch_size=0)
    with pytest.raises(ClcbsError) as err:
        solve(inst, BENCHMARK, strict)
    assert err.value.reason == "budget"  # the node bound, not the time limit
    sol = solve(inst, BENCHMARK, dataclasses.replace(strict, fallback_batch_size=1))
    assert validate_paths(inst, BENCHMARK, [p.poses for p in sol.paths]) == []


def test_a_search_that_runs_out_of_coarse_cells_is_repeated_at_the_fine_resolution() -> None:
    # seed 339: 20 discs on a 20 m square; with the reference's 2.118 m cells the closed set
    # merges away the only poses that get through, the 1 m / 36-heading retry finds a path
    rng = np.random.default_rng(339)
    n = int(rng.integers(20, 60))
    discs = np.column_stack([rng.uniform(0, 20, n), rng.uniform(0, 20, n), np.full(n, 0.8)])
    start = (float(rng.uniform(2, 18)), float(rng.uniform(2, 18)), float(rng.uniform(-3, 3)))
    goal = (float(rng.uniform(2, 18)), float(rng.uniform(2, 18)), float(rng.uniform(-3, 3)))
    inst = _inst([start], [goal], discs, (0.0, 0.0, 20.0, 20.0))
    free_ctx = DynamicContext(FP, [], [], 0.0, 1e-3)
    coarse_only = dataclasses.replace(PARAMS, fine_xy_resolution=2.118, fine_heading_bins=9)
    results = []
    for params in (coarse_only, PARAMS):
        smap = StaticMap(BENCHMARK, params, inst.bounds, inst.discs, inst.boxes)
        planner = LowLevelPlanner(smap, AgentTask(start, goal))
        assert not planner.unreachable()
        results.append(planner.plan(free_ctx, time.monotonic() + 10))
    assert results[0].path is None and results[0].reason == "exhausted"
    path = results[1].path
    assert path is not None and results[1].expanded > results[0].expanded
    assert validate_paths(inst, BENCHMARK, [path.poses]) == []
