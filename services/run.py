"""``carpush run SCENARIO.toml --out DIR``: a full simulated push over Zenoh, on one machine.

Starts the fleet as separate processes (simulator, one MPPI controller per car, coordinator),
all in one process group of their own, connected in peer mode to this launcher's session on
127.0.0.1 (multicast off). For each trial it resets the simulator with the trial's seed (which
perturbs the initial poses and friction), asks the coordinator for the mission, follows the
mission status, and records the driven paths. Writes DIR/result.json and DIR/paths.png; service
logs go to DIR/logs/. Success, failure and Ctrl-C all tear the fleet down (SIGINT, then SIGKILL
for anything still running after a grace period): no stray processes. Should the launcher
itself be killed outright, each service sees its parent gone (``$CARPUSH_PARENT_PID``) and stops.

``--jobs J`` runs J fleets side by side (trials are shared between them); results do not
depend on J: each trial is reset and seeded on its own.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from carpush_common import keys, metrics
from carpush_common import messages as msg
from carpush_common.config import Scenario, SimParams, SuccessTolerance, load_scenario
from carpush_common.errors import CarpushError
from services import transport
from services.recorder import record_fleet
from services.run_credentials import RunCredentials, run_credentials
from services.sim_service import add_world_args, mismatch_from_args, sensing_from_args

DEFAULT_NOISE = {
    "object": "0.01,0.01,0.02",  # m, m, rad
    "car": "0.02,0.01,0.03",
    "mu_ground": 0.1,
    "mu_contact": 0.1,
}
START_TIMEOUT = 90.0  # s for every service to declare its liveliness token
GRACE = 5.0  # s between SIGINT and SIGKILL at teardown
CAR_COLOURS = ("tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink")


class RunError(CarpushError):
    """The run could not go on (a service died, a query got no answer, a timeout)."""


@dataclass
class TrialRecord:
    seed: int
    object_path: list[tuple[float, float, float, float]] = field(default_factory=list)
    car_paths: dict[int, list[tuple[float, float, float]]] = field(default_factory=dict)
    planned_path: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    status: msg.MissionStatus | None = None


class Fleet:
    """One fleet's processes and the launcher's view of them."""

    def __init__(
        self,
        session: zenoh.Session,
        name: str,
        hub: str,
        scenario_path: Path,
        scenario: Scenario,
        args: argparse.Namespace,
        log_dir: Path,
        credentials: RunCredentials | None = None,
    ) -> None:
        self.session = session
        self.credentials = credentials
        self.name = name
        self.hub = hub
        self.scenario_path = scenario_path
        self.scenario = scenario
        self.n = scenario.robots.count
        self.args = args
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.pgid: int | None = None
        self._files: list[Any] = []
        self._cv = threading.Condition()
        self._record: TrialRecord | None = None
        self._status: msg.MissionStatus | None = None
        self.watch = transport.LivelinessWatch(session, name)
        self._subs = [
            # the driven paths and the final pose are scored on the simulator's exact states
            session.declare_subscriber(keys.sim_truth_object(name), self._on_object),
            session.declare_subscriber(keys.sim_truth_car_all(name), self._on_car),
            session.declare_subscriber(keys.mission_status(name), self._on_status),
        ]

    # ---------------------------------------------------------------------------------------
    # processes

    def _command(self, service: str) -> list[str]:
        a = self.args
        common = ["--fleet", self.name, "--connect", self.hub]
        if self.credentials is not None:  # this run's own password: strangers cannot join
            common += self.credentials.args()
        if getattr(a, "router", None):
            common += ["--mode", "client"]
        if getattr(a, "zenoh_config", None):
            common += ["--zenoh-config", str(Path(a.zenoh_config).resolve())]
        scen = str(self.scenario_path)
        if service == "sim":
            cmd = [sys.executable, "-m", "services.sim_service", scen, *common]
            if a.realtime:
                cmd.append("--realtime")
            if not a.no_noise:
                cmd += [
                    "--noise-object",
                    DEFAULT_NOISE["object"],
                    "--noise-car",
                    DEFAULT_NOISE["car"],
                    "--noise-mu-ground",
                    str(DEFAULT_NOISE["mu_ground"]),
                    "--noise-mu-contact",
                    str(DEFAULT_NOISE["mu_contact"]),
                ]
            cmd += world_args(a)
            if a.video and self.log_dir.name == "job0":
                cmd += ["--video", str(self.log_dir.parent.parent / "video.mp4")]
            return cmd
        if service == "coordinator":
            cmd = [sys.executable, "-m", "services.coordinator", scen, *common]
            if a.feedback:
                cmd.append("--feedback")
            if a.realtime:
                cmd += ["--lead-time", "0.1"]
            return cmd
        car = int(service.split("/")[1])
        cmd = [sys.executable, "-m", "services.car_service", scen, "--id", str(car), *common]
        cmd += sensing_args(a)
        if a.samples is not None:
            cmd += ["--samples", str(a.samples)]
        return cmd

    def start(self) -> None:
        env = dict(
            os.environ,
            OMP_NUM_THREADS="1",
            MKL_NUM_THREADS="1",
            PYTHONUNBUFFERED="1",
            **{transport.PARENT_ENV: str(os.getpid())},
        )
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for service in ["sim", *transport.car_services(self.n), "coordinator"]:
            f = open(self.log_dir / f"{service.replace('/', '')}.log", "wb")  # noqa: SIM115
            self._files.append(f)
            # fork+exec in C (no Python runs in the child before exec), safe with zenoh open
            p = subprocess.Popen(
                self._command(service),
                stdout=f,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                process_group=0 if self.pgid is None else self.pgid,
            )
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
                    f"log: {self.log_dir / (service.replace('/', '') + '.log')}\n"
                    + self.log_tail(service)
                )

    def log_tail(self, service: str, lines: int = 15) -> str:
        path = self.log_dir / f"{service.replace('/', '')}.log"
        try:
            text = path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + t for t in text[-lines:])

    def stop(self) -> None:
        """SIGINT to the group, then SIGKILL after the grace period; reaps every child."""
        if self.pgid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.pgid, signal.SIGINT)
        deadline = time.monotonic() + GRACE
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
        for s in self._subs:
            s.undeclare()
        self.watch.close()

    # ---------------------------------------------------------------------------------------
    # recording

    def _on_object(self, sample: zenoh.Sample) -> None:
        try:
            m = msg.ObjectState.decode(sample.payload.to_bytes())
        except CarpushError:
            return
        with self._cv:
            rec = self._record
            if rec is not None and (not rec.object_path or rec.object_path[-1][0] < m.t):
                rec.object_path.append((m.t, *m.pose))

    def _on_car(self, sample: zenoh.Sample) -> None:
        try:
            m = msg.CarState.decode(sample.payload.to_bytes())
        except CarpushError:
            return
        with self._cv:
            rec = self._record
            if rec is not None:
                rec.car_paths.setdefault(m.car, []).append(m.pose)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            m = msg.MissionStatus.decode(sample.payload.to_bytes())
        except CarpushError:
            return
        with self._cv:
            self._status = m
            if self._record is not None and len(m.planned_path):
                self._record.planned_path = m.planned_path
            self._cv.notify_all()

    # ---------------------------------------------------------------------------------------
    # one trial

    def _query(self, key: str, payload: bytes, timeout: float) -> msg.Message:
        replies = list(self.session.get(key, payload=payload, timeout=timeout))
        for r in replies:
            if r.ok is not None:
                return msg.decode_any(r.ok.payload.to_bytes())
        raise RunError(f"fleet {self.name}: no answer on {key} within {timeout} s")

    def stats(self) -> msg.SimStats | None:
        try:
            m = self._query(keys.sim_stats(self.name), b"", 5.0)
        except CarpushError:
            return None
        return m if isinstance(m, msg.SimStats) else None

    def trial(
        self, seed: int, stop: threading.Event, progress: Any
    ) -> tuple[dict[str, Any], TrialRecord]:
        a = self.args
        reply = self._query(keys.sim_reset(self.name), msg.ResetRequest(seed=seed).encode(), 30.0)
        if not isinstance(reply, msg.ClockTick):
            reason = reply.reason if isinstance(reply, msg.Ack) else type(reply).__name__
            raise RunError(f"fleet {self.name}: reset refused: {reason}")
        rec = TrialRecord(seed)
        mission_id = f"trial-{seed}"
        with self._cv:
            self._record = rec
            self._status = None
        wall0 = time.monotonic()
        req = msg.MissionRequest(
            mission=mission_id, feedback=a.feedback, seed=seed, epoch=reply.epoch
        )
        st = self._query(keys.mission(self.name), req.encode(), 60.0)
        if not isinstance(st, msg.MissionStatus):
            raise RunError(f"fleet {self.name}: mission reply was a {type(st).__name__}")
        if len(st.planned_path):
            rec.planned_path = st.planned_path
        if st.state == "failed":
            final = st
        else:
            planned_len = _path_length(rec.planned_path)
            car = self.scenario.robots.car
            sim_budget = planned_len / car.push_speed + 60.0
            wall_budget = (1.5 if a.realtime else 1.0) * sim_budget + 60.0
            final = self._follow(mission_id, wall0 + wall_budget, stop, progress)
        wall = time.monotonic() - wall0
        with self._cv:
            self._record = None
        rec.status = final
        stats = self.stats()
        tolerance = SuccessTolerance(
            getattr(a, "success_tolerance", SuccessTolerance().position),
            getattr(a, "success_heading_tolerance", SuccessTolerance().heading),
        )
        return _trial_result(self.scenario, seed, final, rec, wall, stats, tolerance), rec

    def _follow(
        self, mission_id: str, deadline: float, stop: threading.Event, progress: Any
    ) -> msg.MissionStatus:
        last = ""
        while True:
            if stop.is_set():
                raise RunError("interrupted")
            self.check_alive()
            with self._cv:
                self._cv.wait(0.2)
                st = self._status
            if st is not None and st.mission == mission_id:
                line = f"{st.state} segment {st.segment + 1}/{st.n_segments}"
                if line != last:
                    progress(f"{line} at t = {st.t:.1f} s")
                    last = line
                if st.finished:
                    return st
            if time.monotonic() > deadline:
                raise RunError(f"fleet {self.name}: mission {mission_id} did not finish in time")


def sensing_args(a: argparse.Namespace) -> list[str]:
    """The ``--sensing`` flags of ``carpush run`` for the simulator and the cars."""
    out: list[str] = []
    sensing = getattr(a, "sensing", None)
    latency = getattr(a, "sensing_latency", None)
    if sensing is not None:
        out += ["--sensing", sensing]
    if latency is not None:
        out += ["--sensing-latency", str(latency)]
    return out


def world_args(a: argparse.Namespace) -> list[str]:
    """The simulator's flags for the sensing and model-mismatch options of ``carpush run``."""
    out = sensing_args(a)
    for flag, name in (
        ("--mass-scale", "mass_scale"),
        ("--mu-ground-scale", "mu_ground_scale"),
        ("--mu-contact-scale", "mu_contact_scale"),
    ):
        value = getattr(a, name, 1.0)
        if value != 1.0:
            out += [flag, str(value)]
    if getattr(a, "speed_scale", ""):
        out += ["--speed-scale", a.speed_scale]
    return out


