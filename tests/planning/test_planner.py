"""Hybrid A* object planner: segments, swept-footprint collision freedom, failures, budgets."""

from __future__ import annotations

import dataclasses
import itertools
import math
import time

import numpy as np
import pytest

from carpush_common.config import ObjectSpec, Obstacle, PlannerParams, Scenario
from carpush_common.errors import PlanningError
from carpush_common.geometry import (
    FloatArray,
    centered_rectangle,
    circle_polygon_overlap,
    integrate_twist,
    polygons_overlap,
    transform_points,
    wrap_angle,
)
from carpush_common.planning.planner import (
    PathPlan,
    _Collider,
    formation_footprint,
    plan_object_path,
    reference_offset,
)

R = 1.8  # m, r_min_object while mechanics is not wired in


def make(
    goal=(4.0, 0.0, 0.0),
    start=(0.0, 0.0, 0.0),
    bounds=(-1.0, -2.0, 6.0, 2.0),
    obstacles=(),
    **planner,
) -> Scenario:
    """A two-car scenario; forward-only pushes from the rear face unless ``face_changes=True``
    (tests/planning/test_face_changes.py covers both faces)."""
    planner.setdefault("face_changes", False)
    return Scenario(
        name="t",
        object=ObjectSpec(start=start, goal=goal),
        bounds=bounds,
        obstacles=tuple(obstacles),
        planner=PlannerParams(**planner),
    )


def box(x: float, y: float, sx: float, sy: float, yaw: float = 0.0) -> Obstacle:
    return Obstacle(kind="box", center=(x, y), size=(sx, sy), yaw=yaw)


def circle(x: float, y: float, r: float) -> Obstacle:
    return Obstacle(kind="circle", center=(x, y), radius=r)


def wall_scenario() -> Scenario:
    # a wall across the straight line with one gap wide enough for the formation near the top
    return make(
        start=(-2.0, 0.0, 0.0),
        goal=(8.0, 0.0, 0.0),
        bounds=(-3.0, -3.0, 9.5, 3.5),
        obstacles=[box(3.0, -1.0, 0.3, 4.0), box(3.0, 3.05, 0.3, 0.9), circle(5.0, -1.5, 0.4)],
    )


def sampled_object_poses(plan: PathPlan, step: float) -> list[tuple[float, float, float]]:
    poses = []
    for seg in plan.segments:
        n = max(1, math.ceil(seg.duration * seg.twist[0] / step))
        for t in np.linspace(0.0, seg.duration, n + 1):
            poses.append(integrate_twist(seg.start_pose, seg.twist, float(t)))
    return poses


def assert_swept_footprint_free(scenario: Scenario, plan: PathPlan, step: float = 0.01) -> None:
    """Independent check with geometry's polygon tests at fine spacing of the reference point."""
    footprint = formation_footprint(scenario)
    obstacles: list[FloatArray | tuple[tuple[float, float], float]] = []
    for o in scenario.obstacles:
        if o.kind == "box":
            obstacles.append(transform_points((*o.center, o.yaw), centered_rectangle(*o.size)))
        else:
            obstacles.append((o.center, o.radius))
    xmin, ymin, xmax, ymax = scenario.bounds
    for pose in sampled_object_poses(plan, step):
        for poly in footprint:
            world = transform_points(pose, poly)
            assert np.all(world[:, 0] >= xmin) and np.all(world[:, 0] <= xmax), pose
            assert np.all(world[:, 1] >= ymin) and np.all(world[:, 1] <= ymax), pose
            for ob in obstacles:
                if isinstance(ob, tuple):
                    assert not circle_polygon_overlap(ob[0], ob[1], world), (pose, ob)
                else:
                    assert not polygons_overlap(world, ob), (pose, ob)


