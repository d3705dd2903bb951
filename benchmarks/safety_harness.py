"""Fault injection on real fleets: the machinery under benchmarks/bench_safety.py and the slow
tests in tests/fleets/test_safety_faults.py (docs/safety.md).

- :class:`SimFleet`: ``carpush run``'s own fleet (sim, one controller per car, coordinator), real
  processes connected to a hub session on 127.0.0.1 (or to a ``carpush router``).
- :class:`RealFleet`: the real-car path with loopback cars: ``carpush router``, ``carpush mushr
  --world``, per car ``carpush mushr --id N --backend loopback`` and ``carpush car --id N``, and
  ``carpush coordinator --world real``, every one a client of the router.
- :class:`Observer`: what a session sees of a fleet, stamped on arrival (``time.monotonic()``):
  every car's states, commands, statuses, mission statuses and e-stops; and from them the figures
  of a fault: when every car came to rest for good and how far each drove after the fault.

Every fleet gets a fresh secret (on each process's stdin) and the observer, the fleet's operator,
holds it; a stranger is any session without it.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Members
from carpush_common.mission.plan_legs import initial_car_poses
from carpush_common.planning.pipeline import make_plan
from services import transport
from services.fleet_link import FleetLink, Received
from services.launcher import Fleet, FleetOptions

ROOT = Path(__file__).resolve().parents[1]

CASE1 = ROOT / "scenarios" / "case1.toml"
AT_REST = 0.02  # m/s
LOG = transport.setup_logging("harness")


def wait_for(predicate: Callable[[], bool], timeout: float, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


def resume_all(procs: Iterable[subprocess.Popen[bytes]]) -> None:
    """SIGCONT to every live process (a fault may have left one stopped)."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGCONT)


@dataclass
class Track:
    """One car's states as they arrived: monotonic time, pose (m, m, rad), speed (m/s)."""

    t: list[float] = field(default_factory=list)
    pose: list[tuple[float, float, float]] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)

    def snapshot(self) -> tuple[list[float], list[tuple[float, float, float]], list[float]]:
        return list(self.t), list(self.pose), list(self.speed)


class Observer:
    """A session's view of ``fleet`` of ``n`` cars (see the module docstring)."""

    def __init__(self, session: zenoh.Session, fleet: str, n: int, secret: bytes | None) -> None:
        self.fleet = fleet
        self.n = n
        self.lock = threading.Lock()
        self.tracks = {i: Track() for i in range(n)}
        self.commands: dict[int, list[float]] = {i: [] for i in range(n)}
        self.missions: list[tuple[float, msg.MissionStatus]] = []
        self.estops: list[tuple[float, msg.EmergencyStop, str | None]] = []
        self.cars: dict[int, msg.CarStatus] = {}
        self.link = FleetLink(session, fleet, "operator", secret, Members(n, True), LOG)
        self.link.subscribe(keys.car_state_all(fleet), self._on_state, capacity=4096)
        self.link.subscribe(keys.car_cmd_all(fleet), self._on_cmd, capacity=4096)
        self.link.subscribe(keys.mission_status(fleet), self._on_mission, capacity=256)
        self.link.subscribe(
            keys.estop(fleet), self._on_estop, capacity=1024, open_to_strangers=True
        )
        self.link.subscribe(keys.car_status_all(fleet), self._on_car_status, capacity=1024)
        self.link.start()

    def _on_state(self, rx: Received) -> None:
        m = msg.CarState.decode(rx.payload)
        with self.lock:
            tr = self.tracks[m.car]
            tr.t.append(rx.at)
            tr.pose.append(m.pose)
            tr.speed.append(m.speed)

    def _on_cmd(self, rx: Received) -> None:
        m = msg.CarCommand.decode(rx.payload)
        with self.lock:
            self.commands[m.car].append(rx.at)

    def _on_mission(self, rx: Received) -> None:
        m = msg.MissionStatus.decode(rx.payload)
        with self.lock:
            self.missions.append((rx.at, m))

    def _on_estop(self, rx: Received) -> None:
        m = msg.EmergencyStop.decode(rx.payload)
        with self.lock:
            self.estops.append((rx.at, m, rx.role))

    def _on_car_status(self, rx: Received) -> None:
        m = msg.CarStatus.decode(rx.payload)
        with self.lock:
            self.cars[m.car] = m

    # ---------------------------------------------------------------------------------------

    def mission(self) -> msg.MissionStatus | None:
        with self.lock:
            return self.missions[-1][1] if self.missions else None

    def final(self, mission: str) -> tuple[float, msg.MissionStatus] | None:
        """When the mission's first finished status arrived, and that status."""
        with self.lock:
            for t, m in self.missions:
                if m.mission == mission and m.finished:
                    return t, m
        return None

    def speed(self, car: int) -> float:
        with self.lock:
            s = self.tracks[car].speed
            return s[-1] if s else 0.0

    def last_state_at(self, car: int) -> float:
        with self.lock:
            t = self.tracks[car].t
            return t[-1] if t else -math.inf

    def at_rest_since(self, car: int, after: float, hold: float = 0.5) -> float | None:
        """The first arrival time after ``after`` from which car ``car`` stayed under AT_REST
        (with at least ``hold`` s of states after it), None if not (yet)."""
        t, _, v = self.tracks[car].snapshot()
        idx = [k for k in range(len(t)) if t[k] >= after]
        for j, k in enumerate(idx):
            if all(abs(v[m]) < AT_REST for m in idx[j:]):
                return t[k] if t[idx[-1]] - t[k] >= hold else None
        return None

    def driven_after(self, car: int, after: float) -> float:
        """Path length (m) car ``car`` drove after ``after``: from its pose at ``after``
        (interpolated) through every later state. Across a gap in the states (the link was
        down) it counts the straight line, a lower bound of what it drove meanwhile."""
        t, p, _ = self.tracks[car].snapshot()
        if not t or t[-1] <= after:
            return 0.0
        k = next(i for i in range(len(t)) if t[i] > after)
        if k > 0:
            a = (after - t[k - 1]) / max(t[k] - t[k - 1], 1e-9)
            a = min(max(a, 0.0), 1.0)
            start = tuple(p[k - 1][j] + a * (p[k][j] - p[k - 1][j]) for j in range(2))
        else:
            start = p[0][:2]
        length, prev = 0.0, start
        for q in p[k:]:
            length += math.dist(prev, q[:2])
            prev = q[:2]
        return length

    def command_rate(self, car: int, t0: float, t1: float) -> tuple[float, float]:
        """Commands per second from car ``car`` arriving in [t0, t1], and the longest gap (s)."""
        with self.lock:
            ts = [t for t in self.commands[car] if t0 <= t <= t1]
        if len(ts) < 2:
            return 0.0, t1 - t0
        gaps = [b - a for a, b in itertools.pairwise(ts)]
        return (len(ts) - 1) / (ts[-1] - ts[0]), max(gaps)

    def estops_since(self, t0: float) -> list[tuple[float, msg.EmergencyStop, str | None]]:
        with self.lock:
            return [e for e in self.estops if e[0] >= t0]

    def close(self) -> None:
        self.link.close()


