"""The service classes in this process, driven by messages (the way dora-rs tests a node with a
mock node): ``CoordinatorService``, ``SimService`` and ``CarService`` are built on a session,
the test plays the rest of the fleet (sealed as its members, or as a stranger) and asserts what
the service published.

Every test runs on the fake session (tests/fake_zenoh.py: the service's real FleetLink on a local
bus); those parametrized with ``bus`` run again beside it on real zenoh sessions on 127.0.0.1
(the service on a peer connected to the test's hub).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from carpush_common.config import load_scenario
from carpush_common.control.params import MppiParams
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.freshness import LeaderParams
from carpush_common.fleet.membership import SEAL_MAGIC, Sealer
from carpush_common.fleet.safety import SafetyParams
from carpush_common.mission.params import MissionParams
from carpush_common.mission.plan_legs import initial_car_poses
from carpush_common.planning.pipeline import make_plan
from carpush_common.sim.lockstep import STOPPED_SPEED
from carpush_common.sim.params import SimParams
from services import transport
from services.car_service import CarOptions, CarService
from services.coordinator import CoordinatorOptions, CoordinatorService
from services.sim_service import SimOptions, SimService
from tests.fake_zenoh import FakeSession
from tests.support import open_hub, open_peer, wait_routed, wait_until

ROOT = Path(__file__).resolve().parents[2]
CASE1 = ROOT / "scenarios" / "case1.toml"
FLEET = "inproc"
SECRET = bytes(range(32))
LOG = logging.getLogger("test_services_inprocess")
# the fleet's periods, with the leases and loss margins widened: the test's players run on a
# loaded 2-core machine, where a 0.05 s beat can be late by more than the 0.25 s default lease
SAFETY = SafetyParams(
    lease_timeout=1.0, lease_timeout_lockstep=1.0, lost_after=1.0, lost_after_lockstep=1.5
)


def sealed_by(attachment: bytes | None) -> str | None:
    """The role a seal names (not verified: the service's own link verified what it took)."""
    n = len(SEAL_MAGIC)
    if not attachment or attachment[:n] != SEAL_MAGIC:
        return None
    return attachment[n + 1 : n + 1 + attachment[n]].decode()


class Bus:
    """The fleet around one service: ``session`` is the service's; the test puts as a member
    (sealed) or a stranger (``role`` None), declares tokens, queries, and reads what a role
    published."""

    session: Any  # the service's
    sender: Any  # the session the test puts, declares and queries from

    def __init__(self) -> None:
        self._sealers: dict[str, Sealer] = {}
        self._tokens: list[Any] = []

    def seal(self, role: str | None, key: str, payload: bytes) -> bytes | None:
        if role is None:
            return None
        sealer = self._sealers.setdefault(role, Sealer(SECRET, role))
        return sealer.seal(key, payload)

    def put(self, role: str | None, key: str, payload: bytes) -> None:
        self.sender.put(key, payload, attachment=self.seal(role, key, payload))

    def records(self) -> list[tuple[str, bytes, bytes | None]]:
        raise NotImplementedError

    def token(self, key: str) -> Any:
        t = self.sender.liveliness().declare_token(key)
        self._tokens.append(t)
        return t

    def query(self, role: str | None, key: str, payload: bytes, timeout: float) -> list[bytes]:
        att = self.seal(role, key, payload)
        return [
            bytes(r.ok.payload.to_bytes())
            for r in self.sender.get(key, payload=payload, attachment=att, timeout=timeout)
            if r.ok is not None
        ]

    def published(self, key: str, role: str) -> list[bytes]:
        """What ``role`` put on keys matching ``key``, in order."""
        expr = zenoh.KeyExpr(key)
        return [
            data
            for k, data, att in self.records()
            if sealed_by(att) == role and expr.intersects(zenoh.KeyExpr(k))
        ]

    def decoded(self, cls: type[Any], key: str, role: str) -> list[Any]:
        return [cls.decode(d) for d in self.published(key, role)]

    def routed(self) -> None:
        """Wait until the test's side knows every subscription and queryable the service
        declared (a real network only)."""

    def close(self) -> None:
        for t in self._tokens:
            with contextlib.suppress(zenoh.ZError):
                t.undeclare()


class FakeBus(Bus):
    def __init__(self, session: FakeSession) -> None:
        super().__init__()
        self.session = session
        self.sender = session

    def records(self) -> list[tuple[str, bytes, bytes | None]]:
        return [(p.key, p.payload, p.attachment) for p in list(self.session.puts)]


class ZenohBus(Bus):
    """The test's hub session records every sample of the fleet; the service's session is a
    peer connected to it."""

    def __init__(self, hub: zenoh.Session, service_session: zenoh.Session) -> None:
        super().__init__()
        self.hub = hub
        self.sender = hub
        self.session = service_session
        self._lock = threading.Lock()
        self._records: list[tuple[str, bytes, bytes | None]] = []
        self._sub = hub.declare_subscriber(keys.fleet_all(FLEET), self._record)

    def _record(self, sample: zenoh.Sample) -> None:
        att = None if sample.attachment is None else bytes(sample.attachment.to_bytes())
        with self._lock:
            self._records.append((str(sample.key_expr), transport.payload_bytes(sample), att))

    def records(self) -> list[tuple[str, bytes, bytes | None]]:
        with self._lock:
            return list(self._records)

    def routed(self) -> None:
        wait_routed(self.session, self.hub)

    def close(self) -> None:
        super().close()
        self._sub.undeclare()


@pytest.fixture
def fake_bus(fake_session: FakeSession) -> Iterator[Bus]:
    bus = FakeBus(fake_session)
    yield bus
    bus.close()
    assert not fake_session.errors, fake_session.errors


@pytest.fixture(params=["fake", "zenoh"])
def bus(request: pytest.FixtureRequest) -> Iterator[Bus]:
    """The fake session, then real zenoh sessions on 127.0.0.1."""
    if request.param == "fake":
        with FakeSession() as fake:
            b: Bus = FakeBus(fake)
            yield b
            b.close()
            assert not fake.errors, fake.errors
        return
    hub, endpoint = open_hub()
    with hub, open_peer(endpoint) as peer:
        b = ZenohBus(hub, peer)
        yield b
        b.close()


@contextlib.contextmanager
def running(service: Any, bus: Bus) -> Iterator[transport.StopFlag]:
    """``service.run`` on a thread of its own, once ``bus`` is routed to it; stopped and closed
    on exit."""
    stop = transport.StopFlag()
    thread = threading.Thread(target=service.run, args=(stop,), name="service", daemon=True)
    try:
        bus.routed()
        thread.start()
        yield stop
    finally:
        stop.event.set()
        if thread.is_alive():
            thread.join(10.0)
        service.close()
    assert not thread.is_alive(), "the service's main loop did not stop"


class Player:
    """Plays members of the fleet every ``period`` s on a thread: ``step()`` is called each
    round (the test's closure puts what a member would)."""

    def __init__(self, step: Callable[[], None], period: float = 0.05) -> None:
        self._step = step
        self._period = period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="player", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            with contextlib.suppress(zenoh.ZError):
                self._step()

    def __enter__(self) -> Player:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)


