"""Trial metrics: signed goal-frame errors, success within a tolerance, means and standard errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpush_common.errors import ScenarioError
from carpush_common.geometry import compose
from carpush_common.mission.metrics import (
    SuccessTolerance,
    goal_error,
    longest_run_above,
    mean_and_sem,
    score_trial,
    summarise,
)

TOL = SuccessTolerance(position=0.05, heading=0.1)


def test_signs_in_the_goal_frame() -> None:
    goal = (2.0, 1.0, math.pi / 2)  # heading +y: "along" is +y, "left" is -x
    e = goal_error((2.0, 1.03, math.pi / 2), goal)
    assert (e.along_m, e.lateral_m) == pytest.approx((0.03, 0.0))
    e = goal_error((1.96, 1.0, math.pi / 2 + 0.05), goal)
    assert e.lateral_m == pytest.approx(0.04)  # left of the goal heading is positive
    assert e.heading_rad == pytest.approx(0.05)  # counter-clockwise is positive
    assert e.distance_m == pytest.approx(0.04)


def test_object_sliding_outwards_in_a_left_turn_is_negative_like_the_papers_case_2() -> None:
    # the end of a left quarter turn about (0, R): outwards is away from the centre, +x here
    r = 2.0
    goal = (r, r, math.pi / 2)
    slid_out = (r + 0.05, r, math.pi / 2)
    assert goal_error(slid_out, goal).lateral_m == pytest.approx(-0.05)


@given(
    st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-3.14, 3.14)),
    st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-1.0, 1.0)),
)
def test_errors_are_the_offset_in_the_goal_frame(goal, offset) -> None:
    final = compose(goal, offset)
    e = goal_error(final, goal)
    assert (e.along_m, e.lateral_m, e.heading_rad) == pytest.approx(offset, abs=1e-9)
    assert e.distance_m == pytest.approx(math.hypot(offset[0], offset[1]), abs=1e-9)


def test_success_needs_the_goal_within_tolerance_and_a_finished_mission() -> None:
    goal = (4.0, 0.0, 0.0)
    near = (4.01, -0.02, 0.03)
    assert score_trial(near, goal, True, TOL).success
    assert not score_trial(near, goal, False, TOL).success  # mission failed: no success
    far = score_trial((4.0, -0.065, 0.0), goal, True, TOL)  # finished, 6.5 cm off
    assert far.finished and not far.success
    turned = score_trial((4.0, 0.0, 0.15), goal, True, TOL)
    assert not turned.success


def test_summary_means_and_standard_errors() -> None:
    goal = (0.0, 0.0, 0.0)
    lateral = [-0.02, -0.01, 0.0, 0.01, -0.03]
    outcomes = [score_trial((0.0, y, 0.0), goal, True, TOL) for y in lateral]
    outcomes.append(score_trial((0.0, 0.2, 0.0), goal, False, TOL))
    s = summarise(outcomes, TOL)
    everything = [*lateral, 0.2]
    assert s.trials == 6
    assert s.mean_lateral_m == pytest.approx(np.mean(everything))
    assert s.sem_lateral_m == pytest.approx(np.std(everything, ddof=1) / math.sqrt(6))
    assert s.finished_rate == pytest.approx(5 / 6) and s.success_rate == pytest.approx(5 / 6)
    assert s.mean_distance_m == pytest.approx(np.mean(np.abs(everything)))
    d = s.to_dict()
    assert d["success_tolerance_m"] == 0.05 and d["mean_lateral_error_m"] == s.mean_lateral_m


def test_empty_and_single_and_bad_input() -> None:
    assert mean_and_sem([]) == (None, None)
    assert mean_and_sem([0.3]) == (0.3, None)  # one trial: no standard error
    s = summarise([], TOL)
    assert s.trials == 0 and s.mean_lateral_m is None and s.success_rate == 0.0
    with pytest.raises(ValueError, match="finite"):
        goal_error((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(ScenarioError, match="position"):
        SuccessTolerance(position=0.0)


def test_longest_run_above_counts_the_longest_streak_of_any_column() -> None:
    gap = np.array([[0.0, 0.01], [0.02, 0.01], [0.02, 0.0], [0.02, 0.01], [0.0, 0.01]])
    assert longest_run_above(gap, 0.005, 0.05) == pytest.approx(0.15)  # column 0, rows 1-3
    assert longest_run_above(gap, 0.015, 0.05) == pytest.approx(0.15)
    assert longest_run_above(gap, 0.05, 0.05) == 0.0
    assert longest_run_above(gap[:, 1], 0.005, 0.1) == pytest.approx(0.2)  # one column
    assert longest_run_above(np.zeros((0, 2)), 0.0, 0.05) == 0.0
