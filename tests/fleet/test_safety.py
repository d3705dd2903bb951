"""The safety rules without a network: mission lease, drive gate (lease + e-stop latch), the
coordinator's beacon and member monitor (carpush_common/fleet/safety.py). Every time is given."""

from __future__ import annotations

import ast
import itertools
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpush_common.errors import ScenarioError
from carpush_common.fleet.safety import (
    DriveGate,
    GateState,
    LapseNotice,
    MemberMonitor,
    MissionBeacon,
    MissionLease,
    SafetyParams,
    StopReport,
)

ROOT = Path(__file__).resolve().parents[2]
P = SafetyParams()


def beats(lease: MissionLease, mission: str, lid: int, t0: float, t1: float, dt: float = 0.05):
    """Heartbeats every ``dt`` s in [t0, t1), each followed by a check at the receiver's pace."""
    k = 0
    while t0 + k * dt < t1 - 1e-9:
        t = t0 + k * dt
        lease.heartbeat(mission, lid, True, t)
        assert lease.check(t + 0.01) is None
        k += 1


def test_params_are_validated_and_state_their_margins() -> None:
    assert P.heartbeat_period <= 0.1  # 10 Hz or more
    assert P.lease_timeout + 0.02 <= 0.3  # zero within 0.3 s of the last heartbeat
    assert P.coordinator_stall_margin == pytest.approx(0.2)
    assert P.member_stall_margin == pytest.approx(0.2)
    with pytest.raises(ScenarioError, match="lease_timeout"):
        SafetyParams(lease_timeout=0.05)
    with pytest.raises(ScenarioError, match="lost_after"):
        SafetyParams(lost_after=0.06)
    with pytest.raises(ScenarioError, match="heartbeat_period"):
        SafetyParams(heartbeat_period=float("nan"))


def test_params_from_text_as_carpush_safety_gives_them() -> None:
    assert SafetyParams.parse("") == P
    p = SafetyParams.parse(" lease_timeout=0.4, lost_after = 0.4 ,end_beats=5")
    assert (p.lease_timeout, p.lost_after, p.end_beats, p.heartbeat_period) == (0.4, 0.4, 5, 0.05)
    with pytest.raises(ScenarioError, match="expected name=value"):
        SafetyParams.parse("lease=1")
    with pytest.raises(ScenarioError, match=r"safety\.lost_after: not a number"):
        SafetyParams.parse("lost_after=soon")
    with pytest.raises(ScenarioError, match="lease_timeout"):
        SafetyParams.parse("lease_timeout=0.01")


# --------------------------------------------------------------------------------------------
# the receiver's lease


def test_a_lease_lives_on_heartbeats_and_lapses_for_good_after_the_timeout() -> None:
    lease = MissionLease()
    assert not lease.live
    assert lease.heartbeat("m", 5, True, 0.0) == "started"
    beats(lease, "m", 5, 0.05, 1.0)
    assert lease.live and lease.mission == "m"
    assert lease.longest_gap == pytest.approx(0.05)
    # last heartbeat at 0.95: live until 1.2, lapsed at the first check after
    for t in (1.0, 1.05, 1.1, 1.15, 1.2):
        assert lease.check(t) is None
    lapse = lease.check(1.21)
    assert lapse is not None and (lapse.mission, lapse.lease) == ("m", 5)
    assert lapse.silent_s == pytest.approx(0.26)
    assert "no heartbeat for 0.26 s" in lapse.describe()
    assert not lease.live and lease.lapses == 1
    # the same lease again (a partition heals): stale, it never resumes
    assert lease.heartbeat("m", 5, True, 1.2) == "stale"
    assert not lease.live and lease.stale == 1
    # an older lease is stale too; a new one starts
    assert lease.heartbeat("old", 4, True, 1.25) == "stale"
    assert lease.heartbeat("m", 6, True, 1.3) == "started"