SCENARIO = load_scenario(CASE1)
START_POSES = initial_car_poses(make_plan(SCENARIO), SCENARIO.robots.car)


def car_state(car: int, tick: int, pose: Any | None = None) -> bytes:
    p = START_POSES[car] if pose is None else pose
    return msg.CarState(
        car=car,
        tick=tick,
        t=0.05 * tick,
        pose=(float(p[0]), float(p[1]), float(p[2])),
        speed=0.0,
        steer=0.0,
    ).encode()


def heartbeat(
    mission: str, lease: int, seq: int, live: bool = True, epochs: msg.Epochs = ()
) -> bytes:
    """A heartbeat as the coordinator sends it, naming the members' incarnations ``epochs``
    (a member's gate takes only one that names its own: ``link.epoch``)."""
    return msg.MissionHeartbeat(
        mission=mission, lease=lease, seq=seq, live=live, epochs=epochs
    ).encode()


# ------------------------------------------------------------------------------------------
# the coordinator


# the test's fleet has one coordinator: it need not listen for another for long
LEADER = LeaderParams(period=0.02, timeout=0.1, wait=0.15)


def coordinator_options(**changes: Any) -> CoordinatorOptions:
    """The test fleet's coordinator, with ``changes``."""
    base = CoordinatorOptions(
        fleet=FLEET,
        scenario=SCENARIO,
        params=MissionParams(),
        feedback=False,
        secret=SECRET,
        safety=SAFETY,
        leader=LEADER,
    )
    return dataclasses.replace(base, **changes)