def assert_consistent(scenario: Scenario, plan: PathPlan, exact_goal: bool = True) -> None:
    segs = plan.segments
    assert segs, "a plan has at least one segment"
    assert segs[0].start_pose == pytest.approx(scenario.object.start)
    speed = scenario.robots.car.push_speed
    x_axle = reference_offset(scenario)
    for a, b in itertools.pairwise(segs):
        assert a.end_pose == b.start_pose
        assert a.kind != b.kind, "same-kind neighbours are merged"
    for seg in segs:
        end = integrate_twist(seg.start_pose, seg.twist, seg.duration)
        assert end[:2] == pytest.approx(seg.end_pose[:2], abs=1e-6)
        assert abs(wrap_angle(end[2] - seg.end_pose[2])) < 1e-6
        assert seg.length > 0.0 and seg.wrench is None and seg.contacts == ()
        assert seg.twist[0] == pytest.approx(speed)
        if seg.kind == "straight":
            assert seg.radius is None and seg.twist[1:] == (0.0, 0.0)
        else:
            omega = speed / R if seg.kind == "left" else -speed / R
            assert seg.twist[2] == pytest.approx(omega)
            assert seg.twist[1] == pytest.approx(-omega * x_axle)
            assert seg.radius == pytest.approx(math.hypot(R, x_axle))
    goal = scenario.object.goal
    end = segs[-1].end_pose
    if exact_goal:
        assert end[:2] == pytest.approx(goal[:2], abs=1e-9)
        assert abs(wrap_angle(end[2] - goal[2])) < 1e-9
    else:
        p = scenario.planner
        assert math.hypot(end[0] - goal[0], end[1] - goal[1]) <= p.goal_tolerance_xy + 1e-9
        assert abs(wrap_angle(end[2] - goal[2])) <= p.goal_tolerance_heading + 1e-9


def test_straight_push_is_one_straight_segment() -> None:
    sc = make()
    plan = plan_object_path(sc, R)
    assert len(plan.segments) == 1
    seg = plan.segments[0]
    assert seg.kind == "straight"
    assert seg.length == pytest.approx(4.0)
    assert seg.start_pose == pytest.approx((0.0, 0.0, 0.0))
    assert seg.end_pose == pytest.approx((4.0, 0.0, 0.0))
    assert plan.length == pytest.approx(4.0)
    assert plan.used_analytic
    assert_consistent(sc, plan)


def test_left_turn_uses_left_arcs_of_the_formation_radius() -> None:
    # a quarter turn to the left whose reference point ends on the turning circle
    x_axle = -0.05 - 0.378
    ref_goal = (x_axle + R, R, math.pi / 2)  # the reference point starts at (x_axle, 0)
    goal = (ref_goal[0], ref_goal[1] - x_axle, math.pi / 2)  # object centre ahead of the axle line
    sc = make(goal=goal, bounds=(-1.5, -1.5, 3.5, 3.5))
    plan = plan_object_path(sc, R)
    assert [s.kind for s in plan.segments] == ["left"]
    seg = plan.segments[0]
    rho = math.hypot(R, x_axle)
    assert seg.radius == pytest.approx(rho)
    assert seg.length == pytest.approx(math.pi / 2 * rho)
    assert seg.twist[2] == pytest.approx(sc.robots.car.push_speed / R)
    assert_consistent(sc, plan)
    assert_swept_footprint_free(sc, plan)


def test_right_turn_goal_turns_right() -> None:
    sc = make(goal=(3.0, -3.0, -math.pi / 2), bounds=(-1.5, -4.5, 5.0, 1.5))
    plan = plan_object_path(sc, R)
    kinds = [s.kind for s in plan.segments]
    assert "right" in kinds and "left" not in kinds
    assert_consistent(sc, plan)
    assert_swept_footprint_free(sc, plan)


def test_path_avoids_a_wall_and_stays_in_bounds() -> None:
    sc = wall_scenario()
    plan = plan_object_path(sc, R)
    assert plan.expansions > 0, "the direct Dubins path is blocked, so the search must run"
    assert_consistent(sc, plan, exact_goal=plan.used_analytic)
    assert_swept_footprint_free(sc, plan)
    # it really goes through the gap, above the wall
    assert max(p[1] for p in sampled_object_poses(plan, 0.05)) > 1.2


