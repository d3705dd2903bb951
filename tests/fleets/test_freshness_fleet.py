"""Freshness with real processes on the real-car path (docs/safety.md, "Freshness"): a router
(this test's session, which holds no fleet secret and records every sample with its seal, as an
attacker with the router's endpoint would), ``carpush mushr --world``, two loopback cars
(``carpush mushr --id i --backend loopback``), two ``carpush car`` controllers and
``carpush coordinator --world real``, all sharing one fleet secret file, as a lab's fleet does.

- Replays of a recorded mission move nothing and release nothing: into the running members with
  the coordinator alive and latched; into restarted members with no coordinator; into them again
  with a fresh coordinator latched by a stop. The fresh coordinator's wall clock is an hour
  behind and a restarted adapter's an hour ahead (libfaketime, wall clock only): its next
  mission still drives (its lease is above what the members saw), and it reports the offsets.
- Two coordinators started together: one leads, the other stands by and says so; only one
  answers a mission and only one heartbeats; when the leader is killed the other takes over.
- A second controller for car 0 is refused and names the first, also mid-mission (on
  ``carpush run``'s simulated fleet): car 0's commands keep coming from the first alone, and
  its death is still seen.
"""

from __future__ import annotations

import math
import os
import re
import secrets
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from benchmarks import safety_harness as h
from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Members
from services import transport
from services.fleet_link import FleetLink
from services.launcher import service_command
from tests.support import (
    ServiceGroup,
    real_fleet_commands,
    start_service,
    stop_process,
    wait_log,
    wait_until,
)

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "scenarios" / "case1.toml"
N = load_scenario(SCENARIO).robots.count
LOG = transport.setup_logging("test_freshness_fleet")
# wider margins than a fleet's defaults: what these tests check is not how fast a stall stops
# the cars, and a machine loaded far beyond its cores must not fail a mission for it
SAFETY = {
    "CARPUSH_SAFETY": "lease_timeout=1.0,lost_after=1.0,lease_timeout_lockstep=1.5,"
    "lost_after_lockstep=1.5"
}
FAKETIME = Path("/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1")


def faketime_env(offset: str) -> dict[str, str]:
    """A process whose wall clock is ``offset`` ("-1h") off; its monotonic clock is untouched,
    as after an NTP step."""
    return {
        "LD_PRELOAD": str(FAKETIME),
        "FAKETIME": offset,
        "FAKETIME_DONT_FAKE_MONOTONIC": "1",
    }


def seal_nonce(attachment: bytes | None) -> bytes:
    """The sender's incarnation in a seal (membership: magic, role length, role, nonce...)."""
    if not attachment or len(attachment) < 6:
        return b""
    r = attachment[4]
    return attachment[5 + r : 13 + r]


@dataclass
class Wire:
    """What the router sees: every sample with its seal while ``recording``; the states, the
    heartbeats' (lease, sender incarnation), the mission statuses."""

    recording: bool = False
    captured: list[tuple[float, str, bytes, bytes | None]] = field(default_factory=list)
    states: list[tuple[float, msg.CarState]] = field(default_factory=list)
    beats: list[tuple[float, int, bytes]] = field(default_factory=list)
    missions: list[msg.MissionStatus] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        data = transport.payload_bytes(sample)
        att = None if sample.attachment is None else bytes(sample.attachment.to_bytes())
        now = time.monotonic()
        with self.lock:
            if self.recording:
                self.captured.append((now, key, data, att))
            if key.endswith("/state") and "/car/" in key and "/truth/" not in key:
                self.states.append((now, msg.CarState.decode(data)))
            elif key.endswith("/mission/heartbeat"):
                self.beats.append((now, msg.MissionHeartbeat.decode(data).lease, seal_nonce(att)))
            elif key.endswith("/mission/status"):
                self.missions.append(msg.MissionStatus.decode(data))

    def since(self, t0: float) -> list[msg.CarState]:
        with self.lock:
            return [s for t, s in self.states if t >= t0]

    def moved(self, t0: float) -> tuple[float, float]:
        """(top |speed| m/s, farthest any car got from where it was at ``t0``, m) since t0."""
        states = self.since(t0)
        first: dict[int, msg.CarState] = {}
        top = far = 0.0
        for s in states:
            f = first.setdefault(s.car, s)
            top = max(top, abs(s.speed))
            far = max(far, ((s.pose[0] - f.pose[0]) ** 2 + (s.pose[1] - f.pose[1]) ** 2) ** 0.5)
        return top, far


