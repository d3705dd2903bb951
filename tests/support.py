"""Helpers shared by the tests (one of each; tests/conftest.py holds the fixtures built on them).

- :func:`wait_until`: poll a condition with a deadline (never a fixed sleep);
- :func:`hub_endpoint`, :func:`open_hub`, :func:`open_peer`: real zenoh sessions on 127.0.0.1
  (multicast off: ``services.transport.build_config``);
- :func:`carpush`: one ``carpush ...`` command run to its end, its output captured;
- :func:`start_service`, :func:`stop_process`: a service as a subprocess, logging to a file;
  :class:`ServiceGroup`: a whole fleet of them in one process group;
- :func:`real_fleet_commands`, :func:`request_mission`, :func:`forward_travel`: a "real" fleet of
  loopback cars, asking it for a mission, how far a car drove;
- :func:`a_trial_result`: a trial's result.json entry with the fields a test names.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np
import zenoh

from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.mission.plan_legs import initial_car_poses
from carpush_common.mission.trial import SimStatsSummary, TrialResult
from carpush_common.planning.pipeline import make_plan
from services import transport

ROOT = Path(__file__).resolve().parents[1]
T = TypeVar("T")


def talks_to_the_world(helper: T) -> T:
    """Marks a helper that opens sessions or starts processes: a test module that imports it is
    an integration test (tests/conftest.py)."""
    helper.talks_to_the_world = True  # type: ignore[attr-defined]
    return helper


def wait_until(
    predicate: Callable[[], object],
    timeout: float = 10.0,
    what: str | Callable[[], object] = "",
    step: float = 0.01,
) -> float:
    """Poll ``predicate`` every ``step`` s until it is truthy; the ``time.monotonic()`` it was.

    Raises AssertionError after ``timeout`` s, naming ``what``: the condition in words, or a
    callable giving them at that moment (a log's content). The predicate is tried once more at
    the deadline, so a slow machine never fails a condition that came true while it slept."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return time.monotonic()
        if time.monotonic() > deadline:
            if predicate():
                return time.monotonic()
            said = what() if callable(what) else what
            raise AssertionError(f"timed out after {timeout} s waiting for {said or predicate}")
        time.sleep(step)


def hub_endpoint() -> str:
    """``tcp/127.0.0.1:PORT`` on a currently free port."""
    return f"tcp/127.0.0.1:{transport.free_tcp_port()}"


@talks_to_the_world
def open_hub(endpoint: str | None = None) -> tuple[zenoh.Session, str]:
    """A zenoh peer session listening on ``endpoint`` (a free port when None), and the endpoint."""
    endpoint = endpoint or hub_endpoint()
    return zenoh.open(transport.build_config(listen=[endpoint])), endpoint


@talks_to_the_world
def open_peer(endpoint: str) -> zenoh.Session:
    """A zenoh peer session connected to ``endpoint``."""
    return zenoh.open(transport.build_config(connect=[endpoint]))


# outside every fleet's keys (keys.fleet_all): a probe never shows in a recording or a count
PROBE_KEY = "carpush-test/route-probe"


def wait_routed(receiver: zenoh.Session, sender: zenoh.Session, timeout: float = 10.0) -> None:
    """Wait until a put of ``sender`` reaches a subscriber that ``receiver`` declares now: then
    ``sender`` knows every subscription ``receiver`` declared before (zenoh sends declarations
    in order on a link), so nothing it publishes next is lost for want of a route. The probes
    use :data:`PROBE_KEY`, which no fleet subscription matches."""
    heard = threading.Event()
    sub = receiver.declare_subscriber(PROBE_KEY, lambda _sample: heard.set())
    try:
        wait_until(
            lambda: (sender.put(PROBE_KEY, b"probe"), heard.is_set())[1],
            timeout,
            "a route between the sessions",
            step=0.02,
        )
    finally:
        sub.undeclare()


@talks_to_the_world
def carpush(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """``python -m services.cli ARGS...`` (``carpush ARGS...``) from the repository root, run to
    its end (at most ``timeout`` s); stdout and stderr captured as text."""
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@talks_to_the_world
def start_service(
    argv: Sequence[str],
    log_path: Path,
    env: dict[str, str] | None = None,
    stdin: int | None = subprocess.DEVNULL,
) -> subprocess.Popen[bytes]:
    """``python -m services.cli ARGV...`` (``carpush ARGV...``) in a process group of its own,
    with stdout and stderr (unbuffered) in ``log_path``."""
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    with open(log_path, "wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "services.cli", *argv],
            cwd=ROOT,
            env=full_env,
            stdin=stdin,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def wait_log(path: Path, text: str, proc: subprocess.Popen[bytes], timeout: float) -> str:
    """Wait until ``text`` is in the log ``path`` of the live ``proc``; the log so far."""
    found: list[str] = []

    def written() -> bool:
        content = path.read_text(errors="replace") if path.exists() else ""
        found[:] = [content]
        if text in content:
            return True
        assert proc.poll() is None, f"exited {proc.returncode} before {text!r}:\n{content}"
        return False

    try:
        wait_until(written, timeout, f"{text!r} in {path}", step=0.05)
    except AssertionError as err:
        raise AssertionError(f"{err}:\n{found[0] if found else ''}") from None
    return found[0]


def stop_process(proc: subprocess.Popen[bytes], timeout: float = 15.0) -> int:
    """SIGINT to ``proc``'s process group (a service's clean stop), SIGKILL after ``timeout``
    s; the exit status."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
    return proc.wait(10)


@talks_to_the_world
class ServiceGroup:
    """Services started as ``carpush ARGV...`` in one process group (stopped together, as a
    fleet is), each logging to ``log_dir/NAME.log``; ``extra`` flags go to every service."""

    def __init__(
        self, log_dir: Path, env: dict[str, str] | None = None, extra: Sequence[str] = ()
    ) -> None:
        self.log_dir = log_dir
        self.env = {
            **os.environ,
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            "PYTHONUNBUFFERED": "1",
            **(env or {}),
        }
        self.extra = list(extra)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._pgid: int | None = None

    def start(self, name: str, argv: Sequence[str]) -> subprocess.Popen[bytes]:
        with open(self.log_dir / f"{name}.log", "wb") as out:
            p = subprocess.Popen(
                [sys.executable, "-m", "services.cli", *argv, *self.extra],
                cwd=ROOT,
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=self.env,
                process_group=0 if self._pgid is None else self._pgid,
            )
        self._pgid = self._pgid or p.pid
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def running(self) -> dict[str, int | None]:
        """Each service's exit status so far (None: running)."""
        return {k: p.poll() for k, p in self.procs.items()}

    def stop(self, timeout: float = 15.0) -> dict[str, int]:
        """SIGINT to the group, SIGKILL to whoever outlives ``timeout`` s; the exit statuses."""
        if self._pgid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self._pgid, signal.SIGINT)
        for p in self.procs.values():
            try:
                p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        return {k: p.returncode for k, p in self.procs.items()}

    def __enter__(self) -> ServiceGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def real_fleet_commands(
    scenario_path: Path,
    role_flags: Callable[[str], list[str]] = lambda role: [],
    starts: np.ndarray | None = None,
) -> dict[str, list[str]]:
    """The ``carpush`` arguments of a "real" fleet of loopback cars for the scenario: ``world``
    (``mushr --world`` with the object standing still at its start), ``coordinator --world real``
    and, per car i, ``mushr<i>`` (a loopback car at ``starts[i]``, by default its planned start)
    and ``car<i>`` (its controller). ``role_flags(role)`` adds each role's own flags (the roles
    of ``carpush_common.fleet.security``: world, coordinator, car<i>-adapter, car<i>-controller)."""
    from carpush_common.fleet import security

    scenario = load_scenario(scenario_path)
    if starts is None:
        starts = initial_car_poses(make_plan(scenario), scenario.robots.car)
    obj = ",".join(map(str, scenario.object.start))
    commands = {
        "world": ["mushr", "--world", "--backend", "loopback", f"--object-pose={obj}"],
        "coordinator": ["coordinator", str(scenario_path), "--world", "real", "--lead-time", "0.1"],
    }
    roles = {"world": "world", "coordinator": "coordinator"}
    for i, start in enumerate(starts):
        pose = ",".join(f"{v:.6f}" for v in start)
        commands[f"mushr{i}"] = [
            "mushr", str(scenario_path), "--id", str(i), "--backend", "loopback", f"--start={pose}",
        ]  # fmt: skip
        commands[f"car{i}"] = ["car", str(scenario_path), "--id", str(i)]
        roles[f"mushr{i}"] = security.adapter_role(i)
        roles[f"car{i}"] = security.controller_role(i)
    return {name: [*argv, *role_flags(roles[name])] for name, argv in commands.items()}


def request_mission(
    session: zenoh.Session, fleet: str, mission: str, timeout: float = 60.0
) -> msg.MissionStatus:
    """Ask the fleet's coordinator for ``mission``; its first reply, which must accept it."""
    replies = list(
        session.get(
            keys.mission(fleet),
            payload=msg.MissionRequest(mission=mission).encode(),
            timeout=timeout,
        )
    )
    assert replies and replies[0].ok is not None, "no answer to the mission request"
    status = msg.MissionStatus.decode(transport.payload_bytes(replies[0].ok))
    assert status.state == "accepted", status.reason
    return status


def forward_travel(first: msg.CarState, last: msg.CarState) -> float:
    """How far (m) a car went from ``first`` to ``last`` along its heading at ``first``."""
    (x0, y0, th0), (x1, y1, _) = first.pose, last.pose
    return (x1 - x0) * math.cos(th0) + (y1 - y0) * math.sin(th0)


def a_trial_result(seed: int = 0, success: bool = True, **fields: object) -> TrialResult:
    """A trial result of ``seed``: a success 1 cm from the goal on a 4 m path unless ``fields``
    (TrialResult's, ``sim_stats`` as a dict) say otherwise."""
    stats = fields.pop("sim_stats", None)
    base: dict[str, object] = {
        "seed": seed,
        "success": success,
        "reason": "" if success else "off_goal: 6.0 cm",
        "final_object_pose": [4.01, 0.0, 0.0],
        "final_error_m": 0.01,
        "lateral_error_m": 0.0,
        "heading_error_rad": 0.0,
        "path_length_m": 4.0,
        "sim_time_s": 14.0,
        "wall_time_s": 14.1,
        "mission_finished": success,
        "scored_on": "truth",
        "measured_final_object_pose": [4.01, 0.0, 0.0],
        "longitudinal_error_m": 0.01,
        "planned_path_length_m": 4.0,
        "segments": 1,
        "replans": 0,
        "decode_errors": 0,
    }
    result = TrialResult(**(base | fields))  # type: ignore[arg-type]
    if isinstance(stats, dict):
        full: dict[str, object] = {"steps": 280, "speed_sim_per_wall": 1.0, "stale_car_steps": 0,
                "latency_p50_ms": 0.0, "latency_p99_ms": 0.0, "overruns": 0, "mu_ground": 0.4}  # fmt: skip
        result.sim_stats = SimStatsSummary(**(full | stats))  # type: ignore[arg-type]
    return result