def test_path_respects_the_clearance() -> None:
    sc = wall_scenario()
    plan = plan_object_path(sc, R)
    col = _Collider(sc, reference_offset(sc))
    x_axle = reference_offset(sc)
    ref = []
    for pose in sampled_object_poses(plan, 0.01):
        c, s = math.cos(pose[2]), math.sin(pose[2])
        ref.append((pose[0] + c * x_axle, pose[1] + s * x_axle, pose[2]))
    assert not col.collides(np.array(ref), sc.planner.clearance - 1e-9).any()


def test_collider_agrees_with_polygon_overlap() -> None:
    rng = np.random.default_rng(3)
    obstacles = []
    for _ in range(4):
        (x, y), (sx, sy) = rng.uniform(-2, 2, 2), rng.uniform(0.1, 1.0, 2)
        obstacles.append(box(x, y, sx, sy, rng.uniform(-3, 3)))
    for _ in range(3):
        x, y = rng.uniform(-2, 2, 2)
        obstacles.append(circle(x, y, rng.uniform(0.05, 0.5)))
    sc = make(bounds=(-10, -10, 10, 10), goal=(1.0, 0.0, 0.0), obstacles=[])
    sc = dataclasses.replace(sc, obstacles=tuple(obstacles))
    x_axle = reference_offset(sc)
    col = _Collider(sc, x_axle)
    poses = np.column_stack([rng.uniform(-3, 3, (400, 2)), rng.uniform(-math.pi, math.pi, 400)])
    got = col.hits_obstacle(poses, 0.0)
    footprint = formation_footprint(sc)
    n_hit = 0
    for pose, hit in zip(poses, got, strict=True):
        obj_pose = (
            pose[0] - math.cos(pose[2]) * x_axle,
            pose[1] - math.sin(pose[2]) * x_axle,
            pose[2],
        )
        expected = False
        for poly in footprint:
            world = transform_points(obj_pose, poly)
            for o in obstacles:
                if o.kind == "box":
                    other = transform_points((*o.center, o.yaw), centered_rectangle(*o.size))
                    expected |= polygons_overlap(world, other)
                else:
                    expected |= circle_polygon_overlap(o.center, o.radius, world)
        assert hit == expected, pose
        n_hit += int(expected)
    assert 40 < n_hit < 360, "the sample has both hits and misses"


def test_formation_footprint_covers_object_and_cars() -> None:
    sc = make()
    obj, cars = formation_footprint(sc)
    car = sc.robots.car
    assert obj.min(axis=0) == pytest.approx((-0.05, -0.4))
    assert obj.max(axis=0) == pytest.approx((0.05, 0.4))
    assert cars.max(axis=0)[0] == pytest.approx(-0.05)
    assert cars.max(axis=0)[0] - cars.min(axis=0)[0] == pytest.approx(car.length)
    assert cars.max(axis=0)[1] >= 0.4 + (car.chassis_width - car.bumper_width) / 2 - 1e-12
    # the reference point (rear axle line) lies inside the car band
    assert cars.min(axis=0)[0] <= reference_offset(sc) <= cars.max(axis=0)[0]


def test_search_can_end_within_the_goal_tolerances() -> None:
    # with (practically) no Dubins shots the search itself has to reach the goal region
    sc = make(
        goal=(4.0, 1.5, 0.0),
        bounds=(-1.0, -2.5, 7.0, 3.0),
        obstacles=[circle(2.5, 0.8, 0.2)],
        analytic_every=10**6,
        goal_tolerance_xy=0.15,
        goal_tolerance_heading=0.1,
    )
    plan = plan_object_path(sc, R)
    assert not plan.used_analytic and plan.expansions > 0
    assert_consistent(sc, plan, exact_goal=False)
    assert_swept_footprint_free(sc, plan)


def test_goal_inside_an_obstacle() -> None:
    sc = make(obstacles=[box(4.0, 0.0, 0.5, 0.5)])
    with pytest.raises(PlanningError) as err:
        plan_object_path(sc, R)
    assert err.value.reason == "goal_in_collision"


