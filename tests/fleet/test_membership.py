"""Protocol-level membership without a network: seals, replays, declared roles and who may send
on which key (carpush_common/fleet/membership.py)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpush_common.errors import MembershipError
from carpush_common.fleet import keys
from carpush_common.fleet.membership import (
    ANY_MEMBER,
    Members,
    Sealer,
    Verifier,
    allowed,
    parse_secret,
    role_index,
)

SECRET = bytes(range(32))
FLEET = "f"
MEMBERS = Members(2)
CMD0 = keys.car_cmd(FLEET, 0)


def verify(v: Verifier, key: str, payload: bytes, att: bytes | None) -> tuple[str | None, str]:
    d = v.verify(key, payload, att, allowed(FLEET, key))
    return d.role, d.reason


def test_a_sealed_sample_proves_its_role_and_nothing_else_passes() -> None:
    car0 = Sealer(SECRET, "car/0")
    v = Verifier(SECRET, MEMBERS)
    att = car0.seal(CMD0, b"go")
    assert verify(v, CMD0, b"go", att) == ("car/0", "")
    # a stranger: no seal, someone else's secret, an altered payload or key
    assert "no seal" in verify(v, CMD0, b"go", None)[1]
    other = Sealer(bytes(32), "car/0").seal(CMD0, b"go2")
    assert "bad seal" in verify(v, CMD0, b"go2", other)[1]
    att2 = car0.seal(CMD0, b"go")
    assert "bad seal" in verify(v, CMD0, b"GO", att2)[1]
    assert "bad seal" in verify(v, keys.car_cmd(FLEET, 1), b"go", att2)[1]
    assert "not a carpush seal" in verify(v, CMD0, b"go", b"garbage")[1]
    assert "malformed" in verify(v, CMD0, b"go", b"CPS1\x05car/0")[1]


def test_replays_are_refused_and_reordering_within_the_window_is_not() -> None:
    s = Sealer(SECRET, "coordinator")
    v = Verifier(SECRET, MEMBERS)
    key = keys.mission_heartbeat(FLEET)
    seals = [s.seal(key, b"hb") for _ in range(100)]
    assert verify(v, key, b"hb", seals[10])[1] == ""
    assert verify(v, key, b"hb", seals[5])[1] == ""  # late but inside the window
    assert "replayed" in verify(v, key, b"hb", seals[10])[1]
    assert verify(v, key, b"hb", seals[99])[1] == ""
    assert "too old" in verify(v, key, b"hb", seals[20])[1]  # 79 behind: outside the 64
    # a restarted coordinator (new nonce) starts its own count
    s2 = Sealer(SECRET, "coordinator")
    assert verify(v, key, b"hb", s2.seal(key, b"hb"))[1] == ""


def test_each_key_has_its_own_window() -> None:
    # one sender's seals on two keys, delivered by two lanes: one lane 100 seals behind the other
    # (a loaded receiver) is not a replay; a seal replayed on its own key still is
    s = Sealer(SECRET, "sim")
    v = Verifier(SECRET, MEMBERS)
    a, b = keys.clock(FLEET), keys.sim_truth_object(FLEET)
    seals = [(k, s.seal(k, b"x")) for _ in range(100) for k in (a, b)]
    for k, seal in seals:
        if k == a:
            assert verify(v, k, b"x", seal)[1] == ""
    for k, seal in seals:
        if k == b:
            assert verify(v, k, b"x", seal)[1] == ""
    assert "replayed" in verify(v, b, b"x", seals[-1][1])[1]
    # a seal made for one key does not pass on another
    assert "bad seal" in verify(v, a, b"x", seals[-1][1])[1]


def test_roles_must_be_declared_and_allowed_on_the_key() -> None:
    v = Verifier(SECRET, MEMBERS)
    # car 1 may not command car 0, car 7 is not a member of a 2-car fleet
    assert "may not send" in verify(v, CMD0, b"x", Sealer(SECRET, "car/1").seal(CMD0, b"x"))[1]
    assert "not a declared" in verify(v, CMD0, b"x", Sealer(SECRET, "car/7").seal(CMD0, b"x"))[1]
    # a driver is a member of a real fleet only
    state = keys.car_state(FLEET, 0)
    drv = Sealer(SECRET, "driver/0")
    assert "not a declared" in verify(v, state, b"s", drv.seal(state, b"s"))[1]
    real = Verifier(SECRET, Members(2, drivers=True))
    assert verify(real, state, b"s", drv.seal(state, b"s")) == ("driver/0", "")
    # anyone of the fleet may stop it
    stop = keys.estop(FLEET)
    assert verify(v, stop, b"e", Sealer(SECRET, "operator").seal(stop, b"e")) == ("operator", "")


def test_the_access_plan_by_key() -> None:
    assert allowed(FLEET, keys.car_cmd(FLEET, 3)) == {"car/3"}
    assert allowed(FLEET, keys.car_status(FLEET, 3)) == {"car/3"}
    assert allowed(FLEET, keys.car_state(FLEET, 3)) == {"sim", "driver/3"}
    assert allowed(FLEET, keys.car_reference(FLEET, 3)) == {"coordinator"}
    for k in (keys.clock_ack, keys.mission_heartbeat, keys.estop_release, keys.mission_status):
        assert allowed(FLEET, k(FLEET)) == {"coordinator"}
    assert allowed(FLEET, keys.clock(FLEET)) == {"sim"}
    assert allowed(FLEET, keys.sim_truth_car(FLEET, 1)) == {"sim"}
    assert allowed(FLEET, keys.sim_truth_object(FLEET)) == {"sim"}
    assert allowed(FLEET, keys.fleet_root(FLEET) + "/sim/truth") == frozenset()
    assert allowed(FLEET, keys.estop(FLEET)) == {ANY_MEMBER}
    assert allowed(FLEET, keys.mission(FLEET), "query") == {"operator"}
    assert allowed(FLEET, keys.sim_reset(FLEET), "query") == {"operator", "coordinator"}
    assert allowed(FLEET, keys.mission(FLEET), "reply") == {"coordinator"}
    assert allowed(FLEET, keys.sim_reset(FLEET), "reply") == {"sim"}
    assert allowed(FLEET, keys.sim_reset(FLEET)) == frozenset()  # a put there: nobody
    assert allowed(FLEET, "carpush/other/estop") == frozenset()  # another fleet
    with pytest.raises(MembershipError):
        allowed(FLEET, keys.estop(FLEET), "delete")


def test_without_a_secret_nothing_is_verified() -> None:
    v = Verifier(None, MEMBERS)
    assert not v.verifying
    assert verify(v, CMD0, b"x", None) == (None, "")


def test_members_and_roles() -> None:
    assert "car/1" in MEMBERS and "car/2" not in MEMBERS and "operator" in MEMBERS
    assert "driver/0" not in MEMBERS and "driver/0" in Members(1, drivers=True)
    assert "car/01" not in MEMBERS and 3 not in MEMBERS
    assert role_index("driver/12") == ("driver", 12)
    with pytest.raises(MembershipError):
        role_index("root")
    assert Members(2, drivers=True).token_holders() == [
        "sim",
        "coordinator",
        "car/0",
        "car/1",
        "driver/0",
        "driver/1",
    ]
    # the drive gates a mission's heartbeats name: no coordinator, no operator
    assert Members(2).gate_holders() == ["sim", "car/0", "car/1"]
    assert Members(2, drivers=True).gate_holders() == [
        "sim",
        "car/0",
        "car/1",
        "driver/0",
        "driver/1",
    ]


def test_secrets_are_hex_of_16_bytes_or_more() -> None:
    assert parse_secret(" " + SECRET.hex() + "\n") == SECRET
    with pytest.raises(MembershipError, match="hexadecimal"):
        parse_secret("not hex")
    with pytest.raises(MembershipError, match="at least 16"):
        parse_secret("abcd")
    with pytest.raises(MembershipError):
        Sealer(b"short", "car/0")


@given(st.binary(max_size=64), st.binary(min_size=1, max_size=80))
def test_no_random_attachment_passes(payload: bytes, attachment: bytes) -> None:
    v = Verifier(SECRET, MEMBERS)
    role, reason = verify(v, CMD0, payload, attachment)
    assert role is None and reason