def coordinator(bus: Bus) -> CoordinatorService:
    return CoordinatorService(bus.session, coordinator_options(), LOG)


def leads(service: CoordinatorService, bus: Bus) -> None:
    """Wait until ``service`` leads and its queryables answer on ``bus`` (on real zenoh a new
    queryable takes a moment to be known to the querying session)."""
    wait_until(lambda: service.leading, 10, "the coordinator to lead")
    wait_until(
        lambda: bool(bus.query("operator", keys.mission_status(FLEET), b"", 1.0)),
        10,
        "the leader's queryables to answer",
    )


def test_coordinator_refuses_requests_it_cannot_serve_and_says_why(bus: Bus) -> None:
    """A missing member, a malformed request, a stranger's request: each gets a failed status
    naming the reason; the coordinator counts the malformed one and the stranger."""
    bus.token(keys.alive_sim(FLEET))  # the cars are missing
    service = coordinator(bus)
    key = keys.mission(FLEET)
    with running(service, bus):
        leads(service, bus)
        request = msg.MissionRequest(mission="m-missing").encode()
        (reply,) = bus.query("operator", key, request, 20.0)
        status = msg.MissionStatus.decode(reply)
        assert (status.mission, status.state) == ("m-missing", "failed")
        assert "missing services: car/0, car/1" in status.reason

        (reply,) = bus.query("operator", key, b"\x01\x02", 20.0)
        status = msg.MissionStatus.decode(reply)
        assert status.state == "failed" and "malformed mission request" in status.reason
        assert service.drops.total >= 1

        (reply,) = bus.query(None, key, request, 20.0)
        status = msg.MissionStatus.decode(reply)
        assert status.state == "failed" and "refused" in status.reason
        assert service.link.strangers.total >= 1
        assert service.mission is None


def test_of_two_coordinators_one_leads_the_other_stands_by_and_takes_over(bus: Bus) -> None:
    """Two coordinators on one fleet: exactly one leads (it alone holds the coordinator's token
    and answers missions); the other stands by and answers nothing; when the leader goes, the
    standby leads."""
    first, second = coordinator(bus), coordinator(bus)
    with running(first, bus), running(second, bus):
        wait_until(lambda: first.leading or second.leading, 10, "a coordinator to lead")
        deadline = time.monotonic() + 4 * LEADER.timeout
        while time.monotonic() < deadline:  # and it stays that way
            assert first.leading != second.leading
            time.sleep(LEADER.period)
        leader, standby = (first, second) if first.leading else (second, first)
        assert leader.seat.mission_queryable is not None and standby.seat.mission_queryable is None
        assert standby.seat.token is None
        leader.guard.stopping.set()  # the leader's claims stop (as if it hung or was cut off)
        wait_until(lambda: standby.leading, 10, "the standby to take over")
        assert standby.seat.mission_queryable is not None and standby.seat.token is not None


def test_coordinator_answers_the_operator_during_a_flood_with_the_true_reason(bus: Bus) -> None:
    """A stranger floods unsealed mission requests and another operator incarnation floods
    sealed ones: the stranger's are refused on arrival (never queued), the member's beyond its
    rate are refused saying so, the intake stays within its bound, and the operator's request
    sent amid the flood is answered with the true reason (the cars are missing)."""
    bus.token(keys.alive_sim(FLEET))
    service = coordinator(bus)
    service.member_wait = 0.2
    key = keys.mission(FLEET)
    flooder = Sealer(SECRET, "operator")  # another incarnation of the operator's role
    flood_replies: list[msg.MissionStatus] = []
    done = threading.Event()

    def flood() -> None:
        i = 0
        while not done.is_set() and i < 3000:
            i += 1
            req = msg.MissionRequest(mission=f"flood-{i}").encode()
            att = flooder.seal(key, req) if i % 2 else None
            for r in bus.sender.get(key, payload=req, attachment=att, timeout=0.05):
                if r.ok is not None:
                    flood_replies.append(msg.MissionStatus.decode(bytes(r.ok.payload.to_bytes())))

    with running(service, bus):
        leads(service, bus)
        thread = threading.Thread(target=flood, daemon=True)
        thread.start()
        try:
            wait_until(lambda: len(flood_replies) >= 50, 30, "the flood to be answered")
            request = msg.MissionRequest(mission="mine").encode()
            (reply,) = bus.query("operator", key, request, 20.0)
        finally:
            done.set()
            thread.join(10)
        status = msg.MissionStatus.decode(reply)
        assert (status.mission, status.state) == ("mine", "failed")
        assert status.reason == "missing services: car/0, car/1", status.reason
        reasons = {r.reason.split(":")[0] for r in flood_replies}
        assert "refused" in reasons  # the stranger's
        assert any("rate limited" in r.reason or "waiting" in r.reason for r in flood_replies)
        params = service.intake.params
        assert len(service.intake) <= params.queue and service.intake.senders <= 2
        assert service.intake.admitted < 3000 // 2


