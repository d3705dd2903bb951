"""Freshness rules without a network (carpush_common.fleet.freshness, the bound DriveGate, the
beacon's leases): replays name old incarnations, leases grow above the members' floors whatever
the clock, twins are named, one coordinator leads (docs/safety.md, "Freshness")."""

from __future__ import annotations

import msgspec
import pytest

from carpush_common.errors import DecodeError, ScenarioError
from carpush_common.fleet import messages as msg
from carpush_common.fleet.freshness import (
    LeaderParams,
    Leadership,
    MemberRecord,
    describe_offsets,
    describe_twins,
)
from carpush_common.fleet.membership import Members, Sealer, Verifier
from carpush_common.fleet.safety import DriveGate, MissionBeacon

OLD = b"\x01" * 8
NEW = b"\x02" * 8
SECRET = b"s" * 32


def bound_gate(epoch: bytes = NEW) -> DriveGate:
    g = DriveGate()
    g.bind("driver/0", epoch)
    return g


def test_a_bound_gate_takes_only_heartbeats_and_releases_naming_its_incarnation() -> None:
    g = bound_gate()
    old = (("driver/0", OLD),)
    mine = (("car/0", OLD), ("driver/0", NEW))
    # captured before this process started: another incarnation, or none named
    assert g.heartbeat("m", 5, True, 0.0, old) == "foreign"
    assert g.heartbeat("m", 5, True, 0.0, ()) == "foreign"
    assert g.heartbeat("m", 5, True, 0.0, None) == "foreign"
    assert not g.lease.live
    g.coordinator_lost("driver/0", 0.1)
    assert not g.release(6, 0.2, old) and g.stop is not None
    assert g.foreign == 4
    # the live coordinator's, naming this incarnation
    assert g.release(6, 0.3, mine) and g.stop is None
    assert g.heartbeat("m", 6, True, 0.3, mine) == "started" and g.may_drive
    assert g.lease.highest == 6


def test_an_unbound_gate_checks_no_incarnation() -> None:
    g = DriveGate()
    assert g.heartbeat("m", 5, True, 0.0) == "started"
    g.bind("sim", None)  # a fleet without a secret: nothing to check against
    assert g.heartbeat("m", 5, True, 0.05, (("sim", OLD),)) == "renewed"


def test_a_release_releases_once_so_a_replayed_copy_does_not_undo_a_later_stop() -> None:
    g = bound_gate()
    mine = (("driver/0", NEW),)
    assert g.release(7, 0.0, mine)
    g.heartbeat("m", 7, True, 0.0, mine)
    assert g.engage("coordinator", "mission 7 failed", 7, 0.5) == "engaged"
    assert not g.release(7, 0.6, mine)  # the same release again (a repeat or a replay)
    assert g.stop is not None and not g.may_drive
    assert not g.release(6, 0.7, mine)  # an older one: stale
    assert g.release(8, 0.8, mine) and g.stop is None  # the next mission's


def test_leases_start_above_the_members_floors_whatever_the_first_lease() -> None:
    """A coordinator whose wall clock is an hour behind (first_lease far below) still starts
    above what the members have seen; ids keep growing after that."""
    behind = MissionBeacon(first_lease=1_000)
    lease, beat = behind.start("m1", 0.0, above=5_000_000, epochs=(("sim", NEW),))
    assert lease == 5_000_001 and beat.lease == lease and beat.epochs == (("sim", NEW),)
    behind.finish(0.1)
    assert behind.start("m2", 0.2, above=0)[0] == 5_000_002
    ahead = MissionBeacon(first_lease=9_000_000)
    assert ahead.start("m", 0.0, above=5)[0] == 9_000_001


def test_every_beat_of_a_lease_names_its_epochs_also_those_that_end_it() -> None:
    b = MissionBeacon(0)
    epochs = (("sim", OLD), ("car/0", NEW))
    b.start("m", 0.0, epochs=epochs)
    beats = [d.beat for t in (0.06, 0.12) for d in b.due(t) if d.beat is not None]
    b.finish(0.13)  # the end beats keep the ended lease's epochs
    beats += [d.beat for t in (0.2, 0.3, 0.4) for d in b.due(t) if d.beat is not None]
    assert beats and all(x.epochs == epochs for x in beats)
    assert [x.live for x in beats][-3:] == [False, False, False]


