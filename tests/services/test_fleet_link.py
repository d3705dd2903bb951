"""The fleet link in process over real zenoh (127.0.0.1, multicast off): seals on the way out,
strangers counted and dropped on zenoh's thread, bounded lanes decoded by one worker in arrival
order, polled heartbeats, sealed queries and replies (services/fleet_link.py)."""

from __future__ import annotations

import json
import logging
import secrets
import threading
import time
from pathlib import Path

import pytest
import zenoh

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Members
from services.fleet_link import PROFILE_ENV, FleetLink, Received, TwinWatch, refuse_a_twin
from tests.support import wait_routed, wait_until

FLEET = "link-test"
LOG = logging.getLogger("test_fleet_link")
SECRET = secrets.token_bytes(32)


def link(session: zenoh.Session, role: str, secret: bytes | None = SECRET) -> FleetLink:
    return FleetLink(session, FLEET, role, secret, Members(2), LOG)


def test_members_pass_strangers_are_counted_on_zenohs_thread(
    hub_and_peer: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = hub_and_peer
    sim = link(a, "sim")
    got: list[Received] = []
    sim.subscribe(keys.car_cmd_all(FLEET), got.append)
    sim.start()
    car0, stranger, impostor = link(b, "car/0"), link(b, "car/0", None), link(b, "car/1")
    pub = car0.publisher(keys.car_cmd(FLEET, 0))
    cmd = msg.CarCommand(car=0, tick=1, speed=0.3, steer=0.0).encode()
    try:

        def delivered() -> bool:
            pub.put(cmd)
            return bool(got)

        wait_until(delivered)
        assert got[0].role == "car/0" and got[0].payload == cmd and not got[0].stranger
        stranger.publisher(keys.car_cmd(FLEET, 0)).put(cmd)  # no seal
        impostor.publisher(keys.car_cmd(FLEET, 0)).put(cmd)  # car 1 on car 0's key
        b.put(keys.car_cmd(FLEET, 0), cmd, attachment=car0.seal(keys.car_cmd(FLEET, 1), cmd))
        wait_until(lambda: sim.strangers.total == 3)
        later = msg.CarCommand(car=0, tick=2, speed=0.3, steer=0.0).encode()
        pub.put(later)  # the member still gets through (the first loop's puts may trail in)
        wait_until(lambda: any(r.payload == later for r in got))
        assert all(r.role == "car/0" and not r.stranger for r in got)
    finally:
        for x in (sim, car0, stranger, impostor):
            x.close()


def test_a_full_lane_drops_the_newest_counted_and_spares_the_other_lanes(
    hub_and_peer: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = hub_and_peer
    rx = link(a, "car/0")
    release = threading.Event()
    seen: list[tuple[str, bytes]] = []

    def slow(r: Received) -> None:
        release.wait(5)
        seen.append((r.key, r.payload))

    rx.subscribe(keys.car_reference(FLEET, 0), slow, capacity=4, max_bytes=1 << 20)
    rx.subscribe(keys.clock(FLEET), lambda r: seen.append((r.key, r.payload)), capacity=64)
    rx.start()
    coord, sim = link(b, "coordinator"), link(b, "sim")
    refs = coord.publisher(keys.car_reference(FLEET, 0))
    clock = sim.publisher(keys.clock(FLEET))
    try:
        wait_routed(a, b)  # the subscriptions are known to b (else the first samples are lost)
        for k in range(20):
            refs.put(b"ref%d" % k)
        clock.put(b"tick")
        wait_until(lambda: rx.lane_drops.total >= 15)
        _, high, dropped = rx.lanes()[keys.car_reference(FLEET, 0)]
        assert high <= 4 and dropped == rx.lane_drops.total
        release.set()
        wait_until(lambda: len(seen) >= 1 + (20 - dropped))
        # a lane keeps its order (zenoh does not order samples of different keys)
        kept = [p for k, p in seen if k != keys.clock(FLEET)]
        assert kept == sorted(kept, key=lambda p: int(p[3:])) and len(kept) <= 5
        assert (keys.clock(FLEET), b"tick") in seen  # the other lane was not crowded out
    finally:
        release.set()
        for x in (rx, coord, sim):
            x.close()


def test_polled_heartbeats_wait_in_zenoh_and_are_dated_the_previous_take(
    hub_and_peer: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = hub_and_peer
    rx = link(a, "sim")
    beats = rx.channel(keys.mission_heartbeat(FLEET), capacity=8)
    coord, stranger = link(b, "coordinator"), link(b, "coordinator", None)
    pub = coord.publisher(keys.mission_heartbeat(FLEET))
    try:
        hb = msg.MissionHeartbeat(mission="m", lease=1, seq=0).encode()

        def beat_delivered() -> bool:
            pub.put(hb)
            return bool(beats.take(time.monotonic()))

        wait_until(beat_delivered)
        t0 = time.monotonic()
        assert beats.take(t0) == []
        # a plain subscriber beside the ring sees each sample as the session routes it to both
        seen: list[int] = []
        counter = a.declare_subscriber(keys.mission_heartbeat(FLEET), lambda s: seen.append(1))
        for _ in range(20):  # more than the ring holds
            pub.put(hb)
        stranger.publisher(keys.mission_heartbeat(FLEET)).put(hb)
        wait_until(lambda: len(seen) >= 21, 5, "the 21 heartbeats at the hub")
        counter.undeclare()
        got = beats.take(time.monotonic())
        assert 1 <= len(got) <= 8 and all(r.role == "coordinator" and r.at == t0 for r in got)
    finally:
        for x in (rx, coord, stranger):
            x.close()


def test_queries_and_replies_are_sealed_and_checked(
    hub_and_peer: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = hub_and_peer
    sim = link(a, "sim")
    key = keys.sim_stats(FLEET)
    q = a.declare_queryable(key, zenoh.handlers.FifoChannel(8))
    verdicts: list[str] = []
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            query = q.try_recv()
            if query is None:
                time.sleep(0.005)
                continue
            _, verdict = sim.verify_query(query, key)
            verdicts.append(verdict.role or verdict.reason)
            sim.reply(query, key, msg.Ack(ok=verdict.ok).encode())

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    operator, stranger = link(b, "operator"), link(b, "operator", None)
    try:
        wait_routed(a, b)  # b knows a's queryable: a query now reaches it
        (reply,) = operator.query(key, b"", 5.0)
        assert reply.role == "sim" and msg.Ack.decode(reply.payload).ok
        # a stranger's query is refused; and its unsealed reply would be left out
        (refusal,) = stranger.query(key, b"", 5.0)
        assert not msg.Ack.decode(refusal.payload).ok
        assert verdicts[0] == "operator" and "no seal" in verdicts[1]
    finally:
        stop.set()
        server.join(2)
        q.undeclare()
        for x in (sim, operator, stranger):
            x.close()


def test_a_twin_is_told_by_its_incarnation_and_a_starting_member_refuses_a_declared_role(
    hub_and_peer: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """Two processes sealing as car/0: each one's TwinWatch names the other's incarnation, never
    its own; a member whose role's token is declared already refuses to start, naming it."""
    a, b = hub_and_peer
    first, second = link(a, "car/0"), link(b, "car/0")
    key = keys.car_status(FLEET, 0)
    heard: list[bytes] = []
    TwinWatch(first, key, heard.append)
    first.start()
    second.start()
    token = a.liveliness().declare_token(keys.alive_car(FLEET, 0))
    try:
        refuse_a_twin(b, keys.alive_car(FLEET, 1), "car/1")  # nobody runs as car 1
        refused: list[str] = []

        def refuses() -> bool:  # once the token reached b's side
            try:
                refuse_a_twin(b, keys.alive_car(FLEET, 0), "car/0")
            except CarpushError as err:
                refused.append(str(err))
            return bool(refused)

        wait_until(refuses, 10, "car/0's token to be seen")
        assert "car/0 already runs on this fleet" in refused[0]
        status = msg.CarStatus(
            car=0, state="idle", ref_id=-1, tick=0, tracking_error_m=0.0, decode_errors=0,
            commands=0,
        ).encode()  # fmt: skip
        own = first.publisher(key)
        other = second.publisher(key)

        def told() -> bool:
            own.put(status)
            other.put(status)
            return bool(heard)

        wait_until(told, 10, "the twin named")
        assert heard == [second.epoch] and second.epoch != first.epoch
    finally:
        token.undeclare()
        first.close()
        second.close()


def test_a_link_writes_where_its_time_goes_when_asked(
    hub_and_peer: tuple[zenoh.Session, zenoh.Session],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With CARPUSH_TICK_PROFILE set, each link writes its profile (seal and put on the way out,
    verify, handoff, decode and handlers on the way in) to <role>.json, stamped and refreshed."""
    monkeypatch.setenv(PROFILE_ENV, str(tmp_path))
    a, b = hub_and_peer
    sim = link(a, "sim")
    got: list[msg.CarCommand] = []

    def handler(rx: Received) -> None:
        m = sim.drops.decode_payload(msg.CarCommand, rx.key, rx.payload)
        if m is not None:
            got.append(m)

    sim.subscribe(keys.car_cmd_all(FLEET), handler)
    sim.start()
    car0 = link(b, "car/0")
    car0.start()
    pub = car0.publisher(keys.car_cmd(FLEET, 0))
    cmd = msg.CarCommand(car=0, tick=1, speed=0.3, steer=0.0).encode()
    try:

        def delivered() -> bool:
            pub.put(cmd)
            return bool(got)

        wait_until(delivered)
        sent = time.monotonic()

        def written(role: str, phases: set[str]) -> bool:
            path = tmp_path / f"{role}.json"
            if not path.exists():
                return False
            snap = json.loads(path.read_text())
            return snap["written"] > sent and phases <= set(snap["seconds"])

        wait_until(lambda: written("sim", {"verify", "handoff", "decode", "handlers"}))
        wait_until(lambda: written("car-0", {"seal", "put"}))
        snap = json.loads((tmp_path / "sim.json").read_text())
        assert snap["role"] == "sim" and all(v >= 0.0 for v in snap["seconds"].values())
    finally:
        for x in (sim, car0):
            x.close()