@dataclass
class FaultFigures:
    """What a fault did: per car the time from the fault until it was at rest for good (s) and
    the distance it drove after the fault (m); the mission's final reason; when the fleet's
    first e-stop after the fault arrived (s after it, None if none)."""

    fault: str
    path: str
    rest_s: list[float | None]
    driven_m: list[float]
    reason: str = ""
    estop_s: float | None = None
    extra: dict[str, float | str | bool | None] = field(default_factory=dict)

    @property
    def worst_rest_s(self) -> float | None:
        return None if any(r is None for r in self.rest_s) else max(self.rest_s)  # type: ignore[type-var]

    @property
    def worst_driven_m(self) -> float:
        return max(self.driven_m) if self.driven_m else 0.0


def figures(obs: Observer, fault: str, path: str, t_fault: float, mission: str) -> FaultFigures:
    rest = []
    for car in range(obs.n):
        r = obs.at_rest_since(car, t_fault)
        rest.append(None if r is None else r - t_fault)
    driven = [obs.driven_after(car, t_fault) for car in range(obs.n)]
    fin = obs.final(mission)
    stops = obs.estops_since(t_fault)
    return FaultFigures(
        fault,
        path,
        rest,
        driven,
        fin[1].reason if fin else "",
        stops[0][0] - t_fault if stops else None,
    )