def test_in_lockstep_the_lease_waits_lease_timeout_lockstep() -> None:
    # lockstep: the sim steps only on the coordinator's acks, so a loaded machine's 0.3 s stall of
    # the coordinator must not end the trial; a silence past 0.8 s still does
    gate = DriveGate()
    gate.set_lockstep(True)
    assert gate.heartbeat("m", 5, True, 0.0) == "started"
    for k in range(1, 17):  # checked every 0.05 s (a checker that runs)
        assert gate.check(0.05 * k) is None
    assert gate.may_drive
    lapse = gate.check(0.85)
    assert lapse is not None and not gate.may_drive
    # real time again: the short timeout
    gate.set_lockstep(False)
    assert gate.heartbeat("m", 6, True, 1.0) == "started"
    for k in range(1, 6):
        assert gate.check(1.0 + 0.05 * k) is None
    assert gate.check(1.3) is not None
    with pytest.raises(ScenarioError, match="lease_timeout_lockstep"):
        SafetyParams(lease_timeout_lockstep=0.1)


def test_a_lease_ends_cleanly_and_a_newer_one_passes_the_live_one() -> None:
    lease = MissionLease()
    lease.heartbeat("a", 10, True, 0.0)
    assert lease.heartbeat("a", 10, False, 0.05) == "ended"
    assert not lease.live and lease.is_stale(10)
    assert lease.heartbeat("a", 10, True, 0.1) == "stale"
    lease.heartbeat("b", 11, True, 0.2)
    assert lease.heartbeat("c", 12, True, 0.25) == "started"  # the coordinator moved on
    assert lease.is_stale(11) and lease.mission == "c"
    assert lease.heartbeat("b", 11, True, 0.3) == "stale"
    # an end heartbeat for a lease never seen marks it over without starting it
    assert lease.heartbeat("d", 20, False, 0.4) == "ended"
    assert lease.mission == "c" or not lease.live
    assert lease.heartbeat("d", 20, True, 0.45) == "stale"


def test_a_starved_receiver_waits_a_grace_before_judging() -> None:
    lease = MissionLease()
    lease.heartbeat("m", 1, True, 0.0)
    assert lease.check(0.02) is None
    # the receiver did not run from 0.02 to 0.6: heartbeats queued meanwhile come in next
    assert lease.check(0.6) is None
    lease.heartbeat("m", 1, True, 0.61)
    assert lease.check(0.62) is None and lease.live
    # without them it lapses once the grace is over
    lease2 = MissionLease()
    lease2.heartbeat("m", 1, True, 0.0)
    lease2.check(0.02)
    assert lease2.check(0.6) is None
    assert lease2.check(0.69) is None  # the 0.1 s grace
    assert lease2.check(0.71) is not None


@given(
    gaps=st.lists(st.floats(0.0, 0.4), min_size=1, max_size=40),
    check_dt=st.floats(0.005, 0.05),
)
def test_invariant_never_live_past_the_timeout_of_the_last_heartbeat(
    gaps: list[float], check_dt: float
) -> None:
    """Checked at least every 0.05 s, a lease is never live more than lease_timeout + one
    check period after its last heartbeat, and once lapsed it never becomes live again."""
    lease = MissionLease()
    t, last, lapsed = 0.0, 0.0, False
    lease.heartbeat("m", 1, True, 0.0)
    events = []
    for g in gaps:
        events.append(t + g)
        t += g
    t_check, i = 0.0, 0
    while t_check < t + 1.0:
        while i < len(events) and events[i] <= t_check:
            verdict = lease.heartbeat("m", 1, True, events[i])
            if lapsed:
                assert verdict == "stale"
            else:
                last = events[i]
            i += 1
        if lease.check(t_check) is not None:
            lapsed = True
        if lease.live:
            assert t_check - last <= P.lease_timeout + 1e-9
        else:
            assert lapsed
        t_check += check_dt


# --------------------------------------------------------------------------------------------
# the drive gate: lease and latch