def standing_fleet(bus: Bus) -> tuple[Callable[[], None], dict[int, bool]]:
    """The members' tokens on ``bus``, and a round of a lockstep fleet that stands still (each
    car's status while ``talking[car]``, every state of the tick, then its clock tick) with
    ``talking``."""
    for token in (keys.alive_sim(FLEET), keys.alive_car(FLEET, 0), keys.alive_car(FLEET, 1)):
        bus.token(token)
    talking = {0: True, 1: True}
    tick = [0]

    def fleet_round() -> None:
        for car, on in talking.items():
            if on:
                status = msg.CarStatus(
                    car=car,
                    state="idle",
                    ref_id=-1,
                    tick=tick[0],
                    tracking_error_m=0.0,
                    decode_errors=0,
                    commands=0,
                ).encode()
                bus.put(f"car/{car}", keys.car_status(FLEET, car), status)
        for car in (0, 1):
            bus.put("sim", keys.car_state(FLEET, car), car_state(car, tick[0]))
        obj = msg.ObjectState(
            tick=tick[0], t=0.05 * tick[0], pose=SCENARIO.object.start, twist=(0.0, 0.0, 0.0)
        )
        bus.put("sim", keys.object_state(FLEET), obj.encode())
        clock = msg.ClockTick(tick=tick[0], t=0.05 * tick[0], period=0.05, mode="lockstep")
        bus.put("sim", keys.clock(FLEET), clock.encode())
        # a few ticks only: the object stands still, and the mission would fail on its
        # deviation from the plan after about 1.3 s of sim time
        tick[0] = min(tick[0] + 1, 10)

    return fleet_round, talking


def test_coordinator_runs_a_mission_and_fails_it_when_a_car_falls_silent(fake_bus: Bus) -> None:
    """Accepted: the release and live heartbeats of its lease go out, then references and tick
    acks naming it; car 1's status stops: within the lockstep loss margin the mission fails
    naming car 1, the coordinator engages the e-stop for that lease and the heartbeats end."""
    bus = fake_bus
    fleet_round, talking = standing_fleet(bus)
    service = coordinator(bus)
    with Player(fleet_round), running(service, bus):
        leads(service, bus)
        (reply,) = bus.query("operator", keys.mission(FLEET), msg.MissionRequest("m1").encode(), 30)
        accepted = msg.MissionStatus.decode(reply)
        assert accepted.state == "accepted", accepted.reason
        releases = bus.decoded(msg.EmergencyStop, keys.estop_release(FLEET), "coordinator")
        lease = releases[0].lease
        assert lease > 0 and all(not r.engaged and r.lease == lease for r in releases)
        wait_until(
            lambda: (
                len(bus.published(keys.car_reference(FLEET, 1), "coordinator")) > 0
                and len(bus.published(keys.clock_ack(FLEET), "coordinator")) > 3
            ),
            20,
            "references and tick acks",
        )
        beats = bus.decoded(msg.MissionHeartbeat, keys.mission_heartbeat(FLEET), "coordinator")
        assert beats and all((b.mission, b.lease, b.live) == ("m1", lease, True) for b in beats)
        # the heartbeats and the release name the incarnation of every member that drives
        named = {"sim", "car/0", "car/1"}
        assert all(set(dict(m.epochs)) == named for m in [*beats, *releases])
        for car in (0, 1):
            refs = bus.decoded(msg.SegmentReference, keys.car_reference(FLEET, car), "coordinator")
            assert all(r.mission == "m1" and r.car == car for r in refs)
        acks = bus.decoded(msg.TickAck, keys.clock_ack(FLEET), "coordinator")
        assert all(a.mission == "m1" and len(a.ref_ids) == 2 for a in acks)

        talking[1] = False  # car 1's controller hangs

        def failed() -> list[msg.MissionStatus]:
            statuses = bus.decoded(msg.MissionStatus, keys.mission_status(FLEET), "coordinator")
            return [s for s in statuses if s.state == "failed"]

        wait_until(failed, 10 + 2 * SAFETY.lost_after_lockstep, "the mission to fail")
        assert "car/1" in failed()[0].reason, failed()[0].reason
        wait_until(
            lambda: bus.decoded(msg.EmergencyStop, keys.estop(FLEET), "coordinator"), 5, "e-stop"
        )
        stop = bus.decoded(msg.EmergencyStop, keys.estop(FLEET), "coordinator")[0]
        assert stop.engaged and stop.lease == lease
        wait_until(
            lambda: any(
                not b.live
                for b in bus.decoded(
                    msg.MissionHeartbeat, keys.mission_heartbeat(FLEET), "coordinator"
                )
            ),
            5,
            "the heartbeats' end",
        )
        assert service.mission is None or service.mission.finished