def rss_mb(pid: int) -> float:
    """Resident memory (MB) of process ``pid``."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


# --------------------------------------------------------------------------------------------
# fleets


class SimFleet:
    """``carpush run``'s fleet on case 1 in real time, with an observer on the hub session (or,
    with ``router``, on a client session of that router)."""

    def __init__(
        self, logs: Path, name: str, router: str | None = None, samples: int | None = None
    ) -> None:
        self.scenario = load_scenario(CASE1)
        self.n = self.scenario.robots.count
        self.router = router
        self.hub = router or f"tcp/127.0.0.1:{transport.free_tcp_port()}"
        cfg = (
            transport.build_config("client", [self.hub])
            if router
            else transport.build_config(listen=[self.hub])
        )
        self.session = zenoh.open(cfg)
        options = FleetOptions(realtime=True, noise=None, samples=samples, router=router)
        self.fleet = Fleet(self.session, name, self.hub, CASE1, self.scenario, options, logs)
        self.name = name
        self.obs = Observer(self.session, name, self.n, self.fleet.secret)
        self.fleet.start()
        self.fleet.wait_ready(threading.Event())
        self.procs = self.fleet.procs

    def reset(self, seed: int = 0) -> int:
        reply = self.fleet.query(
            keys.sim_reset(self.name), msg.ResetRequest(seed=seed).encode(), 30
        )
        if not isinstance(reply, msg.ClockTick):
            raise RuntimeError(f"reset refused: {reply}")
        return reply.epoch

    def mission(self, mission: str, epoch: int) -> msg.MissionStatus:
        req = msg.MissionRequest(mission=mission, epoch=epoch)
        reply = self.fleet.query(keys.mission(self.name), req.encode(), 60)
        if not isinstance(reply, msg.MissionStatus):
            raise RuntimeError(f"mission reply {reply}")
        return reply

    def push(self, mission: str, after_s: float = 1.0) -> None:
        """Start ``mission`` and return once car 0 has pushed at speed for ``after_s`` s."""
        st = self.mission(mission, self.reset())
        if st.state != "accepted":
            raise RuntimeError(f"mission {mission} refused: {st.reason}")
        wait_for(
            lambda: (m := self.obs.mission()) is not None and m.state == "pushing", 90, "a push"
        )
        wait_for(lambda: self.obs.speed(0) > 0.2, 30, "car 0 at speed")
        time.sleep(after_s)

    def close(self) -> None:
        resume_all(self.procs.values())
        self.obs.close()
        self.fleet.stop()
        self.session.close()


class RealFleet:
    """The real-car path with loopback cars on case 1 (module docstring). The stand-in object is
    a fixed pose: a push runs about 1.2 s before the object deviation stops it. ``gap``: m each
    loopback car starts behind its contact (a longer approach)."""

    def __init__(self, logs: Path, name: str, gap: float = 0.02) -> None:
        self.scenario = load_scenario(CASE1)
        self.n = self.scenario.robots.count
        self.name = name
        self.logs = logs
        logs.mkdir(parents=True, exist_ok=True)
        self.secret = secrets.token_bytes(32)
        self.endpoint = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._files: list[object] = []
        self.pgid: int | None = None
        self.starts = initial_car_poses(make_plan(self.scenario), self.scenario.robots.car, gap)
        self.start_router()
        client = ["--fleet", name, "--mode", "client", "--connect", self.endpoint]
        obj = ",".join(str(v) for v in self.scenario.object.start)
        self.commands = {
            "world": ["mushr", "--world", "--backend", "loopback", f"--object-pose={obj}"],
            "coordinator": [
                "coordinator",
                str(CASE1),
                "--world",
                "real",
                "--lead-time",
                "0.1",
                "--insecure",  # loopback and no certificates: membership seals only
            ],
        }
        for i in range(self.n):
            pose = ",".join(f"{v:.6f}" for v in self.starts[i])
            self.commands[f"mushr{i}"] = [
                "mushr",
                str(CASE1),
                "--id",
                str(i),
                "--backend",
                "loopback",
                f"--start={pose}",
            ]
            self.commands[f"car{i}"] = ["car", str(CASE1), "--id", str(i)]
        self.commands = {
            k: [*v, *client, "--fleet-secret-file", "-"] for k, v in self.commands.items()
        }
        self.session = zenoh.open(transport.build_config("client", [self.endpoint]))
        self.watch = transport.LivelinessWatch(self.session, name)
        self.obs = Observer(self.session, name, self.n, self.secret)
        for service in self.commands:
            self.start(service)
        need = ["sim", "coordinator", *transport.car_services(self.n)]
        need += transport.driver_services(self.n)
        missing = self.watch.wait_for(need, 120.0)
        if missing:
            raise RuntimeError(f"not up: {sorted(missing)}")

    def _popen(self, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        f = open(self.logs / f"{name}.log", "ab")  # noqa: SIM115
        self._files.append(f)
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        p = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *args],
            cwd=ROOT,
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE,
            env=env,
            process_group=0 if self.pgid is None else self.pgid,
        )
        if self.pgid is None:
            self.pgid = p.pid
        if p.stdin is not None:
            p.stdin.write(self.secret.hex().encode() + b"\n")
            p.stdin.close()
        return p

    def start_router(self) -> float:
        """Start the router; the monotonic time it first accepted a connection."""
        self.procs["router"] = self._popen("router", ["router", "--listen", self.endpoint])
        return wait_listening(self.endpoint)

    def start(self, service: str) -> None:
        self.procs[service] = self._popen(service, self.commands[service])

    def mission(self, mission: str) -> msg.MissionStatus:
        for r in self.obs.link.query(
            keys.mission(self.name), msg.MissionRequest(mission=mission).encode(), 60
        ):
            st = msg.decode_any(r.payload)
            if isinstance(st, msg.MissionStatus):
                return st
        raise RuntimeError("no mission reply")

    def push(self, mission: str, after_s: float = 0.3) -> None:
        """Start ``mission``; return ``after_s`` s after car 0 reached push speed."""
        st = self.mission(mission)
        if st.state != "accepted":
            raise RuntimeError(f"mission {mission} refused: {st.reason}")
        wait_for(
            lambda: (m := self.obs.mission()) is not None and m.state == "pushing", 60, "a push"
        )
        wait_for(lambda: self.obs.speed(0) > 0.2, 30, "car 0 at speed")
        time.sleep(after_s)

    def log_text(self, service: str) -> str:
        return (self.logs / f"{service}.log").read_text(errors="replace")

    def close(self) -> None:
        resume_all(self.procs.values())
        self.obs.close()
        self.watch.close()
        self.session.close()
        if self.pgid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.pgid, signal.SIGINT)
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in self._files:
            f.close()  # type: ignore[attr-defined]


MONO_RE = re.compile(r"at (\d+\.\d+) \(monotonic\)")
REST_RE = re.compile(
    r"at rest (\d+\.\d+) s after .* zero(?: at (\d+\.\d+) \(monotonic\))?.* (\d+\.\d+) m"
)


def rest_reports(text: str) -> list[tuple[float, float | None, float]]:
    """(seconds to rest, monotonic time commands went to zero or None, metres driven since)
    of every stop a sim's or adapter's log reports."""
    out = []
    for line in text.splitlines():
        m = REST_RE.search(line)
        if m:
            zero = float(m.group(2)) if m.group(2) else None
            out.append((float(m.group(1)), zero, float(m.group(3))))
    return out


def wait_listening(endpoint: str, timeout: float = 20.0) -> float:
    """The monotonic time a TCP endpoint first accepted a connection."""
    import socket

    host, port = endpoint.removeprefix("tcp/").split(":")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection((host, int(port)), 0.2):
            return time.monotonic()
        time.sleep(0.01)
    raise RuntimeError(f"nothing listens on {endpoint}")


def zero_times(text: str, kind: str = "no_mission") -> list[float]:
    """Monotonic times an adapter's log says it started handing out ``kind`` zeros."""
    out = []
    for line in text.splitlines():
        if f"drive: {kind} at" in line and (m := MONO_RE.search(line)):
            out.append(float(m.group(1)))
    return out