def test_the_gate_drives_only_with_a_live_lease_and_the_latch_released() -> None:
    g = DriveGate()
    assert g.state == "no_mission"
    g.heartbeat("m", 5, True, 0.0)
    assert g.may_drive
    assert g.engage("operator", "stop", 0, 0.01) == "engaged"
    assert state_of(g) == "estop" and not g.may_drive
    assert g.engage("operator", "stop", 0, 0.02) == "again"
    # a release for the same mission would be a replayed start: it must name a new lease
    assert g.release(6, 0.1)
    assert g.state == "no_mission"  # the release passed lease 5
    assert g.lease.is_stale(5)
    g.heartbeat("n", 6, True, 0.1)
    assert g.may_drive


def test_stale_stops_and_releases_about_an_ended_lease_are_ignored() -> None:
    g = DriveGate()
    g.heartbeat("m", 5, True, 0.0)
    assert g.release(6, 0.1)  # mission 6 starts
    g.heartbeat("n", 6, True, 0.1)
    # the coordinator's re-assertion about mission 5, sent before the release, arrives late
    assert g.engage("coordinator", "mission 5 failed", 5, 0.11) == "stale"
    assert g.may_drive
    assert not g.release(5, 0.12)  # and so is a late release of mission 5
    # a stop about the live mission, or the whole fleet, or a lease never seen, latches
    assert g.engage("sim", "mission 6 lapsed", 6, 0.2) == "engaged"
    g2 = DriveGate()
    assert g2.engage("driver/1", "lease 99 lapsed", 99, 0.0) == "engaged"


def test_the_coordinator_lost_lapses_and_latches() -> None:
    g = DriveGate()
    g.heartbeat("m", 5, True, 0.0)
    lapse = g.coordinator_lost("sim", 0.05)
    assert lapse is not None and lapse.cause == "coordinator_lost"
    assert g.state == "estop" and g.stop is not None and g.stop.reason == "coordinator lost"
    assert g.heartbeat("m", 5, True, 0.06) == "stale"
    assert g.release(6, 1.0) and state_of(g) == "no_mission"


def test_lapse_notices_repeat_while_the_lapsed_lease_still_beats() -> None:
    lease = MissionLease()
    notice = LapseNotice()
    lease.heartbeat("m", 1, True, 0.0)
    for t in (0.05, 0.1, 0.15, 0.2, 0.25):
        assert lease.check(t) is None
    lapse = lease.check(0.3)
    assert lapse is not None
    notice.lapsed(lapse, 0.3)
    assert notice.stale_heartbeat(1, 0.35) is None  # told 0.05 s ago
    assert notice.stale_heartbeat(1, 0.51) == lapse
    assert notice.stale_heartbeat(1, 0.55) is None
    assert notice.stale_heartbeat(2, 0.9) is None  # another lease: nothing to tell


# --------------------------------------------------------------------------------------------
# the coordinator's beacon


def state_of(g: DriveGate) -> GateState:
    """The gate's state, read through a call: mypy keeps a narrowed ``g.state`` across the gate's
    own transitions (engage, release), which would make the next comparison look impossible."""
    return g.state


def kinds(dues) -> list[str]:
    return [d.kind for d in dues]


def test_beacon_heartbeats_at_20_hz_then_ends_the_lease_and_repeats_the_status() -> None:
    b = MissionBeacon(first_lease=1000)
    assert b.due(0.0) == []  # no mission: nothing
    lease, first = b.start("m", 0.0)
    assert lease == 1001 and first.live and first.seq == 0
    sent = []
    t = 0.0
    while t < 1.0:
        for d in b.due(t):
            sent.append((round(t, 3), d))
        t += 0.01
    beat_times = [t for t, d in sent if d.kind == "beat"]
    assert len(beat_times) == 19 and all(
        d.beat is not None and d.beat.live for _, d in sent if d.kind == "beat"
    )  # + first
    gaps = [b2 - b1 for b1, b2 in itertools.pairwise(beat_times)]
    assert max(gaps) <= 0.05 + 0.01 + 1e-6  # one period plus one poll
    assert [d.lease for _, d in sent if d.kind == "release"] == [1001, 1001]  # 2 more releases
    b.finish(1.0)
    ends = []
    for k in range(105):
        ends += [d for d in b.due(1.0 + 0.01 * k)]
    assert [d.beat is not None and d.beat.live for d in ends if d.kind == "beat"] == [False] * 3
    assert kinds(ends).count("status") == 2  # at 1.5 and 2.0 s: every 0.5 s until the next one
    # the next mission gets a higher lease and stops the status repetition
    lease2, _ = b.start("n", 2.0)
    assert lease2 == 1002
    assert "status" not in kinds(b.due(3.0))


