"""Process supervision for one simulated fleet: start its services, watch them, tear them down.

A fleet is a simulator, one MPPI controller per car and a coordinator, each its own process,
all in one process group of their own, connected in peer mode to the launcher's session on
127.0.0.1 (multicast off) or in client mode to a router. :class:`Fleet` starts them, waits for
their liveliness tokens, notices a service that exits, and stops them all: SIGINT to the group,
then SIGKILL for anything still running after ``GRACE`` seconds; every child is reaped. Should
the launcher itself be killed outright, each service sees its parent gone
(``$CARPUSH_PARENT_PID``) and stops. A peer fleet authenticates every link with its run's own
credential (``services.run_credentials``), so no other process can join it; and every fleet gets
a fresh membership secret (docs/safety.md), handed to its services on their stdin, with which
they seal what they send: a sample without its seal does not count.

How the services are started is a :class:`FleetOptions` (frozen); what a trial does with them is
``services.trial``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import zenoh

from carpush_common.config import SENSING_PRESETS, CarActuation, Scenario
from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Members
from carpush_common.mission.metrics import SuccessTolerance
from carpush_common.sim.params import SimParams
from services import transport
from services.fleet_link import FleetLink
from services.run_credentials import RunCredentials
from services.world_args import Mismatch, parse_actuation, parse_mismatch, with_actuation

START_TIMEOUT = 90.0  # s for every service to declare its liveliness token
GRACE = 5.0  # s between SIGINT and SIGKILL at teardown


class RunError(CarpushError):
    """The run could not go on (a service died, a query got no answer, a timeout)."""


@dataclass(frozen=True)
class TrialNoiseSpec:
    """The trial perturbations the simulator draws from each reset's seed (standard deviations
    of the object's and each car's start pose, m, m, rad; relative half-ranges of the frictions)."""

    object_pose: tuple[float, float, float] = (0.01, 0.01, 0.02)
    car_pose: tuple[float, float, float] = (0.02, 0.01, 0.03)
    mu_ground: float = 0.1
    mu_contact: float = 0.1

    def as_dict(self) -> dict[str, object]:
        """The form result.json has always used ("object": "dx,dy,dth", ...)."""
        return {
            "object": ",".join(f"{v:g}" for v in self.object_pose),
            "car": ",".join(f"{v:g}" for v in self.car_pose),
            "mu_ground": self.mu_ground,
            "mu_contact": self.mu_contact,
        }

    def sim_args(self) -> list[str]:
        d = self.as_dict()
        return [
            "--noise-object",
            str(d["object"]),
            "--noise-car",
            str(d["car"]),
            "--noise-mu-ground",
            str(self.mu_ground),
            "--noise-mu-contact",
            str(self.mu_contact),
        ]


DEFAULT_NOISE = TrialNoiseSpec()


@dataclass(frozen=True)
class FleetOptions:
    """How a fleet's services are started (the same for every trial it runs).

    ``noise`` None runs every trial unperturbed; ``video`` renders the fleet's first trial to
    that file; ``router`` connects everything in client mode to that endpoint instead of the
    launcher's own peer endpoint; ``sensing`` is a sensing preset name handed to the services
    (the simulator measures with it, the cars and the coordinator tune their estimators to it;
    None: the scenario's ``[sensing]``, else ``mocap``) and ``sensing_latency`` overrides its
    latency (s); ``samples`` overrides the MPPI sample count. Model mismatch, in the simulator
    only: ``mass_scale``, ``mu_ground_scale``, ``mu_contact_scale`` multiply the object's mass
    and frictions, ``speed_scale`` ("0.8" or "1,0.8") is each car's fraction of its commanded
    speed; ``breakaway``, ``throttle_accel`` and ``steer_offset`` (the ``--breakaway``,
    ``--throttle-accel`` and ``--steer-offset`` flags) override the scenario's ``[actuation]``.
    ``drive_adapt`` False starts the cars with ``--no-drive-adapt`` (they trust the car model).
    ``tolerance``: the success tolerance the trials are scored with. ``scatter``: (min, max) m;
    each trial's cars start at poses drawn from its seed that far from the object
    (``carpush_common.planning.starts``) instead of at their first contacts.
    """

    realtime: bool = False
    feedback: bool = False
    noise: TrialNoiseSpec | None = DEFAULT_NOISE
    samples: int | None = None
    video: Path | None = None
    router: str | None = None
    zenoh_config: Path | None = None
    sensing: str | None = None
    sensing_latency: float | None = None
    mass_scale: float = 1.0
    mu_ground_scale: float = 1.0
    mu_contact_scale: float = 1.0
    speed_scale: str = ""
    breakaway: str = ""
    throttle_accel: float | None = None
    steer_offset: str = ""
    drive_adapt: bool = True
    tolerance: SuccessTolerance = dataclasses.field(default_factory=SuccessTolerance)
    scatter: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.scatter is not None and not 0.0 <= self.scatter[0] <= self.scatter[1]:
            raise CarpushError(f"--scatter: need 0 <= MIN <= MAX m, got {self.scatter}")
        if self.samples is not None and self.samples < 1:
            raise CarpushError(f"--samples must be 1 or more, got {self.samples}")
        if self.sensing is not None and self.sensing not in SENSING_PRESETS:
            raise CarpushError(
                f"--sensing: unknown preset {self.sensing!r} (known: {', '.join(SENSING_PRESETS)})"
            )
        SimParams(**self.mismatch())  # validates the factors (ScenarioError names the field)
        with_actuation(CarActuation(), self.actuation())  # and the real-car flags

    def actuation(self) -> dict[str, Any]:
        """The ``[actuation]`` fields the real-car flags override (the simulator only)."""
        return parse_actuation(self.breakaway, self.throttle_accel, self.steer_offset)

    def mismatch_record(self) -> dict[str, Any]:
        """The model-mismatch options as plain data (result.json, bench settings)."""
        out: dict[str, Any] = {
            k: list(v) if isinstance(v, tuple) else v for k, v in self.mismatch().items()
        }
        out["actuation"] = {
            k: list(v) if isinstance(v, tuple) else v for k, v in self.actuation().items()
        }
        return out

    def mismatch(self) -> Mismatch:
        """The SimParams fields of the model-mismatch options."""
        return parse_mismatch(
            self.mass_scale, self.mu_ground_scale, self.mu_contact_scale, self.speed_scale
        )

    def sensing_args(self) -> list[str]:
        """The ``--sensing`` flags of the simulator, the cars and the coordinator."""
        out: list[str] = []
        if self.sensing is not None:
            out += ["--sensing", self.sensing]
        if self.sensing_latency is not None:
            out += ["--sensing-latency", repr(self.sensing_latency)]
        return out

    def mismatch_args(self) -> list[str]:
        """The simulator's model-mismatch flags."""
        out: list[str] = []
        for flag, value in (
            ("--mass-scale", self.mass_scale),
            ("--mu-ground-scale", self.mu_ground_scale),
            ("--mu-contact-scale", self.mu_contact_scale),
        ):
            if value != 1.0:
                out += [flag, repr(value)]
        if self.speed_scale:
            out += ["--speed-scale", self.speed_scale]
        if self.breakaway:
            out += ["--breakaway", self.breakaway]
        if self.throttle_accel is not None:
            out += ["--throttle-accel", repr(self.throttle_accel)]
        if self.steer_offset:
            out += ["--steer-offset", self.steer_offset]
        return out

    def replace(self, **changes: object) -> FleetOptions:
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


def service_command(
    service: str,
    fleet: str,
    hub: str,
    scenario_path: Path,
    options: FleetOptions,
    credentials: RunCredentials | None = None,
) -> list[str]:
    """The command line of one service ("sim", "coordinator" or "car/<id>") of fleet ``fleet``."""
    # the membership secret comes on stdin (argv and the environment are readable by others)
    common = ["--fleet", fleet, "--connect", hub, "--fleet-secret-file", "-"]
    if credentials is not None:  # this run's own password: strangers cannot join
        common += credentials.args()
    if options.router:
        common += ["--mode", "client"]
    if options.zenoh_config is not None:
        common += ["--zenoh-config", str(options.zenoh_config.resolve())]
    scen = str(scenario_path)
    if service == "sim":
        cmd = [sys.executable, "-m", "services.sim_service", scen, *common]
        if options.realtime:
            cmd.append("--realtime")
        if options.noise is not None:
            cmd += options.noise.sim_args()
        if options.video is not None:
            cmd += ["--video", str(options.video)]
        return cmd + options.sensing_args() + options.mismatch_args()
    if service == "coordinator":
        cmd = [sys.executable, "-m", "services.coordinator", scen, *common, *options.sensing_args()]
        # the mission is done only within the tolerance the trials are scored with
        cmd += ["--goal-tolerance", repr(options.tolerance.position)]
        cmd += ["--goal-heading-tolerance", repr(options.tolerance.heading)]
        if options.feedback:
            cmd.append("--feedback")
        if options.realtime:
            cmd += ["--lead-time", "0.1"]
        return cmd
    car = int(service.split("/")[1])
    cmd = [sys.executable, "-m", "services.car_service", scen, "--id", str(car), *common]
    cmd += options.sensing_args()
    if options.samples is not None:
        cmd += ["--samples", str(options.samples)]
    if not options.drive_adapt:
        cmd.append("--no-drive-adapt")
    return cmd


def log_name(service: str) -> str:
    """The log file of a service: "car/1" -> "car1.log"."""
    return service.replace("/", "") + ".log"


class Fleet:
    """One fleet's processes and the launcher's view of their liveliness."""

    def __init__(
        self,
        session: zenoh.Session,
        name: str,
        hub: str,
        scenario_path: Path,
        scenario: Scenario,
        options: FleetOptions,
        log_dir: Path,
        credentials: RunCredentials | None = None,
    ) -> None:
        self.session = session
        self.credentials = credentials
        self.name = keys.check_fleet(name)
        self.hub = hub
        self.scenario_path = scenario_path
        self.scenario = scenario
        self.n = scenario.robots.count
        self.options = options
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.pgid: int | None = None
        self._files: list[IO[bytes]] = []
        self._stopped = False
        # a fresh secret per fleet: only its own services count as its members
        self.secret = secrets.token_bytes(32)
        self.members = Members(self.n)
        self.link = FleetLink(
            session, name, "operator", self.secret, self.members, logging.getLogger("carpush.run")
        )
        self.watch = transport.LivelinessWatch(
            session, name, None, self.members, self.link.strangers
        )

    @property
    def services(self) -> list[str]:
        return ["sim", *transport.car_services(self.n), "coordinator"]

    def start(self) -> None:
        env = dict(
            os.environ,
            OMP_NUM_THREADS="1",
            MKL_NUM_THREADS="1",
            PYTHONUNBUFFERED="1",
            **{transport.PARENT_ENV: str(os.getpid())},
        )
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for service in self.services:
            f = open(self.log_dir / log_name(service), "wb")  # noqa: SIM115
            self._files.append(f)
            # fork+exec in C (no Python runs in the child before exec), safe with zenoh open
            cmd = service_command(
                service, self.name, self.hub, self.scenario_path, self.options, self.credentials
            )
            if service == "coordinator":  # the run's mission record stays with its logs
                cmd += ["--mission-db", str(self.log_dir / "missions.sqlite")]
            p = subprocess.Popen(
                cmd,
                stdout=f,
                stderr=subprocess.STDOUT,
                stdin=subprocess.PIPE,
                env=env,
                process_group=0 if self.pgid is None else self.pgid,
            )
            if p.stdin is not None:
                p.stdin.write(self.secret.hex().encode() + b"\n")
                p.stdin.close()
            if self.pgid is None:
                self.pgid = p.pid
            self.procs[service] = p

    def wait_ready(self, stop: threading.Event) -> None:
        deadline = time.monotonic() + START_TIMEOUT
        want = set(self.procs)
        while not stop.is_set():
            missing = self.watch.wait_for(want, 0.2)
            if not missing:
                return
            self.check_alive()
            if time.monotonic() > deadline:
                raise RunError(f"fleet {self.name}: {sorted(missing)} not up in {START_TIMEOUT} s")
        raise RunError("interrupted")

    def check_alive(self) -> None:
        for service, p in self.procs.items():
            rc = p.poll()
            if rc is not None:
                raise RunError(
                    f"fleet {self.name}: {service} exited with status {rc}; "
                    f"log: {self.log_dir / log_name(service)}\n" + self.log_tail(service)
                )

    def log_tail(self, service: str, lines: int = 15) -> str:
        try:
            text = (self.log_dir / log_name(service)).read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + t for t in text[-lines:])

    def query(self, key: str, payload: bytes, timeout: float) -> msg.Message:
        """The first answer to a (sealed) query sealed by a member that may give it; RunError
        when none comes within ``timeout``."""
        for r in self.link.query(key, payload, timeout):
            return msg.decode_any(r.payload)
        raise RunError(f"fleet {self.name}: no answer on {key} within {timeout} s")

    def stats(self) -> msg.SimStats | None:
        try:
            m = self.query(keys.sim_stats(self.name), b"", 5.0)
        except CarpushError:
            return None
        return m if isinstance(m, msg.SimStats) else None

    def stop(self) -> None:
        """SIGINT to the group, then SIGKILL after the grace period; reaps every child.

        Safe to call twice."""
        if self._stopped:
            return
        self._stopped = True
        deadline = time.monotonic() + GRACE
        sim = self.procs.get("sim")
        if sim is not None and sim.poll() is None:
            # the simulator first: it would take the coordinator's exit for a lost coordinator
            # and end every normal run with a warning
            sim.send_signal(signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                sim.wait(GRACE / 2)
        if self.pgid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.pgid, signal.SIGINT)
        for p in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(max(0.0, deadline - time.monotonic()))
        if self.pgid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.pgid, signal.SIGKILL)
        for p in self.procs.values():
            p.wait()
        for f in self._files:
            f.close()
        self.link.close()
        self.watch.close()