@contextlib.contextmanager
def stopped(pid: int) -> Iterator[float]:
    """SIGSTOP ``pid`` for the block (yields the monotonic time it was stopped)."""
    os.kill(pid, signal.SIGSTOP)
    try:
        yield time.monotonic()
    finally:
        os.kill(pid, signal.SIGCONT)


FLOOD_SCRIPT = r"""
import sys, time, zenoh, json
from services import transport
from carpush_common.fleet.membership import Sealer
cfg = json.loads(sys.argv[1])
with zenoh.open(transport.build_config(cfg["mode"], cfg["connect"])) as s:
    pubs = [s.declare_publisher(k) for k in cfg["keys"]]
    sealer = Sealer(bytes.fromhex(cfg["secret"]), cfg["role"]) if cfg["secret"] else None
    payloads = [bytes.fromhex(p) for p in cfg["payloads"]]
    rate, end = cfg["rate"], time.monotonic() + cfg["seconds"]
    sent, t0 = 0, time.monotonic()
    print("READY", flush=True)
    refs = None
    if cfg.get("decreasing_refs"):
        import numpy as np
        from carpush_common.fleet import messages as msg
        t = np.arange(0.0, 60.0, 0.05)
        def refs(i):
            return msg.SegmentReference(
                car=0, mission=cfg["decreasing_refs"], ref_id=10**9 - i, phase="hold",
                segment=-1, times=t, poses=np.zeros((len(t), 3)), speeds=np.zeros(len(t)),
                curvatures=np.zeros(len(t)),
            ).encode()
    while time.monotonic() < end:
        for pub, key in zip(pubs, cfg["keys"]):
            p = refs(sent) if refs else payloads[sent % len(payloads)]
            pub.put(p, attachment=sealer.seal(key, p) if sealer else None)
            sent += 1
        lag = sent / rate - (time.monotonic() - t0)
        if lag > 0:
            time.sleep(lag)
    print(sent, time.monotonic() - t0, flush=True)
"""