def test_beacon_reasserts_an_engaged_stop_until_the_next_mission() -> None:
    b = MissionBeacon(first_lease=0)
    lease, _ = b.start("m", 0.0)
    b.engage("coordinator", "car/1 lost", 0.1)
    stops = [d for k in range(100) for d in b.due(0.1 + 0.01 * k) if d.kind == "estop"]
    assert len(stops) == 5 and {d.lease for d in stops} == {lease}  # 1 s at 0.2 s
    assert stops[0].reason == "car/1 lost"
    b.finish(1.1)
    assert any(d.kind == "estop" for d in b.due(1.5))  # still stopped after the mission
    b.start("n", 2.0)
    assert not any(d.kind == "estop" for k in range(50) for d in b.due(2.0 + 0.01 * k))
    # an operator's stop with no mission running: about the last lease
    b.finish(3.0)
    b.engage("operator", "by hand", 3.0)
    assert [d.lease for d in b.due(3.01) if d.kind == "estop"] == [lease + 1]


# --------------------------------------------------------------------------------------------
# the coordinator's member monitor


MEMBERS = ["sim", "coordinator", "car/0", "car/1"]


def test_monitor_refuses_missions_without_tokens_or_heartbeats() -> None:
    m = MemberMonitor(MEMBERS)
    assert not m.heard("car/7", 0.0) and not m.token("car/7", True, 0.0)  # not declared
    for s in ("sim", "car/0", "car/1"):
        m.token(s, True, 0.0)
    assert m.missing(["sim", "car/0", "car/1"], 0.0, ["car/0", "car/1"]) == ["car/0", "car/1"]
    m.heard("car/0", 0.0)
    m.heard("car/1", 0.0)
    assert m.missing(["sim", "car/0", "car/1"], 0.2, ["car/0", "car/1"]) == []
    assert m.missing(["sim", "car/0", "car/1"], 0.3, ["car/0", "car/1"]) == ["car/0", "car/1"]


def watched() -> MemberMonitor:
    m = MemberMonitor(MEMBERS)
    for s in ("sim", "car/0", "car/1"):
        m.token(s, True, 0.0)
        m.heard(s, 0.0)
    m.watch(["sim", "car/0", "car/1"], ["car/0", "car/1"], 0.0)
    return m


def run(m: MemberMonitor, t0: float, t1: float, heard=("car/0", "car/1"), dt=0.01):
    """Members in ``heard`` beat every 0.05 s; the monitor checks every ``dt``: losses by time."""
    out = []
    t = t0
    while t < t1 - 1e-9:
        if round(t / 0.05, 6) == round(t / 0.05):
            for h in heard:
                m.heard(h, t)
        for loss in m.check(t):
            out.append((round(t, 3), loss))
        t += dt
    return out


def test_a_silent_car_is_lost_within_the_timeout_and_a_short_stall_is_not() -> None:
    m = watched()
    assert run(m, 0.0, 1.0) == []
    # car 1 stalls for 0.2 s (the margin): not lost
    assert run(m, 1.0, 1.2, heard=("car/0",)) == []
    assert run(m, 1.2, 2.0) == []
    # car 1 stops for good: lost 0.25 s after its last heartbeat, once
    losses = run(m, 2.0, 3.0, heard=("car/0",))
    assert len(losses) == 1
    t, loss = losses[0]
    assert loss.member == "car/1" and loss.kind == "silent"
    assert 2.0 - 0.05 + P.lost_after < t <= 2.0 - 0.05 + P.lost_after + 0.011
    assert m.reason([loss], t).startswith("car_1_lost: car/1 silent for 0.2")
    assert loss.silent_s > P.lost_after
    # how close the stall came: car 1's longest silence while watched (the 0.2 s stall + 0.05)
    assert m.longest_silence["car/1"] == pytest.approx(0.25, abs=0.011)
    assert m.longest_silence["car/0"] == pytest.approx(0.05, abs=0.011)


