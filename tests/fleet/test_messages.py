"""Wire messages: round trips, and every kind of malformed payload raises DecodeError."""

from __future__ import annotations

import contextlib
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carpush_common.errors import DecodeError
from carpush_common.fleet import messages as msg


def _reference(k: int = 5) -> msg.SegmentReference:
    times = np.linspace(1.0, 2.0, k)
    poses = np.stack([np.linspace(0, 1, k), np.zeros(k), np.full(k, 0.1)], axis=1)
    return msg.SegmentReference(
        car=1,
        mission="m-1",
        ref_id=3,
        phase="push",
        segment=0,
        times=times,
        poses=poses,
        speeds=np.full(k, 0.3),
        curvatures=np.zeros(k),
        formation=np.array([[0.0, 0.0, -0.3, 0.0]]),
    )


def _examples() -> list[msg.Message]:
    return [
        msg.CarState(car=0, tick=7, t=0.35, pose=(1.0, -2.0, 0.5), speed=0.3, steer=-0.1),
        msg.CarCommand(car=3, tick=7, speed=-0.2, steer=0.38, compute_s=0.004),
        msg.ObjectState(tick=7, t=0.35, pose=(0.5, 0.0, math.pi / 2), twist=(0.3, 0.0, 0.01)),
        _reference(),
        msg.CarStatus(
            car=1,
            state="tracking",
            ref_id=3,
            tick=9,
            tracking_error_m=0.01,
            decode_errors=0,
            commands=9,
        ),
        msg.MissionRequest(mission="trial-1", goal=(4.0, 0.0, 0.0), feedback=True, seed=5, epoch=3),
        msg.MissionRequest(mission="trial-2"),
        msg.MissionStatus(
            mission="trial-1",
            state="pushing",
            reason="",
            segment=1,
            n_segments=3,
            tick=20,
            t=1.0,
            object_pose=(1.0, 0.1, 0.0),
            planned_path=np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
            decode_errors=2,
            replans=1,
        ),
        msg.ClockTick(tick=1, t=0.05, period=0.05, mode="lockstep", epoch=2),
        msg.TickAck(tick=1, ref_ids=(3, -1), mission="trial-1"),
        msg.EmergencyStop(source="coordinator", reason="car 1 lost", t=2.0),
        msg.EmergencyStop(source="coordinator", reason="go", t=0.0, engaged=False, lease=7),
        msg.MissionHeartbeat(mission="trial-1", lease=1797409473423001, seq=12),
        msg.MissionHeartbeat(mission="trial-1", lease=3, seq=13, live=False),
        msg.MissionHeartbeat(
            mission="trial-1", lease=4, seq=0, epochs=(("sim", b"\x00" * 8), ("car/1", b"ab" * 4))
        ),
        msg.LeaderClaim(epoch=b"\x07" * 8, leading=True, lease=4),
        msg.ResetRequest(seed=4, car_poses=np.zeros((2, 3))),
        msg.SimStats(
            mode="lockstep",
            steps=10,
            sim_s=0.5,
            wall_s=0.1,
            on_time=20,
            missed=0,
            stale_steps=0,
            latency_p50_ms=3.0,
            latency_p99_ms=6.0,
            latency_max_ms=7.0,
            overruns=0,
            mu_ground=0.4,
        ),
        msg.Ack(ok=False, reason="busy"),
    ]


@pytest.mark.parametrize("m", _examples(), ids=lambda m: type(m).__name__)
def test_round_trip(m: msg.Message) -> None:
    data = m.encode()
    assert type(m).decode(data) == m
    assert msg.decode_any(data) == m


def test_every_message_type_has_an_example() -> None:
    assert {type(m) for m in _examples()} == set(msg.MESSAGE_TYPES.values())


def _raw(m: msg.Message) -> dict:
    return msgpack.unpackb(m.encode(), raw=False)


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def test_wrong_version_and_type_are_rejected() -> None:
    d = _raw(_examples()[0])
    with pytest.raises(DecodeError, match="schema version"):
        msg.CarState.decode(_pack({**d, "v": 99}))
    with pytest.raises(DecodeError, match="expected a car_state"):
        msg.CarState.decode(msg.Ack(ok=True).encode())
    with pytest.raises(DecodeError, match="unknown message type"):
        msg.decode_any(_pack({**d, "type": "bogus"}))


