"""Dubins paths: lengths against OMPL's DubinsStateSpace, endpoints, sampling and pieces."""

from __future__ import annotations

import math

import numpy as np
import ompl.base as ob
import pytest

from carpush_common.curves.dubins import (
    WORDS,
    advance,
    dubins_all,
    dubins_distance,
    dubins_shortest,
)
from carpush_common.errors import CarpushError
from carpush_common.geometry import Pose, wrap_angle


def _random_pairs(n: int, seed: int) -> list[tuple[Pose, Pose]]:
    rng = np.random.default_rng(seed)
    pairs = []
    for i in range(n):
        x, y = rng.uniform(-5.0, 5.0, 2)
        start = (float(x), float(y), float(rng.uniform(-math.pi, math.pi)))
        # a third of the goals close to the start, where the CCC words (RLR, LRL) win
        spread = 1.0 if i % 3 == 0 else 5.0
        goal = (
            start[0] + float(rng.uniform(-spread, spread)),
            start[1] + float(rng.uniform(-spread, spread)),
            float(rng.uniform(-math.pi, math.pi)),
        )
        pairs.append((start, goal))
    return pairs


def _pose_close(a, b, tol: float) -> bool:
    return (
        abs(a[0] - b[0]) <= tol and abs(a[1] - b[1]) <= tol and abs(wrap_angle(a[2] - b[2])) <= tol
    )


@pytest.mark.parametrize("radius", [0.5, 1.8, 3.0])
def test_shortest_length_matches_ompl(radius: float) -> None:
    space = ob.DubinsStateSpace(radius)
    a, b = space.allocState(), space.allocState()
    words_seen = set()
    for start, goal in _random_pairs(600, seed=int(radius * 10)):
        a.setX(start[0])
        a.setY(start[1])
        a.setYaw(start[2])
        b.setX(goal[0])
        b.setY(goal[1])
        b.setYaw(goal[2])
        expected = space.distance(a, b)
        path = dubins_shortest(start, goal, radius)
        words_seen.add(path.word)
        assert path.length == pytest.approx(expected, rel=1e-6, abs=1e-9)
        assert dubins_distance(start, goal, radius) == pytest.approx(expected, rel=1e-6, abs=1e-9)
    # the sample exercises every word as the shortest at least once
    assert words_seen == set(WORDS)


def test_every_candidate_reaches_the_goal_exactly() -> None:
    for start, goal in _random_pairs(300, seed=7):
        paths = dubins_all(start, goal, 1.8)
        assert len(paths) >= 4  # the four CSC words always exist for distinct poses
        assert [p.length for p in paths] == sorted(p.length for p in paths)
        for path in paths:
            assert _pose_close(path.end, goal, 1e-9)
            assert _pose_close(path.sample(path.length), goal, 1e-9)
            assert _pose_close(path.sample(0.0), start, 1e-12)
            assert all(length >= 0.0 for length in path.lengths)


def test_pieces_chain_to_the_goal_with_the_right_kinds() -> None:
    start, goal = (1.0, -2.0, 0.3), (4.0, 1.5, -2.0)
    for path in dubins_all(start, goal, 1.2):
        pieces = path.pieces(keep_empty=True)
        assert [pc.kind[0].upper() for pc in pieces] == list(path.word)
        assert sum(pc.length for pc in pieces) == pytest.approx(path.length)
        pose = start
        for pc in pieces:
            assert _pose_close(pc.start, pose, 1e-12)
            assert pc.radius == (None if pc.kind == "straight" else 1.2)
            pose = pc.end
        assert _pose_close(pose, goal, 1e-9)


def test_straight_goal_is_a_pure_straight() -> None:
    path = dubins_shortest((0.0, 0.0, 0.0), (4.0, 0.0, 0.0), 1.8)
    assert path.lengths[1] == pytest.approx(4.0)
    assert path.lengths[0] == pytest.approx(0.0, abs=1e-12)
    assert path.lengths[2] == pytest.approx(0.0, abs=1e-12)
    assert [pc.kind for pc in path.pieces()] == ["straight"]


