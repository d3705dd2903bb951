"""The "car does not follow its commands" rule (carpush_common/fleet/following.py): commanded against
measured speed, on scripted streams of commands and states."""

from __future__ import annotations

import pytest

from carpush_common.errors import ScenarioError
from carpush_common.fleet.following import FollowCheck, FollowParams


def drive(
    check: FollowCheck, car: int, cmd: float, measured: float, t0: float, t1: float, dt=0.05
) -> float:
    """Command ``cmd`` and report ``measured`` for car ``car`` every ``dt`` s from ``t0`` to
    ``t1``; the last time fed."""
    t = t0
    while t <= t1 + 1e-9:
        check.commanded(car, cmd, t)
        check.measured(car, measured, t + 0.01)
        t += dt
    return t - dt + 0.01


def test_a_car_that_follows_is_never_named() -> None:
    check = FollowCheck(2)
    t = drive(check, 0, 0.3, 0.29, 0.0, 5.0)
    drive(check, 1, -0.3, -0.28, 0.0, 5.0)
    assert check.verdict(t) is None


def test_a_car_standing_still_under_a_command_is_named_after_the_hold() -> None:
    p = FollowParams()
    check = FollowCheck(2, p)
    drive(check, 0, 0.3, 0.3, 0.0, 2.0)
    drive(check, 1, 0.3, 0.3, 0.0, 1.0)
    first = 1.05 + 0.01  # the first sample that disagrees
    t = drive(check, 1, 0.3, 0.0, 1.05, 1.05 + p.hold - 0.06)
    assert check.verdict(t) is None  # not yet: shorter than the hold
    t = drive(check, 1, 0.3, 0.0, 1.05, 1.05 + p.hold + 0.05)
    reason = check.verdict(t)
    assert reason is not None and reason.startswith("car_not_following: car/1 ")
    assert "0.30 m/s" in reason and check.verdict(first + p.hold + 1e-6) is not None


def test_start_from_rest_at_the_cars_acceleration_is_not_a_fault() -> None:
    check = FollowCheck(1)
    t = 0.0
    v = 0.0
    while t < 2.0:  # 2.5 m/s^2 to 0.3 m/s, the state 0.05 s behind
        check.commanded(0, 0.3, t)
        check.measured(0, v, t + 0.05)
        assert check.verdict(t + 0.05) is None, t
        v = min(0.3, v + 2.5 * 0.02)
        t += 0.02
    # the start disagreed for the state's 0.05 s latency, no longer
    assert 0.0 < check.longest()[0] <= 0.06
    check.reset()
    assert check.longest() == [0.0]


def test_a_car_that_never_started_is_named_after_the_start_hold_then_the_hold() -> None:
    p = FollowParams()
    check = FollowCheck(1, p)
    t = drive(check, 0, 0.3, 0.0, 0.0, p.start_hold - 0.1)  # held from the start
    assert check.verdict(t) is None and check.longest()[0] > p.hold
    t = drive(check, 0, 0.3, 0.0, t, p.start_hold + 0.1)
    assert (check.verdict(t) or "").startswith("car_not_following: car/0 ")
    check.reset()  # a new mission: it starts, follows, then is held
    t = drive(check, 0, 0.3, 0.3, 0.0, 1.0)
    t = drive(check, 0, 0.3, 0.0, t + 0.04, t + p.hold + 0.1)
    assert check.verdict(t) is not None


def test_the_wrong_way_or_far_too_slow_disagrees_slower_commands_are_not_judged() -> None:
    check = FollowCheck(1)
    t = drive(check, 0, 0.3, -0.2, 0.0, 1.0)
    assert check.verdict(t) is not None
    check.reset()
    t = drive(check, 0, -0.4, -0.05, 0.0, 1.0)  # backwards at an eighth of the command
    assert check.verdict(t) is not None
    check.reset()
    t = drive(check, 0, 0.1, 0.0, 0.0, 1.0)  # below min_command: creeping is not judged
    assert check.verdict(t) is None


def test_an_agreeing_sample_or_a_stale_command_ends_the_disagreement() -> None:
    check = FollowCheck(1)
    drive(check, 0, 0.3, 0.0, 0.0, 0.15)
    check.measured(0, 0.3, 0.2)  # it moves after all
    t = drive(check, 0, 0.3, 0.0, 0.25, 0.4)
    assert check.verdict(t) is None
    check.reset()
    check.commanded(0, 0.3, 0.0)
    for k in range(1, 30):  # the controller went quiet: its last command is no command
        check.measured(0, 0.0, 0.35 + 0.05 * k)
    assert check.verdict(2.0) is None


def test_bad_input_is_ignored_and_bad_parameters_are_refused() -> None:
    check = FollowCheck(1)
    check.commanded(5, 0.3, 0.0)
    check.measured(-1, 0.0, 0.0)
    check.commanded(0, float("nan"), 0.0)
    check.measured(0, float("inf"), 0.1)
    assert check.verdict(1.0) is None
    with pytest.raises(ScenarioError, match="hold"):
        FollowParams(hold=0.0)
    with pytest.raises(ScenarioError, match="ratio"):
        FollowParams(ratio=2.0)
