"""Reeds-Shepp and Dubins distances against OMPL, and the swept collision checks against dense
sampling and the project's polygon tests."""

from __future__ import annotations

import math
import random

import numpy as np
import ompl.base as ob
import pytest

from carpush_common.clcbs.collision import (
    Footprint,
    Obstacles,
    box_box_clearance,
    box_disc_clearance,
    footprint_boxes,
    motion_free,
    motion_overlap,
    motion_poses,
    swept_cover,
)
from carpush_common.curves.dubins import dubins_shortest
from carpush_common.curves.reeds_shepp import path_end, path_length, reeds_shepp_all
from carpush_common.geometry import (
    centered_rectangle,
    circle_polygon_overlap,
    point_polygon_distance,
    polygons_overlap,
    transform_points,
    wrap_angle,
)

FP = Footprint(front=2.0, back=1.0, width=2.0)


def _ompl(space: type, radius: float, a: tuple, b: tuple) -> float:
    s = space(radius)
    x, y = s.allocState(), s.allocState()
    x.setX(a[0]), x.setY(a[1]), x.setYaw(a[2])
    y.setX(b[0]), y.setY(b[1]), y.setYaw(b[2])
    return float(s.distance(x, y))


def _random_pair(rng: random.Random, span: float) -> tuple[tuple, tuple]:
    a = (rng.uniform(-span, span), rng.uniform(-span, span), rng.uniform(-math.pi, math.pi))
    if rng.random() < 0.4:  # close pairs exercise the CCC and CCCC words
        b = (a[0] + rng.uniform(-2, 2), a[1] + rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi))
    else:
        b = (rng.uniform(-span, span), rng.uniform(-span, span), rng.uniform(-math.pi, math.pi))
    return a, b


def test_reeds_shepp_matches_ompl_and_reaches_the_goal() -> None:
    rng = random.Random(7)
    for radius in (3.0, 0.89):
        for _ in range(400):
            a, b = _random_pair(rng, 8.0 * radius)
            paths = reeds_shepp_all(a, b, radius)
            assert paths, (a, b)
            best = paths[0]
            assert path_length(best) == pytest.approx(
                _ompl(ob.ReedsSheppStateSpace, radius, a, b), abs=1e-6
            )
            end = path_end(a, best, radius)
            assert math.hypot(end[0] - b[0], end[1] - b[1]) < 1e-6
            assert abs(wrap_angle(end[2] - b[2])) < 1e-6


def test_reeds_shepp_of_a_pure_reverse_is_straight_back() -> None:
    path = reeds_shepp_all((0.0, 0.0, 0.0), (-4.0, 0.0, 0.0), 3.0)[0]
    assert len(path) == 1 and path[0][0] == 0 and path[0][1] == pytest.approx(-4.0)


def test_dubins_used_for_forward_only_cars_matches_ompl() -> None:
    rng = random.Random(3)
    for _ in range(300):
        a, b = _random_pair(rng, 20.0)
        d = dubins_shortest(a, b, 3.0).length
        assert d == pytest.approx(_ompl(ob.DubinsStateSpace, 3.0, a, b), abs=1e-6)


def _poly(box: np.ndarray) -> np.ndarray:
    return transform_points(box[:3], centered_rectangle(2 * box[3], 2 * box[4]))


def test_box_clearances_agree_with_polygon_tests() -> None:
    rng = np.random.default_rng(11)
    for _ in range(500):
        a = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-4, 4), *rng.uniform(0.2, 2, 2)])
        b = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-4, 4), *rng.uniform(0.2, 2, 2)])
        pa, pb = _poly(a), _poly(b)
        gap = float(box_box_clearance(a, b))
        assert (gap <= 0.0) == polygons_overlap(pa, pb)
        if gap > 0:  # a lower bound of the true distance (attained at a vertex for convex shapes)
            true = min(
                min(point_polygon_distance(v, pb) for v in pa),
                min(point_polygon_distance(v, pa) for v in pb),
            )
            assert gap <= true + 1e-9
        disc = np.array([*rng.uniform(-3, 3, 2), rng.uniform(0.1, 1.0)])
        d = float(box_disc_clearance(a, disc))
        assert (d <= 0.0) == circle_polygon_overlap(disc[:2], disc[2], pa)
        if d > 0:
            assert d == pytest.approx(point_polygon_distance(disc[:2], pa) - disc[2], abs=1e-9)


