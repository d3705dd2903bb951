"""Mutual TLS and access control with real zenoh sessions on 127.0.0.1 (multicast off).

Certificates from ``deploy/make-certs.sh``, configurations from ``carpush_common.fleet.security``: a
router with the fleet's access control and one client session per role. Every denial is shown
against an allowed flow: after the denied messages, the same session makes a round trip through
the router (the router handles one link's messages in order, so it has then forwarded whatever
it let through), and then an allowed publication reaches the observer, which may read
everything; a denied message that had been let through would have arrived before it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from carpush_common.fleet import keys, security
from services import transport
from tests.support import wait_until

ROOT = Path(__file__).resolve().parents[2]
MAKE_CERTS = ROOT / "deploy" / "make-certs.sh"
FLEET = "sectest"
N_CARS = 2

pytestmark = pytest.mark.skipif(
    shutil.which("openssl") is None, reason="needs openssl (deploy/bootstrap.sh installs it)"
)


def make_certs(out: Path, *extra: str) -> None:
    subprocess.run(
        ["bash", str(MAKE_CERTS), "-o", str(out), "--cars", str(N_CARS), *extra],
        check=True,
        capture_output=True,
        timeout=60,
    )


def open_json(cfg: dict) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


@dataclass
class Inbox:
    """Samples one session received: (key, payload) in arrival order."""

    got: list[tuple[str, bytes]] = field(default_factory=list)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.got.append((str(sample.key_expr), transport.payload_bytes(sample)))
            self.cond.notify_all()

    def wait_for(self, item: tuple[str, bytes], timeout: float = 5.0) -> list[tuple[str, bytes]]:
        """Everything received up to and including ``item`` (AssertionError after ``timeout``)."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while item not in self.got:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"{item} never arrived; got {self.got}")
                self.cond.wait(left)
            return self.got[: self.got.index(item) + 1]


class Fleet:
    """A router with the fleet's access control and one client session per role."""

    def __init__(self, certs: Path, port: int) -> None:
        self.certs = certs
        self.endpoint = f"tls/localhost:{port}"
        self.router = open_json(
            security.router_config(FLEET, N_CARS, str(certs), [f"tls/127.0.0.1:{port}"])
        )
        self.sessions: dict[str, zenoh.Session] = {}
        for role in security.roles(N_CARS):
            if role != security.ROUTER:
                self.sessions[role] = self.client(role)
        self.seen = Inbox()  # the recorder's view: every key of the fleet
        self._subs = [
            self.sessions[security.RECORDER].declare_subscriber(keys.fleet_all(FLEET), self.seen)
        ]
        # every publisher learns of the recorder's subscription before a test publishes
        self.barrier(security.COORDINATOR)

    def client(self, role: str, cert_dir: Path | None = None) -> zenoh.Session:
        cfg = security.client_config(role, str(cert_dir or self.certs), [self.endpoint])
        return open_json(cfg)

    def subscribe(self, role: str, key: str) -> Inbox:
        inbox = Inbox()
        self._subs.append(self.sessions[role].declare_subscriber(key, inbox))
        return inbox

    def round_trip(self, session: zenoh.Session, timeout: float = 5.0) -> None:
        """A liveliness query through the router and back (every role may watch tokens; for a
        session that may not, the query is dropped and this waits ``timeout``)."""
        list(session.liveliness().get(keys.alive_all(FLEET), timeout=timeout))

    def barrier(self, role: str, inbox: Inbox | None = None) -> list[tuple[str, bytes]]:
        """Publish a marker from ``role`` on a key it may publish (retrying until the subscriber
        is known) and return everything ``inbox`` (default: the recorder) got up to it."""
        inbox = inbox or self.seen
        key = keys.estop(FLEET)
        marker = f"marker-{role}-{time.monotonic_ns()}".encode()
        deadline = time.monotonic() + 10
        while True:
            self.sessions[role].put(key, marker)
            try:
                return inbox.wait_for((key, marker), timeout=0.3)
            except AssertionError:
                if time.monotonic() > deadline:
                    raise

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        for session in self.sessions.values():
            session.close()
        self.router.close()


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    make_certs(out)
    return out


