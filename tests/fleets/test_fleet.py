"""End-to-end fleet tests: real processes, real zenoh on 127.0.0.1 (multicast off), real MuJoCo
and MPPI. Every wait has a deadline; nothing sleeps a fixed time to let things happen."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import ANY_MEMBER, Sealer, allowed
from services import transport
from services.launcher import Fleet, FleetOptions
from services.recording import driven_paths, read_recording
from tests.support import wait_until

# whole fleets (coordinator, cars, simulator as processes): the end-to-end tier
pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
CASE1 = ROOT / "scenarios" / "case1.toml"
# the fleet's safety periods widened for a loaded machine ($CARPUSH_SAFETY, every process)
RELAXED_SAFETY = (
    "lease_timeout=1.0,lease_timeout_lockstep=1.0,lost_after=1.0,lost_after_lockstep=1.0"
)
RESULT_TRIAL_FIELDS = {
    "seed",
    "success",
    "reason",
    "final_object_pose",
    "final_error_m",
    "lateral_error_m",
    "heading_error_rad",
    "path_length_m",
    "sim_time_s",
    "wall_time_s",
}
RESULT_SUMMARY_FIELDS = {
    "success_rate",
    "mean_error_m",
    "std_error_m",
    "mean_lateral_error_m",
    "mean_path_length_m",
}


def _fleet_processes(tag: str) -> list[int]:
    """Pids of live processes whose command line contains ``tag``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().split(")")[-1].split()[0]
        except OSError:
            continue
        if tag in cmd and state != "Z":
            out.append(int(d.name))
    return out


def _cpu_seconds(pid: int) -> float:
    """User plus system CPU time (s) process ``pid`` has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _args(realtime: bool = False) -> FleetOptions:
    return FleetOptions(realtime=realtime, noise=None)


def _start_fleet(
    hub: tuple[zenoh.Session, str], tmp_path: Path, name: str, realtime: bool = False
) -> Fleet:
    session, endpoint = hub
    fleet = Fleet(
        session, name, endpoint, CASE1, load_scenario(CASE1), _args(realtime), tmp_path / name
    )
    fleet.start()
    try:
        fleet.wait_ready(threading.Event())
    except BaseException:
        fleet.stop()
        raise
    return fleet


def _mission(fleet: Fleet, mission: str, epoch: int) -> msg.MissionStatus:
    req = msg.MissionRequest(mission=mission, epoch=epoch)
    reply = fleet.query(keys.mission(fleet.name), req.encode(), 30.0)
    assert isinstance(reply, msg.MissionStatus)
    return reply


def _reset(fleet: Fleet, seed: int = 0) -> int:
    reply = fleet.query(keys.sim_reset(fleet.name), msg.ResetRequest(seed=seed).encode(), 30.0)
    assert isinstance(reply, msg.ClockTick)
    return reply.epoch


class StatusWatch:
    """The latest mission status and car statuses of a fleet, seen from the test's session."""

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self.mission: msg.MissionStatus | None = None
        self.cars: dict[int, msg.CarStatus] = {}
        self.speeds: dict[int, list[tuple[float, float]]] = {}
        self.estops: list[msg.EmergencyStop] = []
        self._subs = [
            session.declare_subscriber(keys.estop(fleet), self._on_estop),
            session.declare_subscriber(keys.mission_status(fleet), self._on_mission),
            session.declare_subscriber(keys.car_status_all(fleet), self._on_car),
            session.declare_subscriber(keys.car_state_all(fleet), self._on_state),
        ]

    def _on_estop(self, s: zenoh.Sample) -> None:
        self.estops.append(msg.EmergencyStop.decode(s.payload.to_bytes()))

    def _on_mission(self, s: zenoh.Sample) -> None:
        self.mission = msg.MissionStatus.decode(s.payload.to_bytes())

    def _on_car(self, s: zenoh.Sample) -> None:
        m = msg.CarStatus.decode(s.payload.to_bytes())
        self.cars[m.car] = m

    def _on_state(self, s: zenoh.Sample) -> None:
        m = msg.CarState.decode(s.payload.to_bytes())
        self.speeds.setdefault(m.car, []).append((time.monotonic(), m.speed))

    def stopped_at(self, car: int, since: float, states: int = 1) -> float | None:
        """When (monotonic s) ``car`` came to rest after ``since`` and stayed there, for at least
        ``states`` of its published states; None while it has not."""
        after = [(t, v) for t, v in list(self.speeds.get(car, [])) if t > since]
        for k, (t, _v) in enumerate(after):
            if all(abs(w) < 0.02 for _, w in after[k:]) and len(after) - k >= states:
                return t
        return None

    def pushing(self, car: int, speed: float, after_s: float = 0.0) -> bool:
        """The mission has pushed for ``after_s`` s and ``car`` drives faster than ``speed`` m/s."""
        m = self.mission
        speeds = self.speeds.get(car)
        return bool(
            m is not None
            and m.state == "pushing"
            and m.t > after_s
            and speeds
            and speeds[-1][1] > speed
        )

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


