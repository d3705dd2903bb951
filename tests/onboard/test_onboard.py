"""The onboard adapter's pure logic: watchdog, e-stop latch, limits, pose conversion, rejects."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpush_common.config import CarModel
from carpush_common.errors import DecodeError, ScenarioError
from carpush_common.fleet import messages as msg
from carpush_common.fleet.safety import SafetyParams
from carpush_common.onboard.driver import (
    ObjectTracker,
    OnboardDriver,
    OnboardParams,
    clamp_command,
    planar_pose,
    yaw_of_quaternion,
)

MUSHR = CarModel()
VESC = CarModel(min_speed=0.26)


def quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


# a lease that never lapses on its own, for the tests of everything else
FOREVER = SafetyParams(lease_timeout=1e6, lease_timeout_lockstep=1e6, stall_threshold=1e6)
LEASE = 1000


def driver(car: CarModel = MUSHR, **kw: float) -> OnboardDriver:
    """A driver holding a live mission lease (LEASE) that does not lapse."""
    d = OnboardDriver(car, OnboardParams(**kw), FOREVER)
    assert d.heartbeat("m", LEASE, True, now=-1.0) == "started"
    return d


# --------------------------------------------------------------------------------------------
# parameters


def test_params_refuse_a_rate_the_mux_would_time_out_on() -> None:
    with pytest.raises(ScenarioError, match="output_rate"):
        OnboardParams(output_rate=10.0)
    with pytest.raises(ScenarioError, match="command_timeout"):
        OnboardParams(command_timeout=0.0)
    assert OnboardParams().output_rate >= 20.0
    assert driver().period == pytest.approx(1.0 / 50.0)


# --------------------------------------------------------------------------------------------
# watchdog


def test_fresh_command_is_driven_and_goes_stale_after_the_timeout() -> None:
    d = driver()
    assert d.command(0.5, 0.1, now=10.0)
    out = d.output(10.0)
    assert (out.speed, out.steer, out.reason, out.safety) == (0.5, 0.1, "command", False)
    assert d.output(10.2).reason == "command"  # exactly at the timeout: still fresh
    stale = d.output(10.2001)
    assert stale.speed == 0.0 and stale.reason == "stale" and not stale.safety
    assert stale.steer == 0.1  # steering held, only the speed drops
    assert d.command(0.3, -0.2, now=10.3)
    assert d.output(10.35).speed == 0.3
    c = d.counters
    assert c.commands == 2 and c.stale_outputs == 1 and c.outputs == 4


def test_no_command_yet_means_zero() -> None:
    d = driver(command_timeout=0.5)
    out = d.output(0.0)
    assert out.speed == 0.0 and out.reason == "idle"


def test_custom_timeout() -> None:
    d = driver(command_timeout=0.05)
    d.command(0.4, 0.0, now=1.0)
    assert d.output(1.04).speed == 0.4
    assert d.output(1.06).speed == 0.0


# --------------------------------------------------------------------------------------------
# e-stop latch


def test_estop_latches_until_release_and_old_commands_stay_dead() -> None:
    d = driver()
    d.command(0.5, 0.2, now=0.0)
    d.engage_estop("test")
    out = d.output(0.01)
    assert (out.speed, out.steer, out.reason, out.safety) == (0.0, 0.0, "estop", True)
    assert d.estopped and d.estop_reason == "test"
    # commands keep arriving (a controller that did not hear the stop): still zeros
    d.command(0.5, 0.2, now=0.02)
    assert d.output(0.03).safety
    d.engage_estop("again")
    assert d.counters.estops == 1  # latched once
    assert d.release_estop(LEASE + 1, now=0.035)  # the coordinator's, for a new mission
    assert not d.estopped
    assert d.output(0.04).reason == "no_mission"  # the release passed the old lease
    assert d.heartbeat("m2", LEASE + 1, True, now=0.04) == "started"
    after = d.output(0.04)
    assert after.speed == 0.0 and after.reason == "idle"  # the pre-release command is gone
    d.command(0.3, 0.0, now=0.05)
    assert d.output(0.06).speed == 0.3
    assert d.counters.estop_outputs == 2


def test_a_stale_release_or_stop_about_an_ended_lease_changes_nothing() -> None:
    d = driver()
    assert d.heartbeat("m", LEASE, False, now=0.0) == "ended"
    assert not d.release_estop(LEASE, now=0.1)  # a release for a lease that is over
    assert not d.engage_estop("late re-assertion", LEASE, now=0.1)
    assert not d.estopped and d.counters.stale_stops == 2
    assert d.engage_estop("operator", 0, now=0.2)  # about the whole fleet: always latches
    assert d.estopped


# --------------------------------------------------------------------------------------------
# mission lease


def run_outputs(d: OnboardDriver, t0: float, t1: float, speed: float = 0.5) -> list[tuple]:
    """Command ``speed`` and take an output every 0.02 s (the adapter's 50 Hz) in [t0, t1)."""
    out = []
    for k in range(round((t1 - t0) / 0.02)):
        t = t0 + 0.02 * k
        d.command(speed, 0.1, now=t)
        o = d.output(t)
        out.append((round(t, 3), o.speed, o.reason))
    return out


def test_no_mission_lease_no_motion_and_a_lapse_is_for_good() -> None:
    d = OnboardDriver(MUSHR)  # default lease: 0.2 s
    assert {r for _, _, r in run_outputs(d, 0.0, 0.1)} == {"no_mission"}
    assert d.heartbeat("m", 7, True, now=0.1) == "started"
    for k in range(1, 5):  # heartbeats every 0.05 s keep it alive
        assert {v for _, v, _ in run_outputs(d, 0.1 + 0.05 * (k - 1), 0.1 + 0.05 * k)} == {0.5}
        assert d.heartbeat("m", 7, True, now=0.1 + 0.05 * k) == "renewed"
    # the coordinator goes silent after its beat at 0.3 s: zero at the first output past 0.55 s
    outs = run_outputs(d, 0.3, 0.7)
    first_zero = next(t for t, v, _ in outs if v == 0.0)
    assert 0.55 < first_zero <= 0.57
    assert all(r == "no_mission" for t, _, r in outs if t >= first_zero)
    (lapse,) = d.take_lapses()
    assert (lapse.mission, lapse.lease) == ("m", 7) and lapse.silent_s > 0.25
    assert d.take_lapses() == []
    # its heartbeats come back (a healed partition): stale, nothing resumes
    assert d.heartbeat("m", 7, True, now=0.7) == "stale"
    assert {v for _, v, _ in run_outputs(d, 0.7, 0.8)} == {0.0}
    # a new mission's lease: only a command newer than it is driven
    assert d.heartbeat("m2", 8, True, now=0.8) == "started"
    assert d.output(0.8).reason == "idle"
    d.command(0.3, 0.0, now=0.81)
    assert d.output(0.82).speed == 0.3
    assert d.counters.lapses == 1


def test_the_coordinators_token_going_away_lapses_the_lease_and_latches_at_once() -> None:
    d = OnboardDriver(MUSHR)
    d.heartbeat("m", 3, True, now=0.0)
    d.command(0.4, 0.0, now=0.0)
    assert d.output(0.01).speed == 0.4
    d.coordinator_lost(now=0.02)
    out = d.output(0.02)
    assert out.reason == "estop" and out.safety and d.estop_reason == "coordinator lost"
    assert [x.cause for x in d.take_lapses()] == ["coordinator_lost"]
    assert d.heartbeat("m", 3, True, now=0.05) == "stale"  # the lost coordinator's lease is over
    assert d.release_estop(4, now=1.0)  # a (new) coordinator's release for a new mission
    assert d.output(1.0).reason == "no_mission"


def test_a_starved_adapter_gets_a_grace_before_it_judges_the_lease() -> None:
    d = OnboardDriver(MUSHR)
    d.heartbeat("m", 3, True, now=0.0)
    run_outputs(d, 0.0, 0.04)
    # the adapter itself did not run for 0.5 s: it waits 0.1 s for what arrived meanwhile
    assert d.output(0.54).reason != "no_mission"
    d.heartbeat("m", 3, True, now=0.6)  # delivered after the stall
    assert d.output(0.62).reason != "no_mission" and d.mission == "m"
    # a real silence still lapses it
    assert run_outputs(d, 0.64, 1.0)[-1][2] == "no_mission"


# --------------------------------------------------------------------------------------------
# limits


def test_clamp_to_speed_and_steer_limits() -> None:
    assert clamp_command(5.0, 1.0, MUSHR) == (MUSHR.max_speed, MUSHR.max_steer)
    assert clamp_command(-5.0, -1.0, MUSHR) == (-MUSHR.max_speed, -MUSHR.max_steer)
    assert clamp_command(0.05, 0.0, MUSHR) == (0.05, 0.0)  # no minimum speed by default


@pytest.mark.parametrize(
    ("v", "expected"),
    [
        (0.0, 0.0),
        (0.01, 0.26),
        (0.129, 0.26),
        (-0.13, -0.26),
        (0.2, 0.26),
        (0.26, 0.26),
        (0.5, 0.5),
    ],
)
def test_min_speed_is_the_vesc_drivers(v: float, expected: float) -> None:
    """The current VESC driver raises any nonzero |speed| below min_speed to it (mushr.md)."""
    assert clamp_command(v, 0.0, VESC)[0] == pytest.approx(expected)


@given(st.floats(-30, 30), st.floats(-2, 2))
def test_clamped_commands_are_always_drivable(v: float, s: float) -> None:
    cv, cs = clamp_command(v, s, VESC)
    assert abs(cv) <= VESC.max_speed and abs(cs) <= VESC.max_steer
    assert cv == 0.0 or abs(cv) >= VESC.min_speed
    assert cv == 0.0 or math.copysign(1.0, cv) == math.copysign(1.0, v)


def test_driver_applies_limits() -> None:
    d = driver(VESC)
    d.command(0.1, 0.9, now=0.0)
    out = d.output(0.0)
    assert out.speed == VESC.min_speed and out.steer == VESC.max_steer
    d.command(0.0, 0.0, now=0.0)
    assert d.output(0.0).speed == 0.0


# --------------------------------------------------------------------------------------------
# rejects


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_commands_are_rejected_and_do_not_refresh_the_watchdog(bad: float) -> None:
    d = driver()
    d.command(0.4, 0.0, now=0.0)
    assert not d.command(bad, 0.0, now=0.15)
    assert not d.command(0.4, bad, now=0.15)
    assert d.counters.rejected_commands == 2
    assert d.output(0.1).speed == 0.4  # the last good one is kept ...
    assert d.output(0.25).speed == 0.0  # ... and ages from its own arrival


@pytest.mark.parametrize(
    ("position", "orientation"),
    [
        ((math.nan, 0.0, 0.0), quat(0.0)),
        ((0.0, math.inf, 0.0), quat(0.0)),
        ((0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0)),
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)),
        ((2e4, 0.0, 0.0), quat(0.0)),
        ((0.0, 0.0), quat(0.0)),
    ],
)
def test_bad_poses_are_rejected_and_counted(
    position: tuple[float, ...], orientation: tuple[float, ...]
) -> None:
    d = driver()
    assert d.pose((1.0, 2.0, 0.0), quat(0.0), now=0.0)
    assert not d.pose(position, orientation, now=0.1)
    assert d.counters.rejected_poses == 1 and d.counters.poses == 1
    s = d.state(0, 3, 0.15, now=0.15)
    assert s is not None and s.pose[0] == pytest.approx(1.0 - 0.158)  # the good pose survives