def test_member_record_names_incarnations_floors_clocks_and_twins() -> None:
    r = MemberRecord(Members(2, drivers=True))
    assert not r.heard("car/7", NEW, 0.0)  # not a member
    assert not r.heard(None, NEW, 0.0)
    r.heard("car/0", OLD, 0.0, floor=40, wall=1_000.0, wall_here=1_000.0)
    r.heard("driver/0", NEW, 0.0, floor=41, wall=4_600.2, wall_here=1_000.0)
    r.heard("sim", OLD, 0.0)
    assert r.above() == 41
    assert r.epochs(["sim", "car/0", "car/1", "driver/0"]) == (
        ("sim", OLD),
        ("car/0", OLD),
        ("driver/0", NEW),
    )
    assert describe_offsets(r.offsets()) == "car/0 +0.000 s, driver/0 +3600.200 s"
    # car/0 restarted: the old incarnation falls silent, no twin once it is 0.5 s old
    r.heard("car/0", NEW, 1.0)
    assert r.current("car/0") == NEW and not r.twins(1.6)
    # a second process for car/0 beside it: both heard at once
    r.heard("car/0", OLD, 1.7)
    r.heard("car/0", NEW, 1.75)
    twins = r.twins(1.8)
    assert twins == {"car/0": [OLD, NEW]}
    assert describe_twins(twins) == "car/0 runs 2 times (incarnations 01010101, 02020202)"
    # bounded: a flood of incarnations keeps the newest few
    for k in range(50):
        r.heard("car/1", bytes([k]) * 8, 2.0 + k * 1e-3)
    assert len(r.twins(2.05)["car/1"]) == 4


def test_the_verifier_says_which_incarnation_sealed_a_sample() -> None:
    sealer = Sealer(SECRET, "car/0", nonce=NEW)
    v = Verifier(SECRET, Members(1))
    key = "carpush/f/car/0/status"
    verdict = v.verify(key, b"x", sealer.seal(key, b"x"), ["car/0"])
    assert verdict.ok and verdict.role == "car/0" and verdict.nonce == NEW
    assert Verifier(None, Members(1)).verify(key, b"x", None, ["car/0"]).nonce == b""


def test_epochs_on_the_wire_older_messages_still_decode_and_bad_ones_are_refused() -> None:
    hb = msg.MissionHeartbeat(mission="m", lease=3, seq=1, epochs=(("driver/1", NEW),))
    back = msg.MissionHeartbeat.decode(hb.encode())
    assert back == hb and back.epoch_of("driver/1") == NEW and back.epoch_of("sim") is None
    old = msgspec.msgpack.encode(
        {"v": 1, "type": "mission_heartbeat", "mission": "m", "lease": 3, "seq": 1, "live": True}
    )
    assert msg.MissionHeartbeat.decode(old).epochs == ()
    old_status = msgspec.msgpack.encode(
        {
            "v": 1,
            "type": "car_status",
            "car": 0,
            "state": "idle",
            "ref_id": -1,
            "tick": 0,
            "tracking_error_m": 0.0,
            "decode_errors": 0,
            "commands": 0,
        }
    )
    st = msg.CarStatus.decode(old_status)
    assert st.lease_floor == 0 and st.wall == 0.0
    for bad in ((("driver/1", b"short"),), (("Driver 1", NEW),)):
        data = msgspec.msgpack.encode(
            {"v": 1, "type": "emergency_stop", "source": "x", "reason": "", "t": 0.0, "epochs": bad}
        )
        with pytest.raises(DecodeError):
            msg.EmergencyStop.decode(data)


# --------------------------------------------------------------------------------------------
# one coordinator per fleet


def test_a_coordinator_leads_after_listening_unless_one_leads_already() -> None:
    p = LeaderParams(period=0.1, timeout=0.5, wait=1.0)
    a = Leadership(OLD, start=0.0, params=p)
    assert not a.standing(0.5).leading  # still listening
    assert a.standing(p.wait + 0.01).leading
    b = Leadership(b"\x00" * 8, start=2.0, params=p)  # later, even with a smaller incarnation
    for t in (2.0, 2.1, 2.2, 2.3, 3.5):
        b.heard(OLD, True, t)
        assert not b.standing(t).leading
    assert b.standing(3.5).leader == OLD
    # the leader's claims stop (it died or was cut off): the standby takes over
    assert not b.standing(3.9).leading
    assert b.standing(4.01).leading


def test_two_coordinators_that_start_at_once_agree_the_smaller_incarnation_leads() -> None:
    small = Leadership(OLD, 0.0)
    large = Leadership(NEW, 0.0)
    for k in range(30):
        t = k * 0.1
        small.heard(NEW, large.leading, t)
        large.heard(OLD, small.leading, t)
        small.standing(t)
        large.standing(t)
        assert not (small.leading and large.leading)
    assert small.leading and not large.leading


def test_of_two_leaders_after_a_partition_the_larger_steps_down() -> None:
    small, large = Leadership(OLD, 0.0), Leadership(NEW, 0.0)
    assert small.standing(2.0).leading and large.standing(2.0).leading  # apart: each leads
    large.heard(OLD, True, 2.1)
    small.heard(NEW, True, 2.1)
    s = large.standing(2.1)
    assert not s.leading and s.leader == OLD and large.stepped_down == 1
    assert small.standing(2.1).leading


def test_leader_params_are_checked() -> None:
    with pytest.raises(ScenarioError, match=r"leader\.timeout"):
        LeaderParams(period=0.2, timeout=0.3)
    with pytest.raises(ScenarioError, match=r"leader\.wait"):
        LeaderParams(wait=0.4)