# ------------------------------------------------------------------------------------------
# a car


def car(bus: Bus, car_id: int = 0) -> CarService:
    params = MppiParams(num_samples=32, horizon=10)
    options = CarOptions(
        fleet=FLEET,
        car_id=car_id,
        scenario=SCENARIO,
        params=params,
        hold_after=0.5,
        secret=SECRET,
        safety=SAFETY,
    )
    return CarService(bus.session, options, LOG)


def test_car_answers_an_emergency_stop_at_once_even_from_a_stranger(bus: Bus) -> None:
    """An e-stop is always honoured: the car commands zero at once and counts the stranger."""
    service = car(bus)
    with running(service, bus):
        wait_until(lambda: bus.published(keys.car_status(FLEET, 0), "car/0"), 10, "a status")
        stop = msg.EmergencyStop(source="someone", reason="test", t=0.0).encode()

        def zero_command() -> bool:
            bus.put(None, keys.estop(FLEET), stop)  # repeated until heard (real zenoh routes)
            cmds = bus.decoded(msg.CarCommand, keys.car_cmd(FLEET, 0), "car/0")
            return bool(cmds)

        wait_until(zero_command, 10, "the car's zero command", step=0.05)
        (cmd,) = bus.decoded(msg.CarCommand, keys.car_cmd(FLEET, 0), "car/0")
        assert (cmd.car, cmd.speed, cmd.steer) == (0, 0.0, 0.0)
        assert service.agent.gate.stop is not None and service.link.strangers.total >= 1


def test_car_answers_a_lockstep_tick_without_a_mission_with_zero(fake_bus: Bus) -> None:
    """Tick k's ack (no reference named) once every car's state of tick k is in: a zero
    command for tick k; its status says idle; a malformed state and a state on the wrong key
    are counted, not fatal."""
    bus = fake_bus
    service = car(bus)
    with running(service, bus):
        bus.put("sim", keys.car_state(FLEET, 0), b"\xc1 not msgpack")
        bus.put("sim", keys.car_state(FLEET, 1), car_state(0, 3))  # car 0's state on car 1's key
        for c in (0, 1):
            bus.put("sim", keys.car_state(FLEET, c), car_state(c, 3))
        ack = msg.TickAck(tick=3, ref_ids=(-1, -1), mission="none").encode()
        bus.put("coordinator", keys.clock_ack(FLEET), ack)
        wait_until(lambda: bus.published(keys.car_cmd(FLEET, 0), "car/0"), 20, "tick 3's command")
        (cmd,) = bus.decoded(msg.CarCommand, keys.car_cmd(FLEET, 0), "car/0")
        assert (cmd.tick, cmd.speed, cmd.steer) == (3, 0.0, 0.0)
        wait_until(
            lambda: any(
                s.tick == 3 and s.commands == 1 and s.decode_errors == 2
                for s in bus.decoded(msg.CarStatus, keys.car_status(FLEET, 0), "car/0")
            ),
            5,
            "a status after tick 3",
        )
        status = bus.decoded(msg.CarStatus, keys.car_status(FLEET, 0), "car/0")[-1]
        assert status.state == "idle"
        # an ack from a stranger is not a tick
        bus.put(None, keys.clock_ack(FLEET), msg.TickAck(tick=4, ref_ids=(-1, -1)).encode())
        for c in (0, 1):
            bus.put("sim", keys.car_state(FLEET, c), car_state(c, 4))
        wait_until(lambda: service.link.strangers.total >= 1, 5, "the stranger counted")
        bus.session.settle()
        assert len(bus.published(keys.car_cmd(FLEET, 0), "car/0")) == 1