def test_quarter_turn_is_one_left_arc() -> None:
    r = 2.0
    path = dubins_shortest((0.0, 0.0, 0.0), (r, r, math.pi / 2), r)
    pieces = path.pieces()
    assert [pc.kind for pc in pieces] == ["left"]
    assert pieces[0].length == pytest.approx(math.pi * r / 2)


@pytest.mark.parametrize(
    ("goal", "kind", "turn"),
    [
        ((2.0, -2.0, -math.pi / 2), "right", math.pi / 2),
        ((-2.0, 2.0, -math.pi / 2), "left", 3 * math.pi / 2),
    ],
)
def test_goal_on_the_turning_circle_is_one_arc(goal, kind: str, turn: float) -> None:
    # the degenerate case where both turning circles coincide and the tangent has zero length
    pieces = dubins_shortest((0.0, 0.0, 0.0), goal, 2.0).pieces()
    assert [pc.kind for pc in pieces] == [kind]
    assert pieces[0].length == pytest.approx(turn * 2.0)


def test_samples_move_continuously_along_the_path() -> None:
    path = dubins_shortest((0.0, 0.0, 1.0), (0.5, 0.3, -2.5), 1.0)
    s = np.linspace(0.0, path.length, 2001)
    poses = path.sample_many(s)
    steps = np.hypot(np.diff(poses[:, 0]), np.diff(poses[:, 1]))
    ds = s[1] - s[0]
    assert np.all(steps <= ds * (1 + 1e-9))
    # heading changes by at most ds / radius per step
    dth = np.abs((np.diff(poses[:, 2]) + math.pi) % (2 * math.pi) - math.pi)
    assert np.all(dth <= ds / 1.0 + 1e-9)
    # each sample agrees with the scalar sampler and with advancing piece by piece
    for si in (0.0, path.lengths[0] * 0.5, path.lengths[0] + 1e-3, path.length):
        assert _pose_close(path.sample(si), tuple(path.sample_many(np.array([si]))[0]), 1e-12)
    first = path.pieces(keep_empty=True)[0]
    half = path.lengths[0] / 2
    assert _pose_close(path.sample(half), advance(first.start, first.curvature, half), 1e-12)


def test_sample_many_matches_advancing_piece_by_piece() -> None:
    rng = np.random.default_rng(11)
    for start, goal in _random_pairs(50, seed=12):
        for path in dubins_all(start, goal, 1.3):
            s = rng.uniform(0.0, path.length, 20)
            got = path.sample_many(s)
            for si, pose in zip(s, got, strict=True):
                offset = 0.0
                for pc in path.pieces(keep_empty=True):
                    if si <= offset + pc.length:
                        expected = advance(pc.start, pc.curvature, si - offset)
                        break
                    offset += pc.length
                assert _pose_close(tuple(pose), expected, 1e-9)


def test_limit_returns_the_shortest_words() -> None:
    start, goal = (0.0, 0.0, 0.0), (1.0, 0.5, 2.0)
    every = dubins_all(start, goal, 1.0)
    assert dubins_all(start, goal, 1.0, limit=2) == every[:2]
    assert dubins_all(start, goal, 1.0, limit=1)[0] == dubins_shortest(start, goal, 1.0)


def test_same_pose_is_length_zero() -> None:
    assert dubins_shortest((1.0, 2.0, 0.5), (1.0, 2.0, 0.5), 1.8).length == pytest.approx(0.0)


@pytest.mark.parametrize("radius", [0.0, -1.0, math.inf, math.nan])
def test_bad_radius_is_rejected(radius: float) -> None:
    with pytest.raises(CarpushError, match="radius"):
        dubins_shortest((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), radius)


def test_non_finite_pose_is_rejected() -> None:
    with pytest.raises(CarpushError, match="goal"):
        dubins_all((0.0, 0.0, 0.0), (math.nan, 0.0, 0.0), 1.0)