def _path_length(poses: np.ndarray | Sequence[Sequence[float]]) -> float:
    p = np.asarray(poses, dtype=float)
    if len(p) < 2:
        return 0.0
    return float(np.sum(np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1]))))


def _trial_result(
    scenario: Scenario,
    seed: int,
    st: msg.MissionStatus,
    rec: TrialRecord,
    wall: float,
    stats: msg.SimStats | None,
    tolerance: SuccessTolerance,
) -> dict[str, Any]:
    goal = scenario.object.goal
    # the exact object pose at the tick the mission ended (the status carries the measured one)
    truth = [p for p in rec.object_path if p[0] <= st.t + 1e-9]
    final = truth[-1][1:] if truth else st.object_pose
    score = metrics.score_trial(final, goal, st.state == "done", tolerance)
    err = score.error
    driven = np.array([p[1:] for p in rec.object_path]) if rec.object_path else np.zeros((0, 3))
    out: dict[str, Any] = {
        "seed": seed,
        "success": score.success,
        "reason": st.reason,
        "final_object_pose": [float(v) for v in final],
        "final_error_m": err.distance_m,
        "lateral_error_m": err.lateral_m,
        "heading_error_rad": err.heading_rad,
        "path_length_m": _path_length(driven[:, :2]) if len(driven) else 0.0,
        "sim_time_s": st.t,
        "wall_time_s": wall,
        "mission_finished": score.finished,
        "scored_on": "truth" if truth else "measured",
        "measured_final_object_pose": [float(v) for v in st.object_pose],
        "longitudinal_error_m": err.along_m,
        "planned_path_length_m": _path_length(rec.planned_path),
        "segments": st.n_segments,
        "replans": st.replans,
        "decode_errors": st.decode_errors,
    }
    if stats is not None:
        out["sim_stats"] = {
            "steps": stats.steps,
            "speed_sim_per_wall": stats.sim_s / stats.wall_s if stats.wall_s > 0 else None,
            "missed_commands": stats.missed,
            "on_time_commands": stats.on_time,
            "stale_car_steps": stats.stale_steps,
            "latency_p50_ms": stats.latency_p50_ms,
            "latency_p99_ms": stats.latency_p99_ms,
            "overruns": stats.overruns,
            "mu_ground": stats.mu_ground,
        }
    return out