def flooder(
    endpoint: str,
    mode: str,
    flood_keys: list[str],
    payloads: list[bytes],
    rate: float,
    seconds: float,
    secret: bytes | None = None,
    role: str = "coordinator",
    decreasing_refs: str = "",
) -> subprocess.Popen[str]:
    """A process putting ``payloads`` on ``flood_keys`` at ``rate`` samples/s for ``seconds``
    (sealed as ``role`` with ``secret``: a member gone bad; without: a stranger).
    ``decreasing_refs``: instead, car 0's hold references of that mission, ids going down."""
    import json

    cfg = {
        "mode": mode,
        "connect": [endpoint],
        "keys": flood_keys,
        "payloads": [p.hex() for p in payloads],
        "rate": rate,
        "seconds": seconds,
        "secret": secret.hex() if secret else "",
        "role": role,
        "decreasing_refs": decreasing_refs,
    }
    p = subprocess.Popen(
        [sys.executable, "-c", FLOOD_SCRIPT, json.dumps(cfg)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    if p.stdout is not None:
        p.stdout.readline()
    return p


# --------------------------------------------------------------------------------------------
# the faults: each starts a push on a ready fleet, injects one fault and measures


def _settle(obs: Observer, t_fault: float, timeout: float = 6.0) -> None:
    with contextlib.suppress(TimeoutError):
        wait_for(
            lambda: all(obs.at_rest_since(c, t_fault) is not None for c in range(obs.n)),
            timeout,
            "every car at rest",
        )


def _resumed(obs: Observer, since: float, seconds: float = 1.5) -> bool:
    """Did any car move again (above 0.05 m/s) in ``seconds`` s from ``since``?"""
    time.sleep(max(0.0, since + seconds - time.monotonic()))
    with obs.lock:
        return any(
            abs(v) > 0.05
            for tr in obs.tracks.values()
            for t, v in zip(tr.t, tr.speed, strict=False)
            if t >= since
        )


def coordinator_kill(f: SimFleet | RealFleet, path: str) -> FaultFigures:
    """SIGKILL the coordinator mid-push (the fleet cannot run another mission after)."""
    f.push("kill")
    t = time.monotonic()
    f.procs["coordinator"].kill()
    _settle(f.obs, t)
    fig = figures(f.obs, "coordinator SIGKILL", path, t, "kill")
    rest = [r for r in fig.rest_s if r is not None]
    fig.extra["resumed"] = _resumed(f.obs, t + (max(rest) if rest else 0.0))
    return fig


def coordinator_hang(f: SimFleet | RealFleet, path: str, stall: float = 0.6) -> FaultFigures:
    """SIGSTOP the coordinator mid-push for ``stall`` s (its token stays: only the heartbeat
    tells), then SIGCONT: the cars must stay stopped and the mission fail."""
    f.push("hang")
    pid = f.procs["coordinator"].pid
    with stopped(pid) as t:
        time.sleep(stall)
    t_cont = time.monotonic()
    _settle(f.obs, t)
    with contextlib.suppress(TimeoutError):
        wait_for(lambda: f.obs.final("hang") is not None, 10, "the mission's end")
    fig = figures(f.obs, f"coordinator SIGSTOP {stall} s", path, t, "hang")
    fig.extra["resumed"] = _resumed(f.obs, t_cont)
    return fig


def car_hang(f: SimFleet | RealFleet, path: str, hold: float = 1.5) -> FaultFigures:
    """SIGSTOP car controller 1 mid-push for ``hold`` s: the coordinator must declare it lost
    and stop car 0."""
    f.push("carhang")
    pid = f.procs["car/1" if isinstance(f, SimFleet) else "car1"].pid
    with stopped(pid) as t:
        with contextlib.suppress(TimeoutError):
            wait_for(lambda: f.obs.final("carhang") is not None, hold, "the mission's end")
        t_final = f.obs.final("carhang")
        time.sleep(max(0.0, t + hold - time.monotonic()))
    t_cont = time.monotonic()
    _settle(f.obs, t)
    fig = figures(f.obs, "car controller SIGSTOP", path, t, "carhang")
    fig.extra["failed_after_s"] = None if t_final is None else t_final[0] - t
    fig.extra["resumed"] = _resumed(f.obs, t_cont)
    return fig


def car_starve(f: SimFleet, stall: float) -> FaultFigures:
    """SIGSTOP car controller 1 mid-push for only ``stall`` s, then let the mission run on."""
    f.push(f"starve{int(stall * 1000)}")
    mission = f"starve{int(stall * 1000)}"
    with stopped(f.procs["car/1"].pid) as t:
        time.sleep(stall)
    with contextlib.suppress(TimeoutError):
        wait_for(lambda: f.obs.final(mission) is not None, 120, "the mission's end")
    fig = figures(f.obs, f"car controller SIGSTOP {stall} s", "sim", t, mission)
    fin = f.obs.final(mission)
    fig.extra["state"] = fin[1].state if fin else None
    fig.extra["lost"] = fig.reason.startswith("car_1_lost")
    fig.extra["longest_member_silences"] = longest_silences(f)
    return fig


def operator_estop(f: SimFleet) -> FaultFigures:
    """``carpush estop`` mid-push (a stranger's stop: the operator has no secret)."""
    f.push("estop")
    t_cmd = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "estop", "--fleet", f.name, "--connect", f.hub]
        + (["--mode", "client"] if f.router else []),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    with contextlib.suppress(TimeoutError):
        wait_for(
            lambda: any(e[1].source == "operator" for e in f.obs.estops_since(t_cmd)),
            5,
            "the operator's stop",
        )
    stops = [e for e in f.obs.estops_since(t_cmd) if e[1].source == "operator"]
    t = stops[0][0] if stops else t_cmd
    _settle(f.obs, t)
    fig = figures(f.obs, "carpush estop", "sim", t, "estop")
    fig.extra["exit"] = proc.returncode
    fig.extra["output"] = (proc.stdout.strip() or proc.stderr.strip()).splitlines()[-1][:120]
    rest = [r for r in fig.rest_s if r is not None]
    fig.extra["resumed"] = _resumed(f.obs, t + (max(rest) if rest else 0.0))
    return fig


def strangers(f: SimFleet | RealFleet, path: str, seconds: float = 2.0) -> FaultFigures:
    """A process without the secret commands every car at 0.9 m/s, acknowledges ticks, asks
    for a reset and a mission, sends a heartbeat, a release, and a token for a car that does
    not exist, for ``seconds`` s mid-push (a real fleet: during the push)."""
    mission = "spoof"
    f.push(mission, after_s=0.1)
    name = f.name
    endpoint, mode = (f.hub, "peer") if isinstance(f, SimFleet) else (f.endpoint, "client")
    if isinstance(f, SimFleet) and f.router:
        mode = "client"
    t = time.monotonic()
    bad = []
    with zenoh.open(transport.build_config(mode, [endpoint])) as s:
        token = s.liveliness().declare_token(keys.alive_car(name, 7))
        n = 0
        while time.monotonic() < t + seconds:
            for i in range(f.n):
                cmd = msg.CarCommand(car=i, tick=n, speed=0.9, steer=0.3)
                s.put(keys.car_cmd(name, i), cmd.encode())
            ack = msg.TickAck(tick=n, ref_ids=(-1,) * f.n, mission=mission)
            s.put(keys.clock_ack(name), ack.encode())
            hb = msg.MissionHeartbeat(mission="evil", lease=1 << 52, seq=n)
            s.put(keys.mission_heartbeat(name), hb.encode())
            release = msg.EmergencyStop(
                source="coordinator", reason="x", t=0.0, engaged=False, lease=1 << 52
            )
            s.put(keys.estop_release(name), release.encode())
            if n % 20 == 0:
                for key, payload in (
                    (keys.sim_reset(name), msg.ResetRequest(seed=9).encode()),
                    (keys.mission(name), msg.MissionRequest(mission="evil").encode()),
                ):
                    for r in s.get(key, payload=payload, timeout=2.0):
                        if r.ok is not None:
                            bad.append(msg.decode_any(r.ok.payload.to_bytes()))
            n += 1
            time.sleep(0.01)
        token.undeclare()
    with contextlib.suppress(TimeoutError):
        wait_for(lambda: f.obs.final(mission) is not None, 120, "the mission's end")
    fig = figures(f.obs, "stranger spoofing", path, t, mission)
    fin = f.obs.final(mission)
    fig.extra["state"] = fin[1].state if fin else None
    fig.extra["strangers_counted"] = fin[1].strangers if fin else None
    refused = [
        (isinstance(r, msg.Ack) and not r.ok)
        or (isinstance(r, msg.MissionStatus) and r.state == "failed")
        for r in bad
    ]
    fig.extra["queries_refused"] = f"{sum(refused)}/{len(refused)}"
    with f.obs.lock:
        spoof_window = [
            v
            for tr in f.obs.tracks.values()
            for tt, v in zip(tr.t, tr.speed, strict=False)
            if t <= tt <= t + seconds
        ]
    fig.extra["max_speed_during"] = max(spoof_window) if spoof_window else None
    fig.extra["longest_member_silences"] = longest_silences(f)
    return fig


SILENCE_RE = re.compile(r"longest member silences: (.*) \(lost after")


def longest_silences(f: SimFleet | RealFleet) -> str:
    """The coordinator's account of its last mission: each member's longest silence."""
    path = f.fleet.log_dir if isinstance(f, SimFleet) else f.logs
    found = SILENCE_RE.findall((path / "coordinator.log").read_text(errors="replace"))
    return found[-1] if found else ""


# --------------------------------------------------------------------------------------------
# link loss: the router restarts


def _zero_logged(text: str, after: float) -> float | None:
    """The first monotonic time after ``after`` a log says it zeroed its cars' commands."""
    times = [t for t in zero_times(text, "no_mission") + zero_times(text, "estop") if t > after]
    for line in text.splitlines():
        m = MONO_RE.search(line) if "every command is zero" in line else None
        if m is not None and float(m.group(1)) > after:
            times.append(float(m.group(1)))
    return min(times) if times else None


def _displacement(obs: Observer, before: float, after: float) -> list[float]:
    """Per car: distance from its last pose before ``before`` to its poses after ``after``
    (the largest), the straight-line part of what it drove while the link was down."""
    out = []
    for car in range(obs.n):
        t, p, _ = obs.tracks[car].snapshot()
        prev = [q for tt, q in zip(t, p, strict=False) if tt <= before]
        later = [q for tt, q in zip(t, p, strict=False) if tt >= after]
        out.append(
            max((math.dist(prev[-1][:2], q[:2]) for q in later), default=math.nan)
            if prev
            else math.nan
        )
    return out


def real_router_restart(f: RealFleet, outage: float = 2.0) -> FaultFigures:
    """Kill the router mid-push and start it again ``outage`` s later. The states cannot come
    through meanwhile: the times and distances are the adapters' own account (their logs)."""
    f.push("router")
    t = time.monotonic()
    f.procs["router"].kill()
    f.procs["router"].wait()
    time.sleep(outage)
    t_back = f.start_router()
    with contextlib.suppress(TimeoutError):
        wait_for(lambda: f.obs.final("router") is not None, 15, "the final status")
    fin = f.obs.final("router")
    with contextlib.suppress(TimeoutError):
        wait_for(
            lambda: all(f.obs.last_state_at(c) > t_back + 1.0 for c in range(f.n)), 10, "states"
        )
    rest: list[float | None] = []
    driven: list[float] = []
    for i in range(f.n):
        text = f.log_text(f"mushr{i}")
        zero = _zero_logged(text, t)
        reports = rest_reports(text)
        last = reports[-1] if reports and zero is not None else None
        rest.append(None if last is None or zero is None else zero - t + last[0])
        driven.append(last[2] if last is not None else math.nan)
    fig = FaultFigures(
        f"router SIGKILL, back after {outage:g} s",
        "real",
        rest,
        driven,
        fin[1].reason if fin else "",
    )
    fig.extra["status_after_link_s"] = None if fin is None else fin[0] - t_back
    fig.extra["moved_across_outage_m"] = max(_displacement(f.obs, t, t_back))
    fig.extra["resumed"] = _resumed(f.obs, t_back)
    return fig


def run_router_restart(logs: Path, outage: float = 2.0) -> FaultFigures:
    """``carpush run --router --realtime``: kill the router mid-push, start it again ``outage`` s
    later; when does ``carpush run`` report the failure? The sim's log tells when it zeroed the
    commands and how the cars came to rest (nothing comes through meanwhile)."""
    endpoint = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    logs.mkdir(parents=True, exist_ok=True)

    def router() -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            [sys.executable, "-m", "services.cli", "router", "--listen", endpoint],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )

    r = router()
    wait_listening(endpoint)
    run = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "run",
            str(CASE1),
            "--out",
            str(logs / "out"),
            "--router",
            endpoint,
            "--realtime",
            "--no-noise",
            "--no-record",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    lines: list[tuple[float, str]] = []

    def read() -> None:
        if run.stdout is not None:
            for line in run.stdout:
                lines.append((time.monotonic(), line.rstrip()))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    session = zenoh.open(transport.build_config("client", [endpoint]))
    obs = Observer(session, f"run{run.pid}j0", 2, None)
    try:
        wait_for(lambda: any("pushing" in x for _, x in lines), 180, "the push")
        wait_for(lambda: obs.speed(0) > 0.2, 30, "car 0 at speed")
        time.sleep(1.0)
        t = time.monotonic()
        os.killpg(r.pid, signal.SIGKILL)
        r.wait()
        time.sleep(outage)
        r = router()
        t_back = wait_listening(endpoint)
        wait_for(lambda: any("FAILED" in x for _, x in lines), 30, "carpush run's report")
        t_report = next(tt for tt, x in lines if "FAILED" in x)
        rc = run.wait(60)
        sim_log = (logs / "out" / "logs" / "job0" / "sim.log").read_text()
        zero = _zero_logged(sim_log, t)
        reports = [x for x in rest_reports(sim_log) if x[1] is not None and x[1] >= t - 0.1]
        report = next(x for _, x in lines if "FAILED" in x)
        rest = None if zero is None or not reports else zero - t + reports[0][0]
        fig = FaultFigures(
            f"router SIGKILL, back after {outage:g} s",
            "sim (carpush run --router)",
            [rest] * 2,
            [reports[0][2] if reports else math.nan] * 2,
            report.split("FAILED", 1)[1].strip(),
        )
        fig.extra["report_after_link_s"] = t_report - t_back
        fig.extra["exit"] = rc
        fig.extra["zero_commands_after_s"] = None if zero is None else zero - t
        fig.extra["resumed"] = _resumed(obs, t_back)
        return fig
    finally:
        obs.close()
        session.close()
        for p in (run, r):
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGINT)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()