def test_bad_speed_measurements_are_rejected() -> None:
    d = driver()
    assert not d.measured_speed(math.nan, 0.0)
    assert not d.measured_speed(1e9, 0.0)
    assert d.counters.rejected_speeds == 2


# --------------------------------------------------------------------------------------------
# pose conversion


@given(st.floats(-math.pi + 1e-6, math.pi - 1e-6), st.floats(0.1, 10.0))
def test_yaw_of_quaternion_round_trips_any_heading_and_scale(yaw: float, scale: float) -> None:
    q = [scale * c for c in quat(yaw)]
    assert math.isclose(
        math.cos(yaw_of_quaternion(*q) - yaw), 1.0, abs_tol=1e-9
    )  # equal up to the wrap


def test_yaw_ignores_roll_and_pitch_of_a_level_car() -> None:
    # 30 degrees about z, then a small roll: heading stays about 30 degrees
    roll = 0.05
    cz, sz, cr, sr = (
        math.cos(math.pi / 12),
        math.sin(math.pi / 12),
        math.cos(roll / 2),
        math.sin(roll / 2),
    )
    q = (cz * sr, sz * sr, sz * cr, cz * cr)  # qz(30 deg) * qx(roll)
    assert yaw_of_quaternion(*q) == pytest.approx(math.pi / 6, abs=2e-3)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, -2.5, 3.0])