def summarise(
    trials: list[dict[str, Any]], tolerance: SuccessTolerance | None = None
) -> dict[str, Any]:
    tol = SuccessTolerance() if tolerance is None else tolerance
    outcomes = [
        metrics.TrialOutcome(
            metrics.GoalError(
                t["longitudinal_error_m"],
                t["lateral_error_m"],
                t["heading_error_rad"],
                t["final_error_m"],
            ),
            t["mission_finished"],
            t["success"],
        )
        for t in trials
    ]
    signed = metrics.summarise(outcomes, tol).to_dict()
    n = len(trials)
    if n == 0:
        return {
            "success_rate": 0.0,
            "mean_error_m": None,
            "std_error_m": None,
            "mean_lateral_error_m": None,
            "mean_path_length_m": None,
            "trials": 0,
            **signed,
        }
    err = np.array([t["final_error_m"] for t in trials])
    lat = np.array([t["lateral_error_m"] for t in trials])
    length = np.array([t["path_length_m"] for t in trials])
    sem = float(err.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0
    lat_sem = float(lat.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0
    return {
        "success_rate": float(np.mean([t["success"] for t in trials])),
        "mean_error_m": float(err.mean()),
        "std_error_m": sem,
        "mean_lateral_error_m": float(lat.mean()),
        "mean_path_length_m": float(length.mean()),
        "trials": n,
        "std_lateral_error_m": lat_sem,
        "mean_abs_heading_error_rad": float(np.mean([abs(t["heading_error_rad"]) for t in trials])),
        "mean_planned_path_length_m": float(np.mean([t["planned_path_length_m"] for t in trials])),
        **signed,
    }


def save_paths(folder: Path, records: list[TrialRecord]) -> None:
    """DIR/paths/seed-<s>.npz per trial: ``object`` (K, 4) rows (t, x, y, theta), ``planned``
    (M, 3), ``car<i>`` (K, 3) rear-axle poses."""
    folder.mkdir(parents=True, exist_ok=True)
    for rec in records:
        arrays = {
            "object": np.array(rec.object_path, dtype=float).reshape(-1, 4),
            "planned": np.asarray(rec.planned_path, dtype=float).reshape(-1, 3),
        }
        for car, path in rec.car_paths.items():
            arrays[f"car{car}"] = np.array(path, dtype=float).reshape(-1, 3)
        np.savez_compressed(folder / f"seed-{rec.seed}.npz", **arrays)  # type: ignore[arg-type]


def draw_figure(scenario: Scenario, records: list[TrialRecord], path: Path) -> None:
    from matplotlib.patches import Polygon

    from services.figures import draw_arena, object_polygon, plt

    fig, ax = plt.subplots(figsize=(8, 6))
    draw_arena(ax, scenario)
    for pose, colour in ((scenario.object.start, "tab:blue"), (scenario.object.goal, "tab:green")):
        poly = object_polygon(scenario, pose)
        ax.add_patch(Polygon(poly, fill=False, edgecolor=colour, lw=2))
    planned_done = False
    for k, rec in enumerate(records):
        alpha = 1.0 if k == 0 else 0.35
        if len(rec.planned_path) and not planned_done:
            pp = rec.planned_path
            ax.plot(pp[:, 0], pp[:, 1], "k--", lw=1.5, label="planned object path")
            planned_done = True
        if rec.object_path:
            op = np.array(rec.object_path)
            ax.plot(
                op[:, 1],
                op[:, 2],
                color="tab:red",
                lw=1.2,
                alpha=alpha,
                label="driven object path" if k == 0 else None,
            )
        for car, cp in sorted(rec.car_paths.items()):
            c = np.array(cp)
            ax.plot(
                c[:, 0],
                c[:, 1],
                lw=0.8,
                alpha=0.6 * alpha,
                color=CAR_COLOURS[car % len(CAR_COLOURS)],
                label=f"car {car}" if k == 0 else None,
            )
    ax.set_title(f"{scenario.name}: planned and driven paths ({len(records)} trials)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="carpush run", description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario", type=Path)
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--trials", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0, help="first trial's seed")
    parser.add_argument("--jobs", type=int, default=1, help="fleets run side by side")
    parser.add_argument("--realtime", action="store_true", help="real-time mode (20 Hz)")
    parser.add_argument(
        "--video", action="store_true", help="render the first trial to DIR/video.mp4 (slower)"
    )
    parser.add_argument("--feedback", action="store_true", help="close the loop on the object")
    parser.add_argument("--no-noise", action="store_true", help="no trial perturbations")
    parser.add_argument("--samples", type=int, default=None, help="MPPI samples per car")
    parser.add_argument(
        "--router",
        default=None,
        metavar="ENDPOINT",
        help="connect everything in client mode to this router (carpush router) instead of "
        "the launcher's own peer endpoint",
    )
    parser.add_argument(
        "--zenoh-config", type=Path, default=None, help="json5 zenoh settings for every process"
    )
    parser.add_argument(
        "--no-record",
        action="store_true",
        help="do not record the fleet's traffic to DIR/run*.mcap",
    )
    parser.add_argument(
        "--success-tolerance",
        type=float,
        default=SuccessTolerance().position,
        metavar="M",
        help="a trial succeeds when its mission finished with the object this close to the goal",
    )
    parser.add_argument(
        "--success-heading-tolerance",
        type=float,
        default=SuccessTolerance().heading,
        metavar="RAD",
        help="... and its heading this close to the goal's",
    )
    add_world_args(parser)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.trials < 1 or args.jobs < 1:
        print("carpush run: --trials and --jobs must be >= 1", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario)
        tolerance = SuccessTolerance(args.success_tolerance, args.success_heading_tolerance)
        sensing = sensing_from_args(args, scenario)
        mismatch = mismatch_from_args(args)
        SimParams(**mismatch)  # validates the factors before the fleet starts
    except CarpushError as err:
        print(f"carpush run: {err}", file=sys.stderr)
        return 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    interrupted = {"flag": False}

    def on_signal(signum: int, frame: Any) -> None:
        interrupted["flag"] = True
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    print_lock = threading.Lock()

    def say(text: str) -> None:
        if not args.quiet:
            with print_lock:
                print(text, flush=True)

    seeds = [args.seed + i for i in range(args.trials)]
    jobs = min(args.jobs, len(seeds))
    results: dict[int, dict[str, Any]] = {}
    records: dict[int, TrialRecord] = {}
    errors: list[str] = []
    # a peer fleet of our own gets a fresh credential (with --router the router's config rules)
    run_creds = contextlib.ExitStack()
    creds = None if args.router else run_creds.enter_context(run_credentials())
    try:
        if args.router:
            hub = args.router
            cfg = transport.build_config("client", [hub], (), args.zenoh_config)
        else:
            hub = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
            cfg = transport.build_config(
                "peer", (), [hub], args.zenoh_config, creds.credentials if creds else None
            )
    except CarpushError as err:
        run_creds.close()
        print(f"carpush run: {err}", file=sys.stderr)
        return 2
    t_start = time.monotonic()
    fleets: list[Fleet] = []
    with run_creds, zenoh.open(cfg) as session, contextlib.ExitStack() as recordings:
        try:
            for j in range(jobs):
                fleet = Fleet(
                    session,
                    f"run{os.getpid()}j{j}",
                    hub,
                    args.scenario.resolve(),
                    scenario,
                    args,
                    out / "logs" / f"job{j}",
                    creds,
                )
                fleets.append(fleet)
                if not args.no_record:
                    mcap_path = out / ("run.mcap" if jobs == 1 else f"run-job{j}.mcap")
                    meta = {"scenario": scenario.name, "scenario_toml": args.scenario.read_text()}
                    recordings.enter_context(record_fleet(session, fleet.name, mcap_path, meta))
                fleet.start()
            say(
                f"starting {jobs} fleet(s) of {scenario.robots.count} cars for {scenario.name} "
                f"({'real time' if args.realtime else 'lockstep'}, "
                f"{'feedback' if args.feedback else 'open loop'})"
            )
            for f in fleets:
                f.wait_ready(stop)
            say(f"fleet ready after {time.monotonic() - t_start:.1f} s")
            queue_lock = threading.Lock()
            pending = list(seeds)

            def worker(fleet: Fleet) -> None:
                while not stop.is_set():
                    with queue_lock:
                        if not pending:
                            return
                        seed = pending.pop(0)
                    k = seeds.index(seed) + 1

                    def progress(text: str, seed: int = seed, k: int = k) -> None:
                        say(f"  trial {k}/{len(seeds)} (seed {seed}): {text}")

                    try:
                        res, rec = fleet.trial(seed, stop, progress)
                    except Exception as err:
                        # anything unexpected fails the run too (a dead worker would let it end 0)
                        if not stop.is_set():
                            known = isinstance(err, CarpushError)
                            errors.append(str(err) if known else f"{type(err).__name__}: {err}")
                            stop.set()
                        return
                    results[seed] = res
                    records[seed] = rec
                    if res["success"]:
                        verdict = "success"
                    elif res["mission_finished"]:
                        verdict = "MISSED the goal tolerance"
                    else:
                        verdict = "FAILED " + res["reason"]
                    say(
                        f"  trial {k}/{len(seeds)} (seed {seed}): {verdict}, "
                        f"error {res['final_error_m']:.3f} m, along "
                        f"{res['longitudinal_error_m']:+.3f} m, lateral {res['lateral_error_m']:+.3f} m, "
                        f"{res['sim_time_s']:.1f} sim s in {res['wall_time_s']:.1f} wall s"
                    )

            threads = [threading.Thread(target=worker, args=(f,), daemon=True) for f in fleets]
            for t in threads:
                t.start()
            while any(t.is_alive() for t in threads):
                for t in threads:
                    t.join(0.2)
        except CarpushError as err:
            errors.append(str(err))
        finally:
            for f in fleets:
                f.stop()
    for s, h in old.items():
        signal.signal(s, h)
    trials = [results[s] for s in seeds if s in results]
    result = {
        "scenario": scenario.name,
        "mode": "realtime" if args.realtime else "lockstep",
        "feedback": bool(args.feedback),
        "trials": trials,
        "summary": summarise(trials, tolerance),
        "complete": len(trials) == len(seeds),
        "interrupted": interrupted["flag"],
        "errors": errors,
        "noise": None if args.no_noise else DEFAULT_NOISE,
        "jobs": jobs,
        "wall_time_s": time.monotonic() - t_start,
        "sensing": dataclasses.asdict(sensing),
        "mismatch": {k: list(v) if isinstance(v, tuple) else v for k, v in mismatch.items()},
        "success_tolerance": {"position_m": tolerance.position, "heading_rad": tolerance.heading},
    }
    (out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    save_paths(out / "paths", [records[s] for s in seeds if s in records])
    if trials:
        draw_figure(scenario, [records[s] for s in seeds if s in records], out / "paths.png")
    summ = result["summary"]
    if trials:
        say(
            f"{len(trials)} trial(s): success rate {summ['success_rate']:.2f} (within "
            f"{tolerance.position} m, {tolerance.heading} rad; missions finished "
            f"{summ['mission_finished_rate']:.2f}); signed errors along "
            f"{summ['mean_along_error_m']:+.4f} m (s.e. {summ['sem_along_error_m']:.4f}), lateral "
            f"{summ['mean_lateral_error_m']:+.4f} m (s.e. {summ['sem_lateral_error_m']:.4f}), "
            f"heading {summ['mean_heading_error_rad']:+.4f} rad; distance "
            f"{summ['mean_error_m']:.4f} m; wrote {out / 'result.json'}"
        )
    for e in errors:
        print(f"carpush run: {e}", file=sys.stderr)
    if interrupted["flag"]:
        return 130
    if errors or not result["complete"]:
        return 1
    return 0 if all(t["success"] for t in trials) else 3


if __name__ == "__main__":
    sys.exit(main())