def test_car_lapses_a_silent_lease_and_tells_the_fleet(fake_bus: Bus) -> None:
    """Heartbeats of lease 7, then none: after the lease timeout the car publishes an e-stop
    about lease 7 (its references are dropped; docs/safety.md)."""
    bus = fake_bus
    service = car(bus)
    epoch = service.link.epoch
    assert epoch is not None
    seq = [0]
    beating = [True]

    def coordinator_round() -> None:
        if beating[0]:
            seq[0] += 1
            beat = heartbeat("m7", 7, seq[0], epochs=(("car/0", epoch),))
            bus.put("coordinator", keys.mission_heartbeat(FLEET), beat)

    with Player(coordinator_round), running(service, bus):
        wait_until(lambda: service.agent.gate.lease.live, 10, "the lease to be live")
        assert not service.agent.gate.foreign
        assert not bus.published(keys.estop(FLEET), "car/0")
        beating[0] = False
        wait_until(lambda: bus.published(keys.estop(FLEET), "car/0"), 10, "the car's e-stop")
        (stop,) = bus.decoded(msg.EmergencyStop, keys.estop(FLEET), "car/0")
        assert stop.engaged and stop.lease == 7 and stop.source == "car/0"
        assert not service.agent.gate.lease.live


# ------------------------------------------------------------------------------------------
# the simulator


def sim(bus: Bus) -> SimService:
    options = SimOptions(
        fleet=FLEET,
        scenario=SCENARIO,
        params=SimParams(),
        realtime=False,
        command_timeout=1.0,
        watchdog=0.5,
        seed=0,
        secret=SECRET,
        safety=SAFETY,
    )
    return SimService(bus.session, options, LOG)


def test_sim_resets_for_members_only_and_refuses_malformed_requests(bus: Bus) -> None:
    """A reset from the operator: the new epoch's tick 0 (reply and clock); a malformed one
    and a stranger's are refused with a reason, counted, and change nothing."""
    service = sim(bus)
    key = keys.sim_reset(FLEET)
    with running(service, bus):
        (reply,) = bus.query("operator", key, msg.ResetRequest(seed=3).encode(), 20.0)
        tick = msg.ClockTick.decode(reply)
        assert (tick.tick, tick.epoch, tick.mode) == (0, 1, "lockstep")
        wait_until(
            lambda: any(c.epoch == 1 for c in bus.decoded(msg.ClockTick, keys.clock(FLEET), "sim")),
            10,
            "the new epoch's clock",
        )
        (reply,) = bus.query("operator", key, b"\xc1", 20.0)
        ack = msg.Ack.decode(reply)
        assert not ack.ok and "malformed reset" in ack.reason
        (reply,) = bus.query(None, key, msg.ResetRequest(seed=4).encode(), 20.0)
        ack = msg.Ack.decode(reply)
        assert not ack.ok and "refused" in ack.reason
        assert service.epoch == 1 and service.drops.total >= 1
        assert service.link.strangers.total >= 1