def test_rear_axle_is_0158_behind_base_link_along_the_heading(yaw: float) -> None:
    x, y, th = planar_pose((1.0, -2.0, 0.05), quat(yaw), offset=-0.158)
    assert math.hypot(x - 1.0, y + 2.0) == pytest.approx(0.158)
    # the offset points backwards along the heading
    assert (x - 1.0) * math.cos(yaw) + (y + 2.0) * math.sin(yaw) == pytest.approx(-0.158)
    assert math.cos(th - yaw) == pytest.approx(1.0)


def test_state_from_pose_speed_and_steer() -> None:
    d = driver(pose_timeout=0.5)
    assert d.state(0, 0, 0.0, now=0.0) is None  # no pose yet
    d.pose((1.0, 1.0, 0.0), quat(math.pi / 2), now=1.0)
    d.command(0.4, 0.2, now=1.0)
    d.output(1.0)
    s = d.state(car=3, tick=7, t=0.35, now=1.1)
    assert s is not None
    assert (s.car, s.tick, s.t) == (3, 7, 0.35)
    assert s.pose[0] == pytest.approx(1.0) and s.pose[1] == pytest.approx(1.0 - 0.158)
    assert s.pose[2] == pytest.approx(math.pi / 2)
    assert s.speed == 0.4 and s.steer == 0.2  # no odometry: the commanded speed
    d.measured_speed(0.37, now=1.1)
    s2 = d.state(3, 8, 0.4, now=1.2)
    assert s2 is not None and s2.speed == 0.37
    assert msg.CarState.decode(s2.encode()) == s2  # a valid wire message
    assert s2.pose_t == pytest.approx(0.4 - 0.2)  # the pose is 0.2 s old
    # a pose older than the timeout: still reported, with its stamp (the fleet judges it)
    s3 = d.state(3, 9, 5.0, now=1.61)
    assert s3 is not None and s3.pose == s2.pose and s3.pose_t == pytest.approx(5.0 - 0.61)