def _dense_min_clearance(motion: tuple, obs: Obstacles, n: int = 2000) -> float:
    poses = motion_poses(motion, np.linspace(0.0, 1.0, n))
    boxes = footprint_boxes(FP, poses)
    vals = [np.inf]
    if obs.discs.shape[0]:
        vals.append(box_disc_clearance(boxes[:, None, :], obs.discs[None]).min())
    if obs.boxes.shape[0]:
        vals.append(box_box_clearance(boxes[:, None, :], obs.boxes[None]).min())
    return float(min(vals))


def test_swept_check_catches_an_obstacle_cut_between_steps() -> None:
    # a benchmark left-turn primitive: both end poses clear this 0.8 m disc by 2 cm, yet the
    # body cuts 0.45 m into it mid-step (the reference's step-only check accepts this motion)
    disc = np.array([[3.15, -0.65, 0.8]])
    obs = Obstacles(disc, np.zeros((0, 5)))
    motion = ((0.0, 0.0, 0.0), 1 / 3, 2.118)
    ends = footprint_boxes(FP, motion_poses(motion, np.array([0.0, 1.0])))
    assert box_disc_clearance(ends, disc[0]).min() > 0.02
    assert not motion_free(FP, motion, obs)
    hit = motion_overlap(FP, motion, obs)
    assert hit is not None and 0.0 < hit.tau < 1.0
    assert hit.depth == pytest.approx(-_dense_min_clearance(motion, obs), abs=5e-3)
    assert hit.depth > 0.4


def test_swept_check_agrees_with_dense_sampling_on_random_motions() -> None:
    rng = np.random.default_rng(5)
    checked_free = checked_hit = 0
    for _ in range(300):
        kappa = float(rng.choice([1 / 3, 0.0, -1 / 3]))
        length = float(rng.choice([2.118, -2.118, 1.0]))
        motion = ((0.0, 0.0, float(rng.uniform(-3, 3))), kappa, length)
        discs = np.column_stack([rng.uniform(-5, 5, 4), rng.uniform(-5, 5, 4), np.full(4, 0.8)])
        boxes = np.array([[*rng.uniform(-5, 5, 2), rng.uniform(-3, 3), 0.6, 0.3]])
        obs = Obstacles(discs, boxes)
        dense = _dense_min_clearance(motion, obs)
        free = motion_free(FP, motion, obs, tol=1e-3)
        if dense <= 0.0:
            assert not free  # never accepts an overlap
            checked_hit += 1
        elif dense > 2e-3:
            assert free  # exact up to the tolerance (SAT gap counts as distance for boxes)
            checked_free += 1
    assert checked_free > 50 and checked_hit > 50


def test_moving_cars_that_cross_paths_are_caught_even_if_steps_are_clear() -> None:
    # two cars cross an intersection in the same step; at both step ends they are far apart
    a = ((-4.0, 0.0, 0.0), 0.0, 8.0)
    b = ((0.0, -4.5, math.pi / 2), 0.0, 8.0)
    ends_a = footprint_boxes(FP, motion_poses(a, np.array([0.0, 1.0])))
    ends_b = footprint_boxes(FP, motion_poses(b, np.array([0.0, 1.0])))
    assert box_box_clearance(ends_a, ends_b).min() > 0.0
    obs = Obstacles(np.zeros((0, 3)), np.zeros((0, 5)), None, [b])
    assert not motion_free(FP, a, obs)
    # the same crossing one step apart in time is fine: the other car waits clear of the crossing
    wait_b = ((0.0, -4.5, math.pi / 2), 0.0, 0.0)
    assert motion_free(FP, a, Obstacles(np.zeros((0, 3)), np.zeros((0, 5)), None, [wait_b]))


def test_swept_cover_contains_every_intermediate_footprint() -> None:
    motion = ((1.0, 2.0, 0.3), 1 / 3, 2.118)
    cover = swept_cover(FP, motion)
    for tau in np.linspace(0, 1, 101):
        pose = motion_poses(motion, np.array([tau]))[0]
        corners = FP.corners(pose)
        for c in corners:
            inside = False
            for b in cover:
                local = transform_points((0.0, 0.0, -b[2]), np.array([[c[0] - b[0], c[1] - b[1]]]))[
                    0
                ]
                if abs(local[0]) <= b[3] + 1e-9 and abs(local[1]) <= b[4] + 1e-9:
                    inside = True
            assert inside