def test_start_inside_an_obstacle() -> None:
    sc = make(obstacles=[circle(-0.3, 0.0, 0.1)])
    with pytest.raises(PlanningError) as err:
        plan_object_path(sc, R)
    assert err.value.reason == "start_in_collision"


def test_goal_footprint_outside_the_arena() -> None:
    sc = make(goal=(5.98, 0.0, 0.0))  # the front face would stick out of the arena
    with pytest.raises(PlanningError) as err:
        plan_object_path(sc, R)
    assert err.value.reason == "out_of_bounds"


def test_enclosed_goal_is_unreachable_quickly() -> None:
    walls = [
        box(4.0, 1.5, 2.6, 0.2),
        box(4.0, -1.5, 2.6, 0.2),
        box(2.8, 0.0, 0.2, 3.2),
        box(5.2, 0.0, 0.2, 3.2),
    ]
    sc = make(bounds=(-1.0, -3.0, 7.0, 3.0), obstacles=walls)
    t0 = time.perf_counter()
    with pytest.raises(PlanningError) as err:
        plan_object_path(sc, R)
    assert err.value.reason == "unreachable"
    assert time.perf_counter() - t0 < 2.0


def test_dead_end_exhausts_the_open_set() -> None:
    # the formation starts in a pocket just wider than itself, facing a wall: forward-only it
    # can never leave, though a point could (the pocket opens behind it)
    pocket = [box(0.3, 0.0, 0.2, 1.2), box(-0.2, 0.6, 1.2, 0.2), box(-0.2, -0.6, 1.2, 0.2)]
    sc = make(goal=(4.0, 1.0, 0.0), bounds=(-1.5, -2.0, 6.0, 2.0), obstacles=pocket, clearance=0.0)
    t0 = time.perf_counter()
    with pytest.raises(PlanningError) as err:
        plan_object_path(sc, R)
    assert err.value.reason == "unreachable"
    assert time.perf_counter() - t0 < 2.0


def test_tiny_expansion_budget_is_exhausted() -> None:
    sc = dataclasses.replace(
        wall_scenario(), planner=PlannerParams(max_expansions=3, face_changes=False)
    )
    with pytest.raises(PlanningError) as err:
        plan_object_path(sc, R)
    assert err.value.reason == "budget_exhausted"
    assert "3 expansions" in str(err.value)


def test_time_limit_is_honoured() -> None:
    sc = dataclasses.replace(
        wall_scenario(), planner=PlannerParams(time_limit=0.01, face_changes=False)
    )
    t0 = time.perf_counter()
    with pytest.raises(PlanningError) as err:
        plan_object_path(sc, R)
    assert err.value.reason == "budget_exhausted"
    assert time.perf_counter() - t0 < 0.5


def test_time_limit_bounds_the_set_up_of_a_huge_map() -> None:
    rng = np.random.default_rng(5)
    posts = [circle(float(x), float(y), 0.05) for x, y in rng.uniform(10.0, 60.0, (3000, 2))]
    sc = make(bounds=(-1.0, -2.0, 60.0, 60.0), obstacles=posts, time_limit=0.05)
    t0 = time.perf_counter()
    with pytest.raises(PlanningError) as err:
        plan_object_path(sc, R)
    assert err.value.reason == "budget_exhausted"
    assert time.perf_counter() - t0 < 1.0


def test_start_equal_to_goal_is_an_empty_plan() -> None:
    sc = make(goal=(0.0, 0.0, 0.0))
    plan = plan_object_path(sc, R)
    assert plan.segments == () and plan.length == 0.0


def test_params_argument_overrides_the_scenario() -> None:
    sc = wall_scenario()
    with pytest.raises(PlanningError):
        plan_object_path(sc, R, PlannerParams(max_expansions=2, face_changes=False))
    assert plan_object_path(sc, R).segments


@pytest.mark.parametrize("radius", [0.0, -1.0, math.nan])
def test_bad_radius_is_rejected(radius: float) -> None:
    with pytest.raises(PlanningError, match="r_min_object"):
        plan_object_path(make(), radius)