def replay(router: zenoh.Session, captured: list[tuple[float, str, bytes, bytes | None]]) -> float:
    """Put every captured sample again, seal and all, at its recorded pace (but the states:
    the test measures the genuine ones); the replay's start (monotonic s)."""
    start = time.monotonic()
    t0 = captured[0][0]
    for t, key, data, att in captured:
        if key.endswith("/state") or "/sim/truth/" in key:
            continue
        lag = (t - t0) - (time.monotonic() - start)
        if lag > 0:
            time.sleep(lag)  # the recording's own pacing
        router.put(key, data, attachment=att)
    return start


@dataclass
class RealFleet:
    router: zenoh.Session
    wire: Wire
    group: ServiceGroup
    commands: dict[str, list[str]]
    watch: transport.LivelinessWatch
    fleet: str
    endpoint: str
    flags: list[str]
    log_dir: Path
    operator: FleetLink  # the fleet's operator (holds the secret): mission requests

    def ask(self, mission: str, timeout: float = 60.0) -> list[msg.MissionStatus]:
        """Every coordinator's answer to a request for ``mission``."""
        request = msg.MissionRequest(mission=mission).encode()
        # a coordinator that just took the lead declared its queryable a moment ago
        replies = self.operator.query_answered(keys.mission(self.fleet), request, timeout)
        return [msg.MissionStatus.decode(r.payload) for r in replies]

    def start_mission(self, mission: str) -> None:
        answers = self.ask(mission)
        assert answers and answers[0].state == "accepted", answers

    def wait_members(self, timeout: float = 240.0) -> None:
        need = [
            "sim",
            "coordinator",
            *transport.car_services(N),
            *transport.driver_services(N),
        ]
        missing = self.watch.wait_for(need, timeout)
        assert not missing, missing

    def log_of(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")


@pytest.fixture
def real_fleet(tmp_path: Path) -> Iterator[RealFleet]:
    fleet = f"fresh{os.getpid()}"
    key_file = tmp_path / "fleet.key"
    secret = secrets.token_bytes(32)
    key_file.write_text(secret.hex() + "\n")
    key_file.chmod(0o600)
    ep = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    commands = real_fleet_commands(
        SCENARIO, lambda role: ["--insecure"] if role == "coordinator" else []
    )
    flags = [
        "--fleet", fleet, "--mode", "client", "--connect", ep,
        "--fleet-secret-file", str(key_file),
    ]  # fmt: skip
    with zenoh.open(transport.build_config("router", listen=[ep])) as router:
        wire = Wire()
        sub = router.declare_subscriber(f"{keys.fleet_root(fleet)}/**", wire.on_sample)
        watch = transport.LivelinessWatch(router, fleet)
        group = ServiceGroup(tmp_path, env=SAFETY, extra=flags)
        operator = FleetLink(router, fleet, "operator", secret, Members(N, drivers=True), LOG)
        operator.start()
        try:
            yield RealFleet(
                router, wire, group, commands, watch, fleet, ep, flags, tmp_path, operator
            )
        finally:
            group.stop()
            operator.close()
            sub.undeclare()
            watch.close()


def test_replayed_traffic_moves_nothing_and_releases_nothing_a_stepped_clock_stops_nothing(
    real_fleet: RealFleet,
) -> None:
    f = real_fleet
    if not FAKETIME.exists():
        pytest.skip("libfaketime is not installed (apt-get install faketime)")
    for name, argv in f.commands.items():
        f.group.start(name, argv)
    f.wait_members()
    # a mission, recorded from its request until both cars drove
    with f.wire.lock:
        f.wire.recording = True
    t_mission = time.monotonic()
    f.start_mission("rec")

    def both_drove() -> bool:
        firsts: dict[int, msg.CarState] = {}
        for s in f.wire.since(t_mission):
            firsts.setdefault(s.car, s)
        lasts = {s.car: s for s in f.wire.since(t_mission)}
        return len(lasts) == N and all(
            abs(lasts[i].pose[0] - firsts[i].pose[0]) + abs(lasts[i].pose[1] - firsts[i].pose[1])
            > 0.15
            for i in range(N)
        )

    wait_until(both_drove, 120, "both cars to drive")
    with f.wire.lock:
        f.wire.recording = False
        captured = list(f.wire.captured)
        old_lease = max(lease for _, lease, _ in f.wire.beats)
    kinds = {k.rsplit("/", 2)[-2] + "/" + k.rsplit("/", 1)[-1] for _, k, _, _ in captured}
    assert {"mission/heartbeat", "estop/release", "0/reference", "0/cmd"} <= kinds, kinds
    top, far = f.wire.moved(t_mission)
    assert top > 0.1 and far > 0.15
    print(f"recorded mission: {len(captured)} samples, top speed {top:.2f} m/s, {far:.2f} m")
    # the stand-in object cannot move: the mission fails and the coordinator latches the fleet
    wait_until(lambda: any(m.finished for m in list(f.wire.missions)), 60, "the mission's end")
    wait_until(lambda: f.wire.moved(time.monotonic() - 0.5)[0] < 0.01, 10, "the cars at rest")

    def replay_moves_nothing(what: str, adapters: list[str]) -> None:
        marks = {a: len(f.log_of(a)) for a in adapters}
        start = replay(f.router, captured)
        time.sleep(0.5)  # what the last replayed sample could still set off
        top, far = f.wire.moved(start)
        print(f"replay into {what}: top speed {top:.3f} m/s, farthest {far:.3f} m")
        assert top == 0.0 and far < 0.005, (what, top, far)
        for a in adapters:
            new = f.log_of(a)[marks[a] :]
            assert "drive: command" not in new, (what, a, new)
            assert "emergency stop released" not in new, (what, a, new)
            assert ") started" not in new, (what, a, new)

    # 1. into the running members, the coordinator alive and latched
    replay_moves_nothing("running members, latched coordinator", ["mushr0", "mushr1"])
    # 2. no coordinator; every adapter and controller restarted (crashed, then started again;
    # adapter 0's wall clock an hour ahead)
    coordinator = f.group.procs["coordinator"]  # of the group: SIGINT to it alone
    coordinator.send_signal(signal.SIGINT)
    assert coordinator.wait(30) == 0
    wait_until(lambda: "coordinator" not in f.watch.alive(), 10, "the coordinator's token gone")
    for name in ("mushr0", "mushr1", "car0", "car1"):
        f.group.procs[name].kill()
        f.group.procs[name].wait(10)
    wait_until(
        lambda: not {"car/0", "car/1", "driver/0", "driver/1"} & f.watch.alive(),
        10,
        "the killed members' tokens gone",
    )
    restarted = {}
    for name in ("mushr0", "mushr1", "car0", "car1"):
        env = {**SAFETY, **(faketime_env("+1h") if name == "mushr0" else {})}
        restarted[name] = start_service(
            [*f.commands[name], *f.flags], f.log_dir / f"{name}-2.log", env=env
        )
    try:
        need = [*transport.car_services(N), *transport.driver_services(N)]
        assert not f.watch.wait_for(need, 120), f.watch.alive()
        t_up = time.monotonic()
        wait_until(lambda: {s.car for s in f.wire.since(t_up)} == set(range(N)), 20, "states")
        replay_moves_nothing("restarted members, no coordinator", ["mushr0-2", "mushr1-2"])
        for a in ("mushr0-2", "mushr1-2"):
            assert "names another incarnation" in f.log_of(a), a  # the replay arrived
        # 3. a fresh coordinator, its wall clock an hour behind, latched by a stop
        coord = start_service(
            [*f.commands["coordinator"], *f.flags],
            f.log_dir / "coordinator-2.log",
            env={**SAFETY, **faketime_env("-1h")},
        )
        try:
            wait_log(f.log_dir / "coordinator-2.log", "leads fleet", coord, 60)
            f.router.put(
                keys.estop(f.fleet),
                msg.EmergencyStop(source="operator", reason="hold", t=0.0).encode(),
            )
            for a in ("mushr0-2", "mushr1-2"):
                wait_log(f.log_dir / f"{a}.log", "emergency stop from", restarted[a[:-2]], 10)
            replay_moves_nothing("restarted members, fresh latched coordinator", ["mushr0-2"])
            # a real mission from it: released, its lease above the old one, the cars drive
            t_new = time.monotonic()
            f.start_mission("after")
            wait_until(lambda: f.wire.moved(t_new)[1] > 0.1, 120, "the cars to drive again")
            with f.wire.lock:
                new_leases = {lease for t, lease, _ in f.wire.beats if t >= t_new}
            assert new_leases and min(new_leases) > old_lease, (old_lease, new_leases)
            log = f.log_of("coordinator-2")
            assert "wall clocks differ by more than" in log, log
            assert re.search(r"driver/0 \+7[12]\d\d\.\d+ s", log), log  # +1 h against -1 h
            print(f"old lease {old_lease}, new lease {min(new_leases)} (wall clock 1 h behind)")
        finally:
            stop_process(coord)
    finally:
        for p in restarted.values():
            stop_process(p)


def test_two_coordinators_never_both_drive_and_the_standby_takes_over(
    real_fleet: RealFleet,
) -> None:
    f = real_fleet
    for name, argv in f.commands.items():
        f.group.start(name, argv)
    f.group.start("coordinator-b", f.commands["coordinator"])
    f.wait_members()
    a_log, b_log = f.log_dir / "coordinator.log", f.log_dir / "coordinator-b.log"

    def leaders() -> list[str]:
        return [n for n in ("coordinator", "coordinator-b") if "leads fleet" in f.log_of(n)]

    wait_until(lambda: leaders(), 30, "a coordinator to lead")
    (leader,) = leaders()
    standby = "coordinator-b" if leader == "coordinator" else "coordinator"
    assert "stands by" in f.log_of(standby)
    # a mission: one answer, heartbeats of one incarnation only
    answers = f.ask("one")
    assert len(answers) == 1 and answers[0].state == "accepted", answers
    t0 = time.monotonic()
    wait_until(lambda: f.wire.moved(t0)[0] > 0.1, 120, "the cars to drive")
    with f.wire.lock:
        senders = {nonce for t, _, nonce in f.wire.beats if t >= t0}
    assert len(senders) == 1, senders
    assert "accepted" not in f.log_of(standby)
    # the leader dies: the cars stop (its token), the standby takes over and leads the next one
    f.group.procs[leader].kill()
    t_kill = time.monotonic()
    wait_until(lambda: f.wire.moved(time.monotonic() - 0.3)[0] < 0.01, 10, "the cars at rest")
    wait_log(
        a_log if standby == "coordinator" else b_log, "leads fleet", f.group.procs[standby], 30
    )
    print(f"standby leads {time.monotonic() - t_kill:.2f} s after the leader's death")
    t1 = time.monotonic()
    answers = f.ask("two")  # the cars stopped mid-push: whether it can plan from there is not
    assert len(answers) == 1 and answers[0].state == "accepted", answers  # what this checks

    def new_beats() -> list[tuple[int, bytes]]:
        with f.wire.lock:
            return [(lease, nonce) for t, lease, nonce in f.wire.beats if t >= t1]

    wait_until(new_beats, 30, "the new leader's heartbeats")
    with f.wire.lock:
        old = max(lease for t, lease, _ in f.wire.beats if t < t1)
    late = {nonce for _, nonce in new_beats()}
    assert len(late) == 1 and not late & senders, (late, senders)
    assert min(lease for lease, _ in new_beats()) > old


def test_a_second_controller_for_a_car_is_refused_and_named(real_fleet: RealFleet) -> None:
    f = real_fleet
    for name, argv in f.commands.items():
        f.group.start(name, argv)
    f.wait_members()
    twin_log = f.log_dir / "car0-twin.log"
    twin = start_service([*f.commands["car0"], *f.flags], twin_log, env=SAFETY)
    assert twin.wait(60) != 0
    text = twin_log.read_text()
    assert "car/0 already runs on this fleet" in text, text
    # the first one is still the fleet's car 0: a mission drives
    t0 = time.monotonic()
    f.start_mission("after-twin")
    wait_until(lambda: f.wire.moved(t0)[0] > 0.1, 120, "the cars to drive")


def start_member(
    f: h.SimFleet, service: str, log: Path, env: dict[str, str] | None = None
) -> subprocess.Popen[bytes]:
    """Another process for ``service`` ("car/0") of ``carpush run``'s fleet ``f``, as its
    launcher starts one (the fleet's secret on stdin), in a process group of its own."""
    cmd = service_command(service, f.name, f.hub, h.CASE1, f.fleet.options)
    with open(log, "wb") as out:
        p = subprocess.Popen(
            cmd,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
            start_new_session=True,
        )
    assert p.stdin is not None
    p.stdin.write(f.fleet.secret.hex().encode() + b"\n")
    p.stdin.close()
    return p


def test_a_second_controller_started_mid_mission_is_refused_and_the_first_ones_death_is_seen(
    tmp_path: Path,
) -> None:
    """``carpush run``'s fleet (real time) pushing; a second ``carpush car --id 0`` with the
    fleet's secret starts: it is refused naming car/0, car 0's commands keep coming from one
    incarnation and the push goes on; the first controller then killed is lost at once."""
    f = h.SimFleet(tmp_path, f"twinmid{os.getpid()}", samples=256)
    cmds: list[tuple[float, bytes]] = []
    lock = threading.Lock()

    def on_cmd(sample: zenoh.Sample) -> None:
        att = None if sample.attachment is None else bytes(sample.attachment.to_bytes())
        with lock:
            cmds.append((time.monotonic(), seal_nonce(att)))

    sub = f.session.declare_subscriber(keys.car_cmd(f.name, 0), on_cmd)
    try:
        t_mission = time.monotonic()
        f.push("twin-mid", after_s=0.2)
        twin_log = tmp_path / "car0-twin.log"
        code = start_member(f, "car/0", twin_log).wait(120)
        t_refused = time.monotonic()
        text = twin_log.read_text()
        assert code != 0 and "car/0 already runs on this fleet" in text, text
        st = f.obs.mission()
        assert st is not None and st.state == "pushing", st  # refused mid-mission
        # the push goes on from the first controller alone
        wait_until(lambda: f.obs.speed(0) > 0.1, 10, "car 0 still pushing")
        with lock:
            senders = {n for t, n in cmds if t >= t_mission}
        assert len(senders) == 1, senders
        print(
            f"twin refused {t_refused - t_mission:.1f} s into the mission, state {st.state}; "
            f"car/0 commands from {len(senders)} incarnation"
        )
        # the first one dies: it is lost (its token goes: the twin declared none)
        f.procs["car/0"].kill()
        t_kill = time.monotonic()
        wait_until(lambda: f.obs.final("twin-mid") is not None, 10, "the mission's end")
        final = f.obs.final("twin-mid")
        assert final is not None and final[1].reason.startswith("car_0_lost"), final
        print(f"car 0 lost: {final[1].reason[:60]} ({final[0] - t_kill:.2f} s after its kill)")
    finally:
        sub.undeclare()
        f.close()


def stepped_clock_env(rc: Path) -> dict[str, str]:
    """A process whose wall clock follows the offset written in ``rc`` ("+1h"), read again
    every second: a step while it runs (libfaketime; monotonic untouched). Reading it at every
    reading of the clock (``FAKETIME_NO_CACHE``) starves the process: zenoh stamps every sample."""
    rc.write_text("+0\n")
    return {
        "LD_PRELOAD": str(FAKETIME),
        "FAKETIME_TIMESTAMP_FILE": str(rc),
        "FAKETIME_CACHE_DURATION": "1",
        "FAKETIME_DONT_FAKE_MONOTONIC": "1",
    }


def test_a_wall_clock_stepped_mid_run_on_one_member_stops_nothing_and_starts_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``carpush run``'s fleet (real time); its coordinator and car controller 1 replaced by
    ones whose wall clocks step while they run. Mid-push the coordinator's clock steps +1 h,
    then -1 h (from +1 h), then car 1's +1 h and -1 h: the push goes on at speed, no e-stop, to
    the mission's end; after it, steps move nothing and start no lease; the next one drives."""
    if not FAKETIME.exists():
        pytest.skip("libfaketime is not installed (apt-get install faketime)")
    # every service of the fleet, wider margins still: what is checked is not how fast a stall
    # stops the cars, and processes under libfaketime stalled 1.5-1.7 s at load 7 on 2 cores,
    # also with their clocks never stepped (a control run)
    monkeypatch.setenv(
        "CARPUSH_SAFETY",
        "lease_timeout=3.0,lost_after=3.0,lease_timeout_lockstep=3.0,lost_after_lockstep=3.0",
    )
    f = h.SimFleet(tmp_path, f"clockstep{os.getpid()}", samples=256)
    live = transport.LivelinessWatch(f.session, f.name)
    rcs = {"coordinator": tmp_path / "coordinator.rc", "car/1": tmp_path / "car1.rc"}
    stepped: dict[str, subprocess.Popen[bytes]] = {}

    def token_gone(service: str) -> Callable[[], bool]:
        return lambda: service not in live.alive()

    try:
        for service, rc in rcs.items():
            old = f.procs[service]
            old.send_signal(signal.SIGINT)
            assert old.wait(30) == 0
            wait_until(token_gone(service), 10, f"{service}'s token gone")
            log = tmp_path / f"{service.replace('/', '')}-stepped.log"
            stepped[service] = start_member(f, service, log, stepped_clock_env(rc))
        assert not live.wait_for(["coordinator", "car/1"], 120), live.alive()

        def top_speed(t0: float, t1: float) -> dict[int, float]:
            with f.obs.lock:
                tracks = {i: tr.snapshot() for i, tr in f.obs.tracks.items()}
            return {
                i: max((abs(v) for t, v in zip(ts, vs, strict=True) if t0 <= t <= t1), default=0.0)
                for i, (ts, _, vs) in tracks.items()
            }

        def step(service: str, offset: str) -> tuple[dict[int, float], int]:
            """Step ``service``'s clock to ``offset`` (within 1 s: libfaketime's cache); the
            cars' top speeds in the last 0.5 s of the 2 s after, and the e-stops heard."""
            rcs[service].write_text(offset + "\n")
            t0 = time.monotonic()
            wait_until(lambda: time.monotonic() > t0 + 2.0, 3.0, "2 s after the step")
            return top_speed(t0 + 1.5, t0 + 2.0), len(f.obs.estops_since(t0))

        f.push("step-1", after_s=0.2)
        figures = []
        for service, offset in (
            ("coordinator", "+1h"),
            ("coordinator", "-1h"),
            ("car/1", "+1h"),
            ("car/1", "-1h"),
        ):
            speeds, stops = step(service, offset)
            st = f.obs.mission()
            figures.append(
                f"{service} {offset}: {st.state if st else None}, top speeds {speeds}, "
                f"{stops} e-stops"
            )
            assert st is not None and not st.finished and stops == 0, figures
            assert all(v > 0.1 for v in speeds.values()), figures
        wait_until(lambda: f.obs.final("step-1") is not None, 120, "the mission's end")
        final = f.obs.final("step-1")
        # ran to its end: done, or (open loop, 256 MPPI samples) short of the goal's tolerance
        assert final is not None and final[1].reason.split(":")[0] in ("", "off_goal"), final
        figures.append(f"mission: {final[1].state} {final[1].reason[:50]}")
        # after it: the cars at rest, and a step starts nothing
        wait_until(lambda: max(top_speed(time.monotonic() - 0.5, math.inf).values()) < 0.01, 10)
        for service, offset in (("coordinator", "+1h"), ("car/1", "+0")):
            speeds, _ = step(service, offset)
            figures.append(f"after the mission, {service} {offset}: top speeds {speeds}")
            assert max(speeds.values()) < 0.01, figures
        log = tmp_path / "coordinator-stepped.log"
        assert log.read_text().count("has lease") == 1  # no lease started by the steps
        print("\n".join(figures))
        # the next mission, from a coordinator an hour ahead and a car controller at +0
        t_next = time.monotonic()
        f.push("step-2", after_s=0.2)
        assert max(top_speed(t_next, math.inf).values()) > 0.1
        assert log.read_text().count("has lease") == 2, log.read_text()[-3000:]
    finally:
        for p in stepped.values():
            stop_process(p)
        live.close()
        f.close()