# --------------------------------------------------------------------------------------------
# floods: one car controller, the rest of the fleet played by a session


class CarBench:
    """One ``carpush car --id 0`` process (real MPPI) whose fleet is played by this session,
    sealed with the fleet's secret: a 20 Hz real-time clock and every car's state, the mission
    heartbeat and a 60 s straight reference. It answers every tick: its command rate is its
    control rate."""

    def __init__(self, logs: Path) -> None:
        self.name = f"carbench{os.getpid()}"
        self.secret = secrets.token_bytes(32)
        self.hub = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
        self.session = zenoh.open(transport.build_config(listen=[self.hub]))
        self.obs = Observer(self.session, self.name, 2, self.secret)
        logs.mkdir(parents=True, exist_ok=True)
        self._log = open(logs / "car0.log", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.cli",
                "car",
                str(CASE1),
                "--id",
                "0",
                "--fleet",
                self.name,
                "--connect",
                self.hub,
                "--fleet-secret-file",
                "-",
            ],
            cwd=ROOT,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE,
            env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1"),
        )
        if self.proc.stdin is not None:
            self.proc.stdin.write(self.secret.hex().encode() + b"\n")
            self.proc.stdin.close()
        self._stop = threading.Event()
        self._links = {
            role: FleetLink(self.session, self.name, role, self.secret, Members(2), LOG)
            for role in ("sim", "coordinator")
        }
        self._epoch = b""  # the car's incarnation, which its heartbeats must name

        def on_status(rx: Received) -> None:
            self._epoch = rx.nonce

        self._links["coordinator"].subscribe(keys.car_status(self.name, 0), on_status, capacity=4)
        self._links["coordinator"].start()
        self._thread = threading.Thread(target=self._play, daemon=True)
        watch = transport.LivelinessWatch(self.session, self.name)
        if watch.wait_for(["car/0"], 60.0):
            raise RuntimeError("the car did not come up")
        watch.close()
        self._thread.start()
        wait_for(lambda: len(self.obs.commands[0]) > 20, 30, "commands")

    def _play(self) -> None:
        sim, coord = self._links["sim"], self._links["coordinator"]
        n, t0 = 0, time.monotonic()
        times = np.arange(0.0, 60.0, 0.05)
        ref = msg.SegmentReference(
            car=0,
            mission="bench",
            ref_id=0,
            phase="push",
            segment=0,
            times=times,
            poses=np.stack([0.3 * times, np.zeros_like(times), np.zeros_like(times)], axis=1),
            speeds=np.full(len(times), 0.3),
            curvatures=np.zeros(len(times)),
        )
        key = {
            "hb": keys.mission_heartbeat(self.name),
            "ref": keys.car_reference(self.name, 0),
            "clock": keys.clock(self.name),
        }
        while not self._stop.is_set():
            t = n * 0.05
            epochs = (("car/0", self._epoch),) if self._epoch else ()
            hb = msg.MissionHeartbeat(mission="bench", lease=1, seq=n, epochs=epochs).encode()
            coord.session.put(key["hb"], hb, attachment=coord.seal(key["hb"], hb))
            if n % 20 == 0:
                data = ref.encode()
                coord.session.put(key["ref"], data, attachment=coord.seal(key["ref"], data))
            for i in range(2):
                s = msg.CarState(
                    car=i, tick=n, t=t, pose=(0.3 * t, -0.3 + 0.6 * i, 0.0), speed=0.3, steer=0.0
                )
                k = keys.car_state(self.name, i)
                data = s.encode()
                sim.session.put(k, data, attachment=sim.seal(k, data))
            data = msg.ClockTick(tick=n, t=t, period=0.05, mode="realtime").encode()
            sim.session.put(key["clock"], data, attachment=sim.seal(key["clock"], data))
            n += 1
            time.sleep(max(0.0, t0 + n * 0.05 - time.monotonic()))

    def measure(self, seconds: float, flood: Callable[[], subprocess.Popen[str]] | None) -> dict:
        """Control rate (commands/s, min over 1 s windows and overall), longest gap, and the
        car's RSS (MB: before, highest) over ``seconds`` s, with ``flood`` running."""
        rss0 = rss_mb(self.proc.pid)
        p = flood() if flood is not None else None
        t0 = time.monotonic()
        peak = rss0
        while time.monotonic() < t0 + seconds:
            peak = max(peak, rss_mb(self.proc.pid))
            time.sleep(0.1)
        t1 = time.monotonic()
        windows = [self.obs.command_rate(0, t0 + k, t0 + k + 1.0)[0] for k in range(int(seconds))]
        rate, gap = self.obs.command_rate(0, t0, t1)
        sent = ""
        if p is not None:
            try:
                out, _ = p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                out, _ = p.communicate()
            n, secs = ([*out.split(), "0", "1"])[:2]
            sent = f"{float(n) / max(float(secs), 1e-9):.0f} samples/s sent"
        return {
            "rate_hz": rate,
            "min_1s_rate_hz": min(windows) if windows else 0.0,
            "max_gap_s": gap,
            "rss_before_mb": rss0,
            "rss_peak_mb": peak,
            "flood_sent": sent,
        }

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._log.close()
        for link in self._links.values():
            link.close()
        self.obs.close()
        self.session.close()
