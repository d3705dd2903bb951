"""Encode and decode cost of the fleet's messages, and how many malformed payloads they reject.

Timing: for each message type (realistic sizes: a 300-sample pushing reference with one
formation row, a mission status carrying a 100-pose planned path, scalar messages as the
services send them), ``encode()`` and ``Type.decode(bytes)`` are timed in ``--rounds`` rounds of
``--calls`` calls each; the figure is the median over rounds of the CPU time per call (us).

Rejection: from each type's valid wire map (read back with plain msgpack, so the set does not
depend on the implementation under test) a fixed set of malformed payloads is derived: every
field with a wrong type (a string, null, a bool, a list or bytes where something else belongs),
NaN and +/-inf in every number, out-of-range numbers, every required field missing, an unknown
field, a non-string key, a wrong or missing version or tag, truncated payloads, trailing bytes,
bad arrays (partial rows, NaN rows, wrong lengths, non-increasing times) and over-long or
control-character text. A payload counts as rejected when ``decode`` raises
``carpush_common.errors.DecodeError``; any other exception is counted as a crash, and an
accepted payload is listed by name.

Usage: python benchmarks/bench_messages.py [--rounds 31] [--calls 2000] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import statistics
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from carpush_common.errors import DecodeError
from carpush_common.fleet import messages as msg

ROOT = Path(__file__).resolve().parents[1]

# fields a sender may leave out (older senders, recordings): not "missing" when absent
OPTIONAL = {
    "car_command": {"compute_s"},
    "clock_tick": {"epoch"},
    "tick_ack": {"mission"},
    "mission_status": {"planned_path", "decode_errors", "replans", "strangers"},
    "mission_heartbeat": {"live"},
}
REFERENCE_SAMPLES = 300  # a 15 s push at dt = 0.05 s
PLANNED_POSES = 100  # a 20 m object path at 0.2 m primitives


def samples() -> list[msg.Message]:
    """One realistic message of each benchmarked type."""
    k = REFERENCE_SAMPLES
    t = 12.35 + 0.05 * np.arange(k)
    s = np.linspace(0.0, 4.0, k)
    poses = np.column_stack([s, 0.1 * np.sin(s), 0.1 * np.cos(s)])
    path = np.column_stack(
        [
            np.linspace(0.0, 20.0, PLANNED_POSES),
            np.zeros(PLANNED_POSES),
            0.01 * np.arange(PLANNED_POSES),
        ]
    )
    return [
        msg.CarState(car=1, tick=247, t=12.35, pose=(1.234, -0.456, 0.789), speed=0.3, steer=-0.12),
        msg.CarCommand(car=1, tick=247, speed=0.29, steer=-0.11, compute_s=0.0123),
        msg.ObjectState(tick=247, t=12.35, pose=(1.5, 0.1, 0.02), twist=(0.3, 0.0, 0.01)),
        msg.SegmentReference(
            car=1,
            mission="case1-seed7",
            ref_id=3,
            phase="push",
            segment=0,
            times=t,
            poses=poses,
            speeds=np.full(k, 0.3),
            curvatures=np.full(k, 0.05),
            formation=np.array([[0.0, 0.0, -0.45, 0.0]]),
        ),
        msg.ClockTick(tick=247, t=12.35, period=0.05, mode="lockstep", epoch=2),
        msg.TickAck(tick=247, ref_ids=(3, 4), mission="case1-seed7"),
        msg.MissionStatus(
            mission="case1-seed7",
            state="pushing",
            reason="",
            segment=0,
            n_segments=1,
            tick=247,
            t=12.35,
            object_pose=(1.5, 0.1, 0.02),
            planned_path=path,
            decode_errors=0,
            replans=1,
        ),
        msg.MissionHeartbeat(mission="case1-seed7", lease=5, seq=120, live=True),
    ]


def per_call_us(fn: Callable[[], object], rounds: int, calls: int) -> float:
    """Median over ``rounds`` of the mean CPU time (us, this thread's) of one of ``calls``
    consecutive calls: CPU time, so that a round the scheduler interrupts on a shared machine
    does not count the time others ran."""
    times = []
    for _ in range(rounds):
        t0 = time.thread_time()
        for _ in range(calls):
            fn()
        times.append((time.thread_time() - t0) / calls * 1e6)
    return statistics.median(times)


def _pack(m: Any) -> bytes:
    return bytes(msgpack.packb(m, use_bin_type=True))


def _bad_values(value: Any) -> Iterator[tuple[str, Any]]:
    """Malformed replacements for a field whose valid wire value is ``value``."""
    if isinstance(value, bool):
        yield "int", 1
        yield "string", "true"
        yield "null", None
    elif isinstance(value, int):
        yield "string", "7"
        yield "null", None
        yield "bool", True
        yield "float", 7.5
        yield "huge", 1 << 60
        yield "negative", -(1 << 60)
        yield "list", [1]
    elif isinstance(value, float):
        yield "string", "0.5"
        yield "null", None
        yield "bool", False
        yield "nan", math.nan
        yield "inf", math.inf
        yield "-inf", -math.inf
        yield "huge", 1e300
        yield "-huge", -1e300
        yield "bytes", b"\x00" * 8
    elif isinstance(value, str):
        yield "int", 5
        yield "null", None
        yield "too long", "a" * 5000
        yield "control char", "ok\x00\n"
        yield "bytes", b"abc"
    elif isinstance(value, list):
        yield "string", "1,2,3"
        yield "null", None
        if value and isinstance(value[0], float):  # a pose or twist: exactly three numbers
            yield "short", value[:-1]
            yield "long", [*value, 0.0]
        else:  # ids, one per car: at most MAX_CARS
            yield "long", [0] * (msg.MAX_CARS + 1)
        if value:
            yield "string item", ["x", *value[1:]]
            yield "nan item", [math.nan, *value[1:]]
            yield "huge item", [1e300, *value[1:]]
    elif isinstance(value, bytes):
        yield "list", [0.0, 1.0, 2.0]
        yield "string", "abc"
        yield "partial row", value[:-1] if value else b"\x00" * 7
        if value:
            nan = np.frombuffer(value, dtype="<f8").copy()
            nan[0] = np.nan
            yield "nan row", nan.tobytes()
            inf = np.frombuffer(value, dtype="<f8").copy()
            inf[-1] = np.inf
            yield "inf row", inf.tobytes()
            huge = np.frombuffer(value, dtype="<f8").copy()
            huge[0] = 1e300
            yield "huge row", huge.tobytes()


def malformed(sample: msg.Message) -> list[tuple[str, bytes]]:
    """Named malformed payloads derived from ``sample``'s valid wire map."""
    data = sample.encode()
    wire: dict[str, Any] = msgpack.unpackb(data, raw=False)
    tag = wire["type"]
    out: list[tuple[str, bytes]] = []
    for key, value in wire.items():
        if key in ("v", "type"):
            continue
        for what, bad in _bad_values(value):
            out.append((f"{key}: {what}", _pack({**wire, key: bad})))
        if key not in OPTIONAL.get(tag, set()):
            out.append((f"{key}: missing", _pack({k: v for k, v in wire.items() if k != key})))
    out += [
        ("extra field", _pack({**wire, "junk": 1})),
        ("non-string key", _pack({**wire, 1: 2})),
        ("version 2", _pack({**wire, "v": 2})),
        ("version as string", _pack({**wire, "v": "1"})),
        ("no version", _pack({k: v for k, v in wire.items() if k != "v"})),
        ("other tag", _pack({**wire, "type": "car_status" if tag != "car_status" else "ack"})),
        ("unknown tag", _pack({**wire, "type": "nope"})),
        ("no tag", _pack({k: v for k, v in wire.items() if k != "type"})),
        ("not a map", _pack(list(wire.values()))),
        ("empty", b""),
        ("truncated to 1 B", data[:1]),
        ("truncated to half", data[: len(data) // 2]),
        ("truncated by 1 B", data[:-1]),
        ("trailing byte", data + b"\x00"),
        ("garbage", b"\xc1\xff\x00garbage"),
    ]
    if tag == "segment_reference":
        times = np.frombuffer(wire["times"], dtype="<f8").copy()
        times[5] = times[4]
        out.append(("times not increasing", _pack({**wire, "times": times.tobytes()})))
        out.append(("speeds one row short", _pack({**wire, "speeds": wire["speeds"][:-8]})))
        out.append(("poses one row short", _pack({**wire, "poses": wire["poses"][:-24]})))
        out.append(
            (
                "no samples",
                _pack(
                    {**wire, **dict.fromkeys(("times", "speeds", "curvatures"), b""), "poses": b""}
                ),
            )
        )
        out.append(("bad phase", _pack({**wire, "phase": "dance"})))
        formation = np.array([[0.5, 0.0, -0.45, 0.0]]).tobytes()
        out.append(("formation car id not whole", _pack({**wire, "formation": formation})))
    if tag in ("clock_tick",):
        out.append(("bad mode", _pack({**wire, "mode": "turbo"})))
        out.append(("period zero", _pack({**wire, "period": 0.0})))
    if tag == "mission_status":
        out.append(("bad state", _pack({**wire, "state": "asleep"})))
    if tag == "mission_heartbeat":
        out.append(("lease 0", _pack({**wire, "lease": 0})))
    if tag in ("mission_heartbeat", "mission_status", "tick_ack", "segment_reference"):
        out.append(("mission id with space", _pack({**wire, "mission": "a b"})))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--rounds", type=int, default=31)
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)

    rows: list[dict[str, Any]] = []
    print(
        f"{'message':<18} {'bytes':>6} {'encode us':>10} {'decode us':>10} {'rejected':>12} {'crashes':>8}"
    )
    for sample in samples():
        cls = type(sample)
        data = sample.encode()
        if cls.decode(data) != sample:
            raise SystemExit(f"{cls.__name__}: decode(encode(m)) != m")
        # large messages: fewer calls per round, the same rounds
        calls = max(50, args.calls // max(1, len(data) // 256))
        enc = per_call_us(sample.encode, args.rounds, calls)
        dec = per_call_us(functools.partial(cls.decode, data), args.rounds, calls)
        accepted, crashes = [], []
        cases = malformed(sample)
        for name, payload in cases:
            try:
                cls.decode(payload)
                accepted.append(name)
            except DecodeError:
                pass
            except Exception as err:  # a crash, not a clean rejection
                crashes.append(f"{name}: {type(err).__name__}: {err}")
        rejected = len(cases) - len(accepted) - len(crashes)
        rows.append(
            {
                "message": cls.__name__,
                "bytes": len(data),
                "encode_us": round(enc, 3),
                "decode_us": round(dec, 3),
                "malformed": len(cases),
                "rejected": rejected,
                "accepted": accepted,
                "crashes": crashes,
            }
        )
        print(
            f"{cls.__name__:<18} {len(data):>6} {enc:>10.2f} {dec:>10.2f} "
            f"{f'{rejected}/{len(cases)}':>12} {len(crashes):>8}"
        )
        for name in accepted:
            print(f"    accepted: {name}")
        for line in crashes:
            print(f"    crash: {line}")
    total = sum(r["malformed"] for r in rows)
    rejected_all = sum(r["rejected"] for r in rows)
    print(f"rejected {rejected_all} of {total} malformed payloads")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "rounds": args.rounds}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