@pytest.mark.parametrize(
    ("field", "value", "pattern"),
    [
        ("car", -1, "outside"),
        ("car", msg.MAX_CARS, "outside"),
        ("car", 1.0, "integer"),
        ("car", True, "integer"),
        ("tick", -3, "outside"),
        ("t", float("nan"), "not finite"),
        ("t", float("inf"), "not finite"),
        ("pose", [1.0, 2.0], "expected"),
        ("pose", [1.0, 2.0, "x"], "number"),
        ("pose", [1e9, 0.0, 0.0], "outside"),
        ("speed", 1e3, "outside"),
        ("steer", None, "number"),
    ],
)
def test_car_state_field_validation(field: str, value: object, pattern: str) -> None:
    d = _raw(_examples()[0])
    d[field] = value
    with pytest.raises(DecodeError, match=pattern):
        msg.CarState.decode(_pack(d))


def test_unknown_and_missing_fields_are_rejected() -> None:
    d = _raw(_examples()[0])
    with pytest.raises(DecodeError, match="unknown field"):
        msg.CarState.decode(_pack({**d, "extra": 1}))
    del d["speed"]
    with pytest.raises(DecodeError, match="missing field 'speed'"):
        msg.CarState.decode(_pack(d))


def test_fields_added_with_a_scalar_default_may_be_absent_others_not() -> None:
    # an older sender (or recording) without the later fields still decodes, with the defaults
    stop = _raw(msg.EmergencyStop(source="operator", reason="x", t=1.0, lease=5))
    del stop["lease"]
    assert msg.EmergencyStop.decode(_pack(stop)).lease == 0
    status = _raw(_examples()[4])
    del status["strangers"]
    assert msg.CarStatus.decode(_pack(status)).strangers == 0
    # a field without a default stays required, and so does one with an array default
    hb = _raw(msg.MissionHeartbeat(mission="m", lease=1, seq=0))
    del hb["lease"]
    with pytest.raises(DecodeError, match="missing field 'lease'"):
        msg.MissionHeartbeat.decode(_pack(hb))
    st = _raw(_examples()[7])
    del st["planned_path"]
    with pytest.raises(DecodeError, match="missing field 'planned_path'"):
        msg.MissionStatus.decode(_pack(st))


def test_heartbeat_lease_must_be_positive() -> None:
    hb = _raw(msg.MissionHeartbeat(mission="m", lease=1, seq=0))
    with pytest.raises(DecodeError, match="lease"):
        msg.MissionHeartbeat.decode(_pack({**hb, "lease": 0}))
    with pytest.raises(DecodeError, match="live"):
        msg.MissionHeartbeat.decode(_pack({**hb, "live": 1}))


def test_reference_shapes_and_order_are_checked() -> None:
    d = _raw(_reference())
    bad_rows = {**d, "speeds": np.zeros(4).tobytes()}
    with pytest.raises(DecodeError, match="rows"):
        msg.SegmentReference.decode(_pack(bad_rows))
    ragged = {**d, "poses": d["poses"][:-8]}
    with pytest.raises(DecodeError, match="whole number of rows"):
        msg.SegmentReference.decode(_pack(ragged))
    times = np.linspace(1.0, 2.0, 5)
    times[3] = times[2]
    with pytest.raises(DecodeError, match="strictly increasing"):
        msg.SegmentReference.decode(_pack({**d, "times": times.tobytes()}))
    speeds = np.full(5, 0.3)
    speeds[1] = np.nan
    with pytest.raises(DecodeError, match="non-finite"):
        msg.SegmentReference.decode(_pack({**d, "speeds": speeds.tobytes()}))
    bad_formation = {**d, "formation": np.array([[0.5, 0.0, 0.0, 0.0]]).tobytes()}
    with pytest.raises(DecodeError, match="formation"):
        msg.SegmentReference.decode(_pack(bad_formation))
    with pytest.raises(DecodeError, match="phase"):
        msg.SegmentReference.decode(_pack({**d, "phase": "fly"}))
    with pytest.raises(DecodeError, match="mission"):
        msg.SegmentReference.decode(_pack({**d, "mission": "a/b"}))
    with pytest.raises(DecodeError, match="at least one sample"):
        empty = {**d, "times": b"", "poses": b"", "speeds": b"", "curvatures": b""}
        msg.SegmentReference.decode(_pack(empty))