# --------------------------------------------------------------------------------------------
# object tracker


def test_object_tracker_twist_from_successive_poses() -> None:
    tr = ObjectTracker(twist_window=0.1)
    assert tr.state(0, 0.0, now=0.0) is None
    # the object moves along its heading (pi/2) at 0.2 m/s and turns at 0.5 rad/s
    for k in range(30):
        t = 0.01 * k
        th = math.pi / 2 + 0.5 * t
        tr.pose((0.0, 0.2 * t, 0.0), quat(th), now=t)
    s = tr.state(5, 0.29, now=0.29)
    assert s is not None and s.tick == 5
    assert s.pose[2] == pytest.approx(math.pi / 2 + 0.5 * 0.29)
    assert s.twist[2] == pytest.approx(0.5, rel=1e-6)
    assert math.hypot(s.twist[0], s.twist[1]) == pytest.approx(0.2, rel=0.05)
    assert not tr.pose((math.nan, 0.0, 0.0), quat(0.0), now=0.3)
    assert tr.rejected == 1
    stale = tr.state(6, 1.0, now=1.0)  # stale: the last pose with its stamp, no twist
    assert stale is not None and stale.pose_t == pytest.approx(0.29) and stale.twist == (0, 0, 0)
    with pytest.raises(ScenarioError):
        ObjectTracker(pose_timeout=0.0)
    with pytest.raises(ScenarioError, match="offset"):
        ObjectTracker(offset=math.nan)


def test_object_tracker_twist_restarts_after_a_gap() -> None:
    tr = ObjectTracker(pose_timeout=0.5, twist_window=0.1)
    tr.pose((0.0, 0.0, 0.0), quat(0.0), now=0.0)
    # 10 s later the object is back, 1 m away and turned: no twist over the gap
    tr.pose((1.0, 0.0, 0.0), quat(2.0), now=10.0)
    s = tr.state(1, 10.0, now=10.0)
    assert s is not None and s.twist == (0.0, 0.0, 0.0)
    tr.pose((1.02, 0.0, 0.0), quat(2.0), now=10.1)
    s = tr.state(2, 10.1, now=10.1)
    assert s is not None and s.twist[2] == pytest.approx(0.0, abs=1e-9)
    assert math.hypot(s.twist[0], s.twist[1]) == pytest.approx(0.2, rel=1e-6)


def test_planar_pose_errors_name_the_problem() -> None:
    with pytest.raises(DecodeError, match="zero norm"):
        planar_pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