@contextlib.contextmanager
def watched_fleet(
    hub: tuple[zenoh.Session, str], tmp_path: Path, name: str, realtime: bool = False
) -> Iterator[tuple[Fleet, StatusWatch]]:
    """A started fleet on case 1 and a watch on it; both closed at the end, and no process of
    the fleet may outlive it."""
    fleet = _start_fleet(hub, tmp_path, name, realtime)
    watch = StatusWatch(hub[0], fleet.name)
    try:
        yield fleet, watch
    finally:
        watch.close()
        fleet.stop()
    assert _fleet_processes(fleet.name) == []


def test_carpush_run_case1_succeeds_and_writes_result(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "run", str(CASE1), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["scenario"] == "case1" and result["mode"] == "lockstep"
    assert result["feedback"] is False
    assert set(result["summary"]) >= RESULT_SUMMARY_FIELDS
    (trial,) = result["trials"]
    assert set(trial) >= RESULT_TRIAL_FIELDS
    assert trial["success"] is True and trial["reason"] == ""
    assert trial["mission_finished"] is True and trial["scored_on"] == "truth"
    assert result["sensing"]["preset"] == "mocap"  # the fleet measured, the score is exact
    assert trial["measured_final_object_pose"] != trial["final_object_pose"]
    assert math.dist(trial["measured_final_object_pose"][:2], trial["final_object_pose"][:2]) < 0.01
    assert {"mean_along_error_m", "sem_lateral_error_m", "mission_finished_rate"} <= set(
        result["summary"]
    )
    goal = (4.0, 0.0, 0.0)
    assert trial["final_error_m"] == pytest.approx(
        math.dist(trial["final_object_pose"][:2], goal[:2])
    )
    assert trial["final_error_m"] < 0.05
    assert 3.8 < trial["path_length_m"] < 4.2
    assert trial["sim_stats"]["missed_commands"] == 0
    assert (out / "paths.png").stat().st_size > 10_000
    assert "trial 1/1 (seed 0): success" in proc.stdout
    # the console says where everything went and how to record the fleet from outside
    assert f"logs in {out / 'logs'}" in proc.stdout and str(out / "run.mcap") in proc.stdout
    assert "carpush record --fleet run" in proc.stdout
    layout = json.loads((out / "foxglove-layout.json").read_text())  # this fleet's two cars
    assert str(out / "foxglove-layout.json") in proc.stdout
    assert [p["value"] for p in layout["configById"]["Plot!tracking"]["paths"]] == [
        "/car/0/status.tracking_error_m",
        "/car/1/status.tracking_error_m",
    ]
    # a normal run ends without warnings: the sim stops before the coordinator it watches
    assert "coordinator lost" not in (out / "logs" / "job0" / "sim.log").read_text()
    # The run was recorded: the last recorded object state is the reported final pose.
    metadata, messages = read_recording(out / "run.mcap")
    assert metadata["carpush"]["scenario"] == "case1"
    object_poses, car_poses = driven_paths(messages)
    assert sorted(car_poses) == [0, 1]
    assert math.dist(object_poses[-1][:2], trial["final_object_pose"][:2]) < 0.02


def _launch_until_pushing(out: Path, *extra: str) -> tuple[subprocess.Popen[str], str]:
    """Start `carpush run` on case 1 in its own process group; return once a push has started."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli.run", str(CASE1), "--out", str(out), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
        start_new_session=True,
    )
    assert proc.stdout is not None
    deadline = time.monotonic() + 120
    for line in proc.stdout:
        if "pushing" in line:
            break
        if time.monotonic() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError("no push started")
    return proc, f"run{proc.pid}j0"


def test_ctrl_c_tears_the_fleet_down(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc, tag = _launch_until_pushing(out, "--trials", "3")
    try:
        assert len(_fleet_processes(tag)) == 4  # sim, two cars, coordinator
        os.killpg(proc.pid, signal.SIGINT)
        said, _ = proc.communicate(timeout=30)
        assert proc.returncode == 130
        assert "interrupted (SIGINT)" in said and "interrupted after" in said  # says so
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    assert _fleet_processes(tag) == []
    result = json.loads((out / "result.json").read_text())
    assert result["interrupted"] is True and result["complete"] is False


def test_a_launcher_killed_outright_leaves_no_fleet_behind(tmp_path: Path) -> None:
    proc, tag = _launch_until_pushing(tmp_path / "out")
    try:
        assert len(_fleet_processes(tag)) == 4
        proc.kill()  # SIGKILL: no teardown by the launcher; its services watch their parent
        proc.wait(10)
        wait_until(lambda: _fleet_processes(tag) == [], 15, "the orphaned services to exit")
    finally:
        for pid in _fleet_processes(tag):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def _inject_garbage(
    session: zenoh.Session,
    fleet: str,
    n_cars: int,
    stop: threading.Event,
    secret: bytes | None = None,
) -> int:
    """Malformed samples on every key a service subscribes to, until ``stop``; returns how many.
    With the fleet's ``secret`` each is sealed by a role allowed on its key (a member gone bad:
    counted as malformed), without it they come from a stranger (counted as such)."""
    bad_payloads = [
        b"\xff\x00garbage",
        msg.Ack(ok=True).encode(),  # valid msgpack, wrong message type
        b"\x85\xa1v\x01\xa4type\xa9car_state\xa3car\x00\xa4tick\x01\xa1t\xcb\x7f\xf8\x00\x00\x00\x00\x00\x00",
    ]
    key_list = [
        keys.object_state(fleet),
        keys.clock(fleet),
        keys.clock_ack(fleet),
        keys.estop(fleet),
        keys.estop_release(fleet),
        keys.mission_heartbeat(fleet),
    ]
    for i in range(n_cars):
        key_list += [
            keys.car_state(fleet, i),
            keys.car_cmd(fleet, i),
            keys.car_reference(fleet, i),
            keys.car_status(fleet, i),
        ]
    sealers = {}
    if secret is not None:
        for key in key_list:
            role = sorted(r for r in allowed(fleet, key) if r != ANY_MEMBER) or ["operator"]
            sealers[key] = Sealer(secret, role[0])
    sent = 0
    while not stop.is_set():
        for key in key_list:
            for p in bad_payloads:
                att = sealers[key].seal(key, p) if key in sealers else None
                session.put(key, p, attachment=att)
                sent += 1
        stop.wait(0.05)
    return sent


def test_malformed_samples_on_every_key_are_dropped_and_the_mission_succeeds(
    hub: tuple[zenoh.Session, str], tmp_path: Path
) -> None:
    session, _ = hub
    with watched_fleet(hub, tmp_path, f"fleetbad{os.getpid()}") as (fleet, watch):
        epoch = _reset(fleet)
        # malformed queries are answered with a refusal, not a crash; so are strangers'
        (bad,) = fleet.link.query(keys.mission(fleet.name), b"\x01\x02", 10)
        refusal = msg.MissionStatus.decode(bad.payload)
        assert refusal.state == "failed" and "malformed mission request" in refusal.reason
        (bad,) = fleet.link.query(keys.sim_reset(fleet.name), b"\xc1", 10)
        assert msg.Ack.decode(bad.payload).ok is False
        req = msg.MissionRequest(mission="stranger", epoch=epoch).encode()
        stranger = list(session.get(keys.mission(fleet.name), payload=req, timeout=10))
        reply = stranger[0].ok
        assert reply is not None
        refusal = msg.MissionStatus.decode(reply.payload.to_bytes())
        assert refusal.state == "failed" and "not a member" in refusal.reason
        # a well-formed request for a goal outside the arena is refused, not a crash
        far = msg.MissionRequest(mission="far-goal", goal=(9000.0, 0.0, 0.0), epoch=epoch)
        answer = fleet.query(keys.mission(fleet.name), far.encode(), 30.0)
        assert isinstance(answer, msg.MissionStatus) and answer.state == "failed"
        assert "planning_failed" in answer.reason and "arena.bounds" in answer.reason

        stop = threading.Event()
        sent: list[int] = []
        injectors = [
            threading.Thread(
                target=lambda s=secret: sent.append(
                    _inject_garbage(session, fleet.name, 2, stop, s)
                )
            )
            for secret in (None, fleet.secret)
        ]
        accepted = _mission(fleet, "garbage-1", epoch)
        assert accepted.state == "accepted", accepted.reason
        for injector in injectors:
            injector.start()
        wait_until(
            lambda: watch.mission is not None and watch.mission.state == "pushing",
            60,
            "pushing",
        )
        wait_until(lambda: watch.mission is not None and watch.mission.t > 3.0, 60, "3 s of push")
        stop.set()
        for injector in injectors:
            injector.join(10)
        wait_until(lambda: watch.mission is not None and watch.mission.finished, 120, "mission end")
        final = watch.mission
        assert final is not None
        assert final.state == "done", final.reason
        assert math.dist(final.object_pose[:2], (4.0, 0.0)) < 0.05
        assert len(sent) == 2 and min(sent) > 0
        # every service counted drops: coordinator (status), cars (their statuses), sim (stats),
        # the stranger's apart from the member's
        assert final.decode_errors > 0 and final.strangers > 0
        wait_until(
            lambda: all(
                watch.cars.get(i)
                and watch.cars[i].decode_errors > 0
                and watch.cars[i].strangers > 0
                for i in (0, 1)
            ),
            10,
            "car statuses with drops",
        )
        stats = fleet.stats()
        assert stats is not None and stats.decode_errors > 0 and stats.strangers > 0
        for log in ("sim", "car0", "car1", "coordinator"):
            text = (fleet.log_dir / f"{log}.log").read_text()
            assert "dropped malformed sample" in text, log
            assert "dropped sample from a stranger" in text, log
            assert "Traceback" not in text, log
        coord_log = (fleet.log_dir / "coordinator.log").read_text()
        assert keys.object_state(fleet.name) in coord_log
        assert keys.car_cmd(fleet.name, 0) in (fleet.log_dir / "sim.log").read_text()
        assert keys.car_reference(fleet.name, 1) in (fleet.log_dir / "car1.log").read_text()
        assert all(p.poll() is None for p in fleet.procs.values())

        # without all cars the coordinator refuses a mission
        fleet.procs["car/0"].kill()
        wait_until(lambda: not fleet.watch.is_alive("car/0"), 5, "car 0 token to go")
        refused = _mission(fleet, "garbage-2", _reset(fleet))
        assert refused.state == "failed" and "missing services: car/0" in refused.reason


@pytest.mark.parametrize("realtime", [True, False], ids=["realtime", "lockstep"])
def test_killing_a_car_mid_push_stops_the_others_and_fails_the_mission(
    hub: tuple[zenoh.Session, str], tmp_path: Path, realtime: bool
) -> None:
    name = f"fleetkill{int(realtime)}x{os.getpid()}"
    with watched_fleet(hub, tmp_path, name, realtime) as (fleet, watch):
        reply = _mission(fleet, "kill-1", _reset(fleet))
        assert reply.state == "accepted", reply.reason
        wait_until(lambda: watch.pushing(0, 0.2, after_s=2.5), 60, "car 0 pushing at speed")
        t_kill = time.monotonic()
        fleet.procs["car/1"].kill()
        wait_until(lambda: watch.mission is not None and watch.mission.finished, 10, "mission end")
        final = watch.mission
        assert final is not None and final.state == "failed"
        assert "car/1" in final.reason and "lost" in final.reason
        wait_until(lambda: any(e.engaged for e in watch.estops), 5, "emergency stop")
        engaged = [e for e in watch.estops if e.engaged]
        assert engaged[0].source == "coordinator" and "car/1" in engaged[0].reason

        wait_until(lambda: watch.stopped_at(0, t_kill) is not None, 5, "car 0 stop")
        t_stop = watch.stopped_at(0, t_kill)
        assert t_stop is not None
        assert t_stop - t_kill < 0.5, f"car 0 stopped {t_stop - t_kill:.3f} s after the kill"
        assert fleet.procs["car/0"].poll() is None and fleet.procs["sim"].poll() is None
        before = [v for t, v in watch.speeds[0] if t < t_kill]
        assert np.max(np.abs(before)) > 0.2


def test_killing_the_coordinator_mid_push_stops_the_cars_in_real_time(
    hub: tuple[zenoh.Session, str], tmp_path: Path
) -> None:
    with watched_fleet(hub, tmp_path, f"fleetcoord{os.getpid()}", True) as (fleet, watch):
        assert _mission(fleet, "coord-1", _reset(fleet)).state == "accepted"
        wait_until(lambda: watch.pushing(0, 0.2), 60, "car 0 pushing at speed")
        t_kill = time.monotonic()
        fleet.procs["coordinator"].kill()  # its references run on for seconds yet

        wait_until(lambda: watch.stopped_at(0, t_kill, states=10) is not None, 5, "car 0 to stop")
        t_stop = watch.stopped_at(0, t_kill, states=10)
        assert t_stop is not None and t_stop - t_kill < 1.0, "car 0 drove on"
        assert fleet.procs["sim"].poll() is None and fleet.procs["car/0"].poll() is None
        assert "coordinator lost" in (fleet.log_dir / "sim.log").read_text()


def test_operator_emergency_stop_fails_the_mission_and_the_next_one_succeeds(
    hub: tuple[zenoh.Session, str], tmp_path: Path
) -> None:
    session, _ = hub
    with watched_fleet(hub, tmp_path, f"fleetstop{os.getpid()}") as (fleet, watch):
        assert _mission(fleet, "stop-1", _reset(fleet)).state == "accepted"
        wait_until(lambda: watch.mission is not None and watch.mission.t > 2.0, 60, "push")
        stop = msg.EmergencyStop(source="operator", reason="test stop", t=0.0)
        session.put(keys.estop(fleet.name), stop.encode())
        wait_until(lambda: watch.mission is not None and watch.mission.finished, 10, "mission end")
        assert watch.mission is not None and watch.mission.state == "failed"
        # the test's session holds no seal: a stranger's stop is honoured, and said to be one
        assert watch.mission.reason == "emergency_stop: by operator (unverified): test stop"
        wait_until(
            lambda: all(abs(watch.speeds[i][-1][1]) < 0.02 for i in (0, 1)), 5, "cars stopped"
        )
        # stopped cars under a stop: the sim waits for a release or reset, it does not spin
        cpu0, wall0 = _cpu_seconds(fleet.procs["sim"].pid), time.monotonic()
        time.sleep(2.0)
        cpu = _cpu_seconds(fleet.procs["sim"].pid) - cpu0
        assert cpu < 0.25 * (time.monotonic() - wall0), f"idle sim used {cpu:.2f} s of CPU"
        # the next trial is not poisoned by the earlier stop: it plans from the reset pose, not
        # from the stopped trial's last object state (a bug seen in Table I's case 1)
        accepted = _mission(fleet, "stop-2", _reset(fleet, seed=1))
        assert accepted.state == "accepted"
        start = load_scenario(CASE1).object.start
        assert accepted.n_segments == 1 and len(accepted.planned_path)
        assert math.dist(accepted.planned_path[0][:2], start[:2]) < 0.1
        wait_until(
            lambda: (
                watch.mission is not None
                and watch.mission.mission == "stop-2"
                and watch.mission.finished
            ),
            120,
            "second mission",
        )
        second = watch.mission  # a new mission: its own state, not the first one's
        assert second is not None and second.state == "done", second


@pytest.mark.slow
def test_realtime_consecutive_trials_both_succeed(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli.run",
            str(CASE1),
            "--out",
            str(out),
            "--realtime",
            "--trials",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        # generous leases: on a loaded machine a real-time fleet's 0.25 s lease lapsed between
        # two heartbeats (a starved process, not a fault: tests/fleets/test_safety_faults.py proves
        # the default margins); what this test proves is two trials in a row
        env={**os.environ, "CARPUSH_SAFETY": RELAXED_SAFETY},
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["mode"] == "realtime"
    assert [t["success"] for t in result["trials"]] == [True, True]
    for t in result["trials"]:
        # real time, not lockstep: most commands on their tick, sim time about wall time (wide
        # bounds: no timing assertion, 98 of 634 commands missed at load 13)
        assert t["sim_stats"]["missed_commands"] < t["sim_stats"]["on_time_commands"]
        assert 0.5 < t["sim_time_s"] / t["wall_time_s"] < 2.0


def test_client_mode_through_carpush_router(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "router", "--listen", endpoint],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        start_new_session=True,
    )
    try:
        assert router.stdout is not None and router.stdout.readline().strip() == "READY"
        out = tmp_path / "out"
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "services.cli.run",
                str(CASE1),
                "--out",
                str(out),
                "--router",
                endpoint,
                "--no-noise",
            ],
            capture_output=True,
            text=True,
            timeout=240,
            cwd=ROOT,
        )
        assert proc.returncode == 0, proc.stdout + proc.stderr
        (trial,) = json.loads((out / "result.json").read_text())["trials"]
        assert trial["success"] and trial["final_error_m"] < 0.05
        for log in ("sim", "car0", "car1", "coordinator"):
            text = (out / "logs" / "job0" / f"{log}.log").read_text()
            assert f'zenoh mode "client", connect ["{endpoint}"]' in text, log
    finally:
        os.killpg(router.pid, signal.SIGINT)
        assert router.wait(10) == 0


@pytest.mark.slow
def test_a_hung_car_is_noticed_by_its_lease_and_stops_the_fleet(
    hub: tuple[zenoh.Session, str], tmp_path: Path
) -> None:
    with watched_fleet(hub, tmp_path, f"fleethung{os.getpid()}", True) as (fleet, watch):
        car1 = fleet.procs["car/1"]
        try:
            assert _mission(fleet, "hung-1", _reset(fleet)).state == "accepted"
            wait_until(lambda: watch.mission is not None and watch.mission.t > 2.5, 60, "push")
            t_stop = time.monotonic()
            os.kill(car1.pid, signal.SIGSTOP)
            wait_until(
                lambda: watch.mission is not None and watch.mission.finished, 10, "mission end"
            )
            t_fail = time.monotonic() - t_stop
            assert watch.mission is not None
            assert watch.mission.state == "failed" and "car/1" in watch.mission.reason
            assert t_fail < 3.0, f"noticed after {t_fail:.2f} s"
            wait_until(lambda: abs(watch.speeds[0][-1][1]) < 0.02, 2, "car 0 stopped")
        finally:
            if car1.poll() is None:
                os.kill(car1.pid, signal.SIGCONT)


@pytest.mark.slow
def test_carpush_run_serves_a_live_foxglove_view(tmp_path: Path) -> None:
    import re

    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "services.cli", "run", str(CASE1)),
            *("--out", str(tmp_path / "o"), "--foxglove", "0", "--no-record"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
        start_new_session=True,
    )
    assert proc.stdout is not None
    try:
        port = None
        for line in proc.stdout:
            m = re.search(r"live Foxglove view of run\d+j0: ws://127.0.0.1:(\d+)", line)
            if m:
                port = int(m.group(1))
                break
        assert port is not None
        topics: set[str] = set()
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[Subprotocol("foxglove.sdk.v1")]) as ws:
            deadline = time.monotonic() + 60
            while "/scene" not in topics:
                assert time.monotonic() < deadline, f"no scene channel: {sorted(topics)}"
                frame = ws.recv(timeout=60)
                if isinstance(frame, str):
                    topics |= {c["topic"] for c in json.loads(frame).get("channels", [])}
        assert "/car/0/state" in topics
        assert proc.wait(240) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