def test_sim_steps_on_acked_commands_while_the_lease_is_live_and_stops_on_an_estop(
    fake_bus: Bus,
) -> None:
    """Lockstep: with the coordinator's release and live heartbeats, each acked tick steps the
    world with the cars' commands (they drive); an e-stop zeroes every command and the world
    settles by itself until the cars are at rest."""
    bus = fake_bus
    for token in (
        keys.alive_coordinator(FLEET),
        keys.alive_car(FLEET, 0),
        keys.alive_car(FLEET, 1),
    ):
        bus.token(token)
    service = sim(bus)
    assert service.link.epoch is not None
    epochs = (("sim", service.link.epoch),)
    seq = [0]

    def coordinator_round() -> None:
        seq[0] += 1
        beat = heartbeat("m1", 5, seq[0], epochs=epochs)
        bus.put("coordinator", keys.mission_heartbeat(FLEET), beat)

    def clocks() -> list[msg.ClockTick]:
        return bus.decoded(msg.ClockTick, keys.clock(FLEET), "sim")

    def states(car: int) -> list[msg.CarState]:
        return bus.decoded(msg.CarState, keys.car_state(FLEET, car), "sim")

    release = msg.EmergencyStop(
        source="coordinator", reason="m1", t=0.0, engaged=False, lease=5, epochs=epochs
    )
    with Player(coordinator_round), running(service, bus):
        bus.put("coordinator", keys.estop_release(FLEET), release.encode())
        wait_until(lambda: service.drive.may_drive, 10, "the sim to drive")
        for k in range(8):
            bus.put("coordinator", keys.clock_ack(FLEET), msg.TickAck(k, (0, 0), "m1").encode())
            for c in (0, 1):
                cmd = msg.CarCommand(car=c, tick=k, speed=0.5, steer=0.0).encode()
                bus.put(f"car/{c}", keys.car_cmd(FLEET, c), cmd)

            def ticked(k: int = k) -> bool:
                return clocks()[-1].tick == k + 1

            wait_until(ticked, 20, f"tick {k + 1}")
        assert states(0)[-1].speed > 0.05 and states(1)[-1].speed > 0.05
        moved = np.hypot(*(np.subtract(states(0)[-1].pose[:2], states(0)[0].pose[:2])))
        assert moved > 0.005
        before = clocks()[-1].tick
        bus.put("car/1", keys.estop(FLEET), msg.EmergencyStop("car/1", "test", 0.0).encode())
        # no ack, no command: the world steps by itself until the cars are at rest
        wait_until(
            lambda: (
                clocks()[-1].tick > before + 2
                and abs(states(0)[-1].speed) < STOPPED_SPEED
                and abs(states(1)[-1].speed) < STOPPED_SPEED
            ),
            30,
            lambda: f"the cars at rest after the e-stop: {clocks()[-1]}, {states(0)[-1]}",
        )
        assert not service.drive.may_drive


# ------------------------------------------------------------------------------------------
# the durable mission record


def test_a_restarted_coordinator_reports_the_mission_its_predecessor_left(
    fake_bus: Bus, tmp_path: Path
) -> None:
    """A coordinator that dies mid-mission (closed without failing it, as a SIGKILL leaves
    it) left the mission's transitions in its record; the next one on the same record fails
    it "aborted: coordinator restarted at ...", answers a status query with that, and
    ``carpush mission status`` reads it offline."""
    from carpush_common.mission.record import FINAL_STATES
    from services.mission_store import MissionStore
    from tests.support import carpush

    bus = fake_bus
    db = tmp_path / "state" / "missions.sqlite"
    fleet_round, _ = standing_fleet(bus)
    first = CoordinatorService(bus.session, coordinator_options(store=MissionStore(db)), LOG)
    with Player(fleet_round), running(first, bus):
        leads(first, bus)
        (reply,) = bus.query("operator", keys.mission(FLEET), msg.MissionRequest("m7").encode(), 30)
        assert msg.MissionStatus.decode(reply).state == "accepted"
        with MissionStore(db, readonly=True) as store:
            wait_until(lambda: store.last() is not None, 10, "the acceptance recorded")
        first.mission = None  # died without a word (running's close does not fail it)
    with MissionStore(db, readonly=True) as store:
        states = [t.state for t in store.history()]
    assert states[0] == "accepted" and states[-1] not in FINAL_STATES, states

    second = CoordinatorService(bus.session, coordinator_options(store=MissionStore(db)), LOG)
    with running(second, bus):
        leads(second, bus)
        (reply,) = bus.query("operator", keys.mission_status(FLEET), b"", 10)
    status = msg.MissionStatus.decode(reply)
    assert (status.mission, status.state) == ("m7", "failed")
    assert status.reason.startswith("aborted: coordinator restarted at "), status.reason

    shown = carpush("mission", "status", "--mission-db", str(db), "--json")
    assert shown.returncode == 0, shown.stderr
    out = json.loads(shown.stdout)
    assert (out["mission"], out["state"]) == ("m7", "failed")
    assert out["reason"] == status.reason
    assert [t["state"] for t in out["transitions"]] == [*states, "failed"]
    assert (db.stat().st_mode & 0o777, db.parent.stat().st_mode & 0o777) == (0o600, 0o700)