def test_a_token_going_away_is_lost_at_the_next_check_and_all_at_once_is_a_link_loss() -> None:
    m = watched()
    run(m, 0.0, 0.5)
    m.token("car/0", False, 0.5)
    (loss,) = m.check(0.5)
    assert loss.member == "car/0" and loss.kind == "token"
    assert m.reason([loss], 0.5) == "car_0_lost: car/0 liveliness token disappeared"
    m2 = watched()
    run(m2, 0.0, 0.5)
    for s in ("sim", "car/0", "car/1"):
        m2.token(s, False, 0.5)
    losses = m2.check(0.5)
    assert {x.member for x in losses} == {"sim", "car/0", "car/1"}
    assert m2.reason(losses, 0.5).startswith("link_lost: every member went at once")
    # a partition without token loss: every heartbeat stops; the first to be judged lost, with
    # the others already missing beats, is a link loss too
    m3 = watched()
    run(m3, 0.0, 1.0)
    losses = run(m3, 1.0, 1.5, heard=())
    t, first = losses[0]
    assert m3.reason([first], t).startswith("link_lost")
    # but one car silent while the other beats is that car's loss
    m4 = watched()
    run(m4, 0.0, 1.0)
    ((t, loss),) = run(m4, 1.0, 1.5, heard=("car/0",))
    assert m4.reason([loss], t).startswith("car_1_lost")


def test_a_starved_coordinator_does_not_declare_everyone_lost() -> None:
    m = watched()
    run(m, 0.0, 1.0)
    # the coordinator's own checker did not run from 1.0 to 1.6 (SIGSTOP, load)
    assert m.check(1.6) == []
    m.heard("car/0", 1.61)
    m.heard("car/1", 1.61)  # delivered once it runs again
    assert m.check(1.62) == [] and m.check(1.66) == [] and m.check(1.69) == []


def test_the_onboard_safety_modules_parse_as_python_3_8() -> None:
    """The adapter runs on ROS 1 Noetic's Python 3.8: these must not need newer syntax."""
    for rel in (
        "carpush_common/fleet/safety.py",
        "carpush_common/fleet/membership.py",
        "carpush_common/onboard/driver.py",
        "services/fleet_link.py",
    ):
        src = (ROOT / rel).read_text()
        tree = ast.parse(src, feature_version=(3, 8))
        assert "from __future__ import annotations" in src, rel
        for node in ast.walk(tree):
            # no runtime PEP 604 unions or subscripted builtins outside annotations
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
                assert node.func.id != "isinstance" or not any(
                    isinstance(a, ast.BinOp) for a in node.args
                ), rel
            if isinstance(node, ast.Attribute):
                assert node.attr not in ("removeprefix", "removesuffix"), rel


def test_stop_report_times_the_stop_and_sums_the_distance() -> None:
    r = StopReport(at_rest=0.02)
    assert r.step(0.0, [(0.0, 0.0)], [0.3]) is None  # no stop yet
    r.stopped(1.0, [(0.0, 0.0), (0.0, 1.0)])
    assert r.step(1.05, [(0.015, 0.0), (0.0, 1.0)], [0.2, 0.0]) is None
    rest = r.step(1.1, [(0.02, 0.0), (0.0, 1.0)], [0.0, 0.01])
    assert rest is not None and rest[0] == pytest.approx(0.1) and rest[1] == pytest.approx(0.02)
    assert r.step(1.2, [(0.03, 0.0), (0.0, 1.0)], [0.0, 0.0]) is None  # reported once