@pytest.fixture(scope="module")
def fleet(certs: Path) -> Iterator[Fleet]:
    f = Fleet(certs, transport.free_tcp_port())
    try:
        yield f
    finally:
        f.close()


def test_make_certs_issues_exactly_the_roles_with_private_keys(certs: Path) -> None:
    for role in security.roles(N_CARS):
        cn = subprocess.run(
            ["openssl", "x509", "-in", str(certs / f"{role}.crt"), "-noout", "-subject"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert cn.strip().replace(" ", "").endswith(f"CN={role}"), cn
        assert (certs / f"{role}.key").stat().st_mode & 0o777 == 0o600
    assert (certs / "ca.key").stat().st_mode & 0o777 == 0o600
    names = {p.stem for p in certs.glob("*.crt")}
    assert names == {*security.roles(N_CARS), "ca"}
    san = subprocess.run(
        ["openssl", "x509", "-in", str(certs / "router.crt"), "-noout", "-ext", "subjectAltName"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "DNS:localhost" in san and "IP Address:127.0.0.1" in san


def test_anonymous_and_foreign_clients_are_refused(fleet: Fleet, tmp_path: Path) -> None:
    port = fleet.endpoint.rsplit(":", 1)[1]
    # plain TCP to the TLS port, and no TLS at all
    with pytest.raises(zenoh.ZError):
        zenoh.open(transport.build_config("client", [f"tcp/127.0.0.1:{port}"]))
    # TLS that trusts the fleet's CA but shows no client certificate
    anonymous = security.client_config(security.OPERATOR, str(fleet.certs), [fleet.endpoint])
    tls = anonymous["transport"]["link"]["tls"]
    del tls["connect_certificate"], tls["connect_private_key"]
    tls["enable_mtls"] = False
    with pytest.raises(zenoh.ZError):
        open_json(anonymous)
    # a certificate with a role's name, but from another CA
    make_certs(tmp_path / "rogue")
    rogue = security.client_config(security.COORDINATOR, str(tmp_path / "rogue"), [fleet.endpoint])
    rogue["transport"]["link"]["tls"]["root_ca_certificate"] = str(fleet.certs / "ca.crt")
    with pytest.raises(zenoh.ZError):
        open_json(rogue)
    # and the fleet still works
    fleet.barrier(security.OPERATOR)


def test_a_router_reached_at_an_address_its_certificate_lacks_is_refused(tmp_path: Path) -> None:
    make_certs(tmp_path, "--router-host", "base.lab")  # not localhost, not 127.0.0.1
    port = transport.free_tcp_port()
    cfg = security.router_config(FLEET, N_CARS, str(tmp_path), [f"tls/127.0.0.1:{port}"])
    with open_json(cfg):
        client = security.client_config(security.OPERATOR, str(tmp_path), [f"tls/127.0.0.1:{port}"])
        with pytest.raises(zenoh.ZError):
            open_json(client)


def test_a_car_may_publish_only_its_own_command_status_and_state(fleet: Fleet) -> None:
    adapter0 = fleet.subscribe(security.adapter_role(0), keys.car_cmd(FLEET, 0))
    car1 = fleet.sessions[security.controller_role(1)]
    adapter1 = fleet.sessions[security.adapter_role(1)]
    denied = [
        (car1, keys.car_cmd(FLEET, 0)),
        (car1, keys.car_status(FLEET, 0)),
        (car1, keys.car_state(FLEET, 0)),
        (car1, keys.car_state(FLEET, 1)),  # a controller is not its adapter
        (adapter1, keys.car_state(FLEET, 0)),
        (adapter1, keys.car_cmd(FLEET, 1)),  # an adapter is not its controller
        (adapter1, keys.car_cmd(FLEET, 0)),
    ]
    for session, key in denied:
        session.put(key, b"spoofed")
    allowed = [
        (car1, keys.car_cmd(FLEET, 1)),
        (car1, keys.car_status(FLEET, 1)),
        (adapter1, keys.car_state(FLEET, 1)),
    ]
    for session, key in allowed:
        session.put(key, b"own")
    got = fleet.barrier(security.controller_role(1)) + fleet.barrier(security.adapter_role(1))
    assert (keys.car_cmd(FLEET, 1), b"own") in got
    assert (keys.car_state(FLEET, 1), b"own") in got
    assert not [g for g in got if g[1] == b"spoofed"], got
    # car 0's own controller still reaches car 0's adapter
    fleet.sessions[security.controller_role(0)].put(keys.car_cmd(FLEET, 0), b"drive")
    assert adapter0.wait_for((keys.car_cmd(FLEET, 0), b"drive"))[-1][1] == b"drive"
    assert b"spoofed" not in [p for _, p in adapter0.got]


def test_only_the_coordinator_releases_the_estop_and_sends_references_and_heartbeats(
    fleet: Fleet,
) -> None:
    coordinator_only = [
        keys.estop_release(FLEET),
        keys.mission_heartbeat(FLEET),
        keys.car_reference(FLEET, 0),
        keys.clock_ack(FLEET),
        keys.mission_status(FLEET),
    ]
    others = [r for r in fleet.sessions if r not in (security.COORDINATOR, security.RECORDER)]
    for role in others:
        for key in coordinator_only:
            fleet.sessions[role].put(key, f"forged by {role}".encode())
    got: list[tuple[str, bytes]] = []
    for role in others:
        got += fleet.barrier(role)
    assert not [g for g in got if g[1].startswith(b"forged")], got
    coord = fleet.sessions[security.COORDINATOR]
    for key in coordinator_only:
        coord.put(key, b"from the coordinator")
    got = fleet.barrier(security.COORDINATOR)
    for key in coordinator_only:
        assert (key, b"from the coordinator") in got
    # an engaged e-stop is open to every member (the barrier itself publishes on keys.estop)


def test_the_recorder_may_only_subscribe(fleet: Fleet) -> None:
    operator_view = fleet.subscribe(security.OPERATOR, keys.fleet_all(FLEET))
    rec = fleet.sessions[security.RECORDER]
    for key in (keys.estop(FLEET), keys.car_cmd(FLEET, 0), keys.car_reference(FLEET, 0)):
        rec.put(key, b"from the recorder")
    fleet.round_trip(rec)
    got = fleet.barrier(security.COORDINATOR, operator_view)
    assert got and not [g for g in got if g[1] == b"from the recorder"], got
    assert rec.info.routers_zid()  # it is connected, only not allowed to speak


def test_queries_go_only_where_they_are_allowed(fleet: Fleet) -> None:
    coord = fleet.sessions[security.COORDINATOR]
    world = fleet.sessions[security.WORLD]
    q_mission = coord.declare_queryable(
        keys.mission(FLEET), lambda q: q.reply(keys.mission(FLEET), b"mission status")
    )
    q_reset = world.declare_queryable(
        keys.sim_reset(FLEET), lambda q: q.reply(keys.sim_reset(FLEET), b"reset done")
    )
    try:

        def answers(role: str, key: str, timeout: float = 2.0) -> list[bytes]:
            replies = fleet.sessions[role].get(key, timeout=timeout)
            return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

        wait_until(
            lambda: answers(security.OPERATOR, keys.mission(FLEET), 0.5) != [], 10, "queryable"
        )
        assert answers(security.OPERATOR, keys.mission(FLEET)) == [b"mission status"]
        assert answers(security.COORDINATOR, keys.sim_reset(FLEET)) == [b"reset done"]
        # a car may neither start a mission nor reset the world; the operator may not reset
        assert answers(security.controller_role(1), keys.mission(FLEET)) == []
        assert answers(security.adapter_role(0), keys.sim_reset(FLEET)) == []
        assert answers(security.OPERATOR, keys.sim_reset(FLEET)) == []
        assert answers(security.RECORDER, keys.mission(FLEET)) == []
    finally:
        q_mission.undeclare()
        q_reset.undeclare()
    # nobody but the coordinator may answer mission requests
    fake = fleet.sessions[security.controller_role(0)].declare_queryable(
        keys.mission(FLEET), lambda q: q.reply(keys.mission(FLEET), b"fake")
    )
    try:
        replies = fleet.sessions[security.OPERATOR].get(keys.mission(FLEET), timeout=1.0)
        assert [r.ok.payload.to_bytes() for r in replies if r.ok is not None] == []
    finally:
        fake.undeclare()


def test_a_member_cannot_declare_another_members_liveliness_token(fleet: Fleet) -> None:
    seen: list[tuple[str, str]] = []
    cond = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        with cond:
            seen.append((str(sample.key_expr), str(sample.kind)))
            cond.notify_all()

    watcher = (
        fleet.sessions[security.COORDINATOR]
        .liveliness()
        .declare_subscriber(keys.alive_all(FLEET), on_token, history=True)
    )
    car1 = fleet.sessions[security.controller_role(1)].liveliness()
    forged = [
        car1.declare_token(keys.alive_coordinator(FLEET)),
        car1.declare_token(keys.alive_sim(FLEET)),
        car1.declare_token(keys.alive_car(FLEET, 5)),
    ]
    own = car1.declare_token(keys.alive_car(FLEET, 1))
    try:
        with cond:
            assert cond.wait_for(lambda: any(k == keys.alive_car(FLEET, 1) for k, _ in seen), 5)
            assert [k for k, _ in seen] == [keys.alive_car(FLEET, 1)], seen
        assert all(
            str(r.ok.key_expr) != keys.alive_sim(FLEET)
            for r in fleet.sessions[security.COORDINATOR]
            .liveliness()
            .get(keys.alive_all(FLEET), timeout=2)
            if r.ok is not None
        )
    finally:
        for t in (*forged, own):
            t.undeclare()
        watcher.undeclare()


def test_a_certificate_of_the_ca_for_an_unknown_role_gets_nothing(
    fleet: Fleet, tmp_path: Path
) -> None:
    # copy the CA and let make-certs issue car7's certificates with it (a car this fleet lacks)
    shutil.copy(fleet.certs / "ca.crt", tmp_path / "ca.crt")
    shutil.copy(fleet.certs / "ca.key", tmp_path / "ca.key")
    subprocess.run(
        ["bash", str(MAKE_CERTS), "-o", str(tmp_path), "--cars", "8"],
        check=True,
        capture_output=True,
        timeout=120,
    )
    stranger = fleet.client(security.controller_role(7), tmp_path)
    try:
        inbox = Inbox()
        sub = stranger.declare_subscriber(keys.fleet_all(FLEET), inbox)
        stranger.put(keys.estop(FLEET), b"from car 7")
        stranger.put(keys.car_cmd(FLEET, 0), b"from car 7")
        fleet.round_trip(stranger, timeout=1.0)  # denied too: it waits out the timeout
        got = fleet.barrier(security.COORDINATOR)
        assert not [g for g in got if g[1] == b"from car 7"]
        # nothing from the fleet reached it (its own puts come back to it locally, not via the router)
        assert [g for g in inbox.got if g[1] != b"from car 7"] == []
        sub.undeclare()
    finally:
        stranger.close()


OLD_PYTHONS = sorted((ROOT).glob(".venv-onboard3.*/bin/python"))


@pytest.mark.skipif(not OLD_PYTHONS, reason="no onboard venv (deploy/onboard-pythons.sh)")
@pytest.mark.parametrize("python", OLD_PYTHONS, ids=lambda p: p.parts[-3])
def test_a_cars_old_python_and_zenoh_use_the_generated_configuration(
    fleet: Fleet, tmp_path: Path, python: Path
) -> None:
    # the adapter runs on the car's ROS Python with an older zenoh (1.5.1 on 3.8)
    cfg = tmp_path / "car0-adapter.json5"
    client = security.client_config(security.adapter_role(0), str(fleet.certs), [fleet.endpoint])
    cfg.write_text(json.dumps(client))
    script = (
        "import sys, zenoh\n"
        "s = zenoh.open(zenoh.Config.from_file(sys.argv[1]))\n"
        "assert s.info.routers_zid()\n"
        "for k in sys.argv[2:]:\n"
        "    s.put(k, b'from the old python')\n"
        "list(s.liveliness().get(sys.argv[-1].replace('carpush/', 'carpush-alive/', 1), timeout=5))\n"
        "s.close()\n"
    )
    out = subprocess.run(
        [str(python), "-c", script, str(cfg), keys.car_cmd(FLEET, 1), keys.car_state(FLEET, 0)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    got = fleet.seen.wait_for((keys.car_state(FLEET, 0), b"from the old python"))
    assert (keys.car_cmd(FLEET, 1), b"from the old python") not in got