def test_payload_size_cap() -> None:
    with pytest.raises(DecodeError, match="cap"):
        msg.decode_any(b"\x00" * (msg.MAX_PAYLOAD_BYTES + 1))
    big = _reference(msg.MAX_SAMPLES + 1)
    with pytest.raises(DecodeError, match="rows"):
        msg.SegmentReference.decode(big.encode())


def test_garbage_is_rejected() -> None:
    for data in (b"", b"\xc1", b"\x93\x01\x02\x03", b"not msgpack at all", _pack({1: 2})):
        with pytest.raises(DecodeError):
            msg.decode_any(data)


def test_binary_field_names_are_rejected() -> None:
    # msgpack keys may be bytes; mixed with string keys they once raised TypeError (unsortable)
    d = _raw(msg.Ack(ok=True))
    for extra in ({b"x": 1, "y": 2}, {b"reason": ""}):
        body = {k: v for k, v in d.items() if k not in extra}
        with pytest.raises(DecodeError, match="not a string"):
            msg.decode_any(_pack({**body, **extra}))
        with pytest.raises(DecodeError, match="not a string"):
            msg.Ack.decode(_pack({**body, **extra}))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_raise_only_decode_error(data: bytes) -> None:
    with contextlib.suppress(DecodeError):
        msg.decode_any(data)


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(range(len(_examples()))),
    st.text(max_size=3),
    st.one_of(
        st.none(),
        st.integers(-(2**63), 2**63 - 1),
        st.floats(),
        st.text(max_size=5),
        st.binary(max_size=40),
    ),
)
def test_random_field_values_raise_only_decode_error(i: int, key: str, value: object) -> None:
    d = _raw(_examples()[i])
    fields = [k for k in d if k not in ("v", "type")]
    d[fields[len(key) % len(fields)]] = value
    try:
        out = msg.decode_any(_pack(d))
    except DecodeError:
        return
    assert type(out) is type(_examples()[i])


def test_clean_text_makes_any_reason_decodable() -> None:
    reason = msg.clean_text("line one\nline two\t" + "x" * 2000)
    assert "\n" not in reason and len(reason) == msg.MAX_TEXT
    m = msg.EmergencyStop(source="coordinator", reason=reason, t=1.0)
    assert msg.EmergencyStop.decode(m.encode()) == m


@pytest.mark.parametrize("m", _examples(), ids=lambda m: type(m).__name__)
def test_wire_bytes_are_plain_msgpack_of_the_same_map(m: msg.Message) -> None:
    # recordings and peers that read or write with plain msgpack (older builds, converters)
    # see the same bytes: "v" first, then "type", then the fields in declaration order
    data = m.encode()
    wire = msgpack.unpackb(data, raw=False)
    assert list(wire)[:2] == ["v", "type"] and wire["v"] == msg.SCHEMA_VERSION
    assert tuple(wire)[2:] == msg.field_names(type(m))
    assert _pack(wire) == data


@pytest.mark.parametrize("m", _examples(), ids=lambda m: type(m).__name__)
def test_every_number_field_rejects_nan_and_infinity(m: msg.Message) -> None:
    # each range is declared once, with the field; a range also excludes NaN and +/-inf
    d = _raw(m)
    for key, value in d.items():
        if isinstance(value, float) or (
            isinstance(value, list) and value and isinstance(value[0], float)
        ):
            for bad in (math.nan, math.inf, -math.inf):
                broken = bad if isinstance(value, float) else [bad, *value[1:]]
                with pytest.raises(DecodeError, match=key):
                    type(m).decode(_pack({**d, key: broken}))


def test_states_and_modes_are_the_literal_types() -> None:
    assert msg.CAR_STATES == ("idle", "tracking", "holding", "stopped")
    assert msg.CLOCK_MODES == ("lockstep", "realtime")
    assert "repositioning" in msg.MISSION_STATES and "reposition" in msg.PHASES
    d = _raw(msg.ClockTick(tick=1, t=0.05, period=0.05, mode="lockstep"))
    with pytest.raises(DecodeError, match="mode"):
        msg.ClockTick.decode(_pack({**d, "mode": "turbo"}))


def test_replace_copies_a_message() -> None:
    st = _examples()[7]
    assert isinstance(st, msg.MissionStatus)
    other = msg.replace(st, mission="trial-9")
    assert other.mission == "trial-9" and np.array_equal(other.planned_path, st.planned_path)
    assert st.mission == "trial-1"
