"""Fleet benchmark: case 1 with 2 cars over Zenoh on loopback, every service its own process.

Reports, per mode:
- lockstep: simulated seconds per wall second while stepping (sim's own clock, from its first to
  its last step of a trial) and end to end (mission request to "done", planning included);
- real time: control rate (steps per wall second), missed deadlines (a live car's command for
  tick k not there when the sim steps from tick k to k + 1) and periods started late;
- both: state-to-command latency, from the sim publishing a tick's states to the car's command
  for that tick arriving at the sim (one clock, the sim's), median and p99;
- both: wall time from killing car 1 mid-push until car 0 reports under 0.02 m/s for good.

Usage: python benchmarks/bench_fleet.py [--trials N] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
import zenoh

from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from services import transport
from services.launcher import Fleet, FleetOptions
from services.trial import TrialProtocol

ROOT = Path(__file__).resolve().parents[1]

CASE1 = ROOT / "scenarios" / "case1.toml"


def run_mode(realtime: bool, trials: int, logs: Path) -> dict:
    endpoint = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    args = FleetOptions(realtime=realtime)
    scenario = load_scenario(CASE1)
    rows = []
    with zenoh.open(transport.build_config(listen=[endpoint])) as session:
        fleet = Fleet(session, f"bench{int(realtime)}", endpoint, CASE1, scenario, args, logs)
        fleet.start()
        try:
            fleet.wait_ready(threading.Event())
            protocol = TrialProtocol(fleet)
            for seed in range(trials):
                res, _ = protocol.run(seed, threading.Event(), lambda text: None)
                st = fleet.stats()
                if st is None:
                    raise RuntimeError("no sim stats")
                rows.append((res, st))
                print(
                    f"  {'realtime' if realtime else 'lockstep'} seed {seed}: "
                    f"{'ok' if res.success else 'FAILED ' + res.reason}, "
                    f"{st.steps} steps, {st.sim_s:.1f} sim s in {st.wall_s:.2f} wall s, "
                    f"missed {st.missed}, latency p50 {st.latency_p50_ms:.2f} ms "
                    f"p99 {st.latency_p99_ms:.2f} ms",
                    flush=True,
                )
        finally:
            fleet.stop()
    steps = sum(st.steps for _, st in rows)
    sim_s = sum(st.sim_s for _, st in rows)
    wall_s = sum(st.wall_s for _, st in rows)
    e2e_wall = sum(r.wall_time_s for r, _ in rows)
    e2e_sim = sum(r.sim_time_s for r, _ in rows)
    answers = sum(st.on_time + st.missed for _, st in rows)
    missed = sum(st.missed for _, st in rows)
    return {
        "mode": "realtime" if realtime else "lockstep",
        "trials": len(rows),
        "success": sum(r.success for r, _ in rows),
        "steps": steps,
        "sim_per_wall_stepping": sim_s / wall_s if wall_s else None,
        "sim_per_wall_end_to_end": e2e_sim / e2e_wall if e2e_wall else None,
        "control_rate_hz": steps / wall_s if wall_s else None,
        "missed": missed,
        "missed_percent": 100.0 * missed / answers if answers else None,
        "overruns": sum(st.overruns for _, st in rows),
        # per-trial percentiles; the median of medians and the worst p99 across trials
        "latency_p50_ms": float(np.median([st.latency_p50_ms for _, st in rows])),
        "latency_p99_ms": float(max(st.latency_p99_ms for _, st in rows)),
        "latency_max_ms": float(max(st.latency_max_ms for _, st in rows)),
        "mean_error_m": float(np.mean([r.final_error_m for r, _ in rows])),
    }


def kill_to_stop(realtime: bool, logs: Path) -> dict:
    """Kill car 1 mid-push; wall time until car 0's reported speed stays under 0.02 m/s, and
    until the mission reports the failure (seen from the launcher's session)."""
    endpoint = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    args = FleetOptions(realtime=realtime, noise=None)
    scenario = load_scenario(CASE1)
    speeds: list[tuple[float, float]] = []
    status: list[tuple[float, msg.MissionStatus]] = []
    name = f"benchkill{int(realtime)}"
    with zenoh.open(transport.build_config(listen=[endpoint])) as session:
        fleet = Fleet(session, name, endpoint, CASE1, scenario, args, logs)
        subs = [
            session.declare_subscriber(
                keys.car_state(name, 0),
                lambda s: speeds.append(
                    (time.monotonic(), msg.CarState.decode(s.payload.to_bytes()).speed)
                ),
            ),
            session.declare_subscriber(
                keys.mission_status(name),
                lambda s: status.append(
                    (time.monotonic(), msg.MissionStatus.decode(s.payload.to_bytes()))
                ),
            ),
        ]
        fleet.start()
        try:
            fleet.wait_ready(threading.Event())
            reset = fleet.query(keys.sim_reset(name), msg.ResetRequest(seed=0).encode(), 30.0)
            req = msg.MissionRequest(mission="kill", epoch=reset.epoch)  # type: ignore[attr-defined]
            fleet.query(keys.mission(name), req.encode(), 30.0)
            deadline = time.monotonic() + 60
            while not (status and status[-1][1].t > 3.0 and speeds and speeds[-1][1] > 0.2):
                if time.monotonic() > deadline:
                    raise RuntimeError("no push")
                time.sleep(0.01)
            t_kill = time.monotonic()
            fleet.procs["car/1"].kill()
            time.sleep(1.5)
        finally:
            for sub in subs:
                sub.undeclare()
            fleet.stop()
    after = [(t, v) for t, v in speeds if t > t_kill]
    t_stop = next(
        (t for k, (t, _) in enumerate(after) if all(abs(w) < 0.02 for _, w in after[k:])), None
    )
    t_fail = next((t for t, st in status if t > t_kill and st.state == "failed"), None)
    return {
        "mode": "realtime" if realtime else "lockstep",
        "stop_s": None if t_stop is None else t_stop - t_kill,
        "failed_status_s": None if t_fail is None else t_fail - t_kill,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    out = []
    with TemporaryDirectory() as tmp:
        for realtime in (False, True):
            out.append(run_mode(realtime, args.trials, Path(tmp) / f"rt{int(realtime)}"))
    print()
    print("case 1, 2 cars, one process per service, zenoh peer mode on 127.0.0.1")
    for r in out:
        print(
            f"{r['mode']:>9}: {r['success']}/{r['trials']} ok; "
            f"sim/wall {r['sim_per_wall_stepping']:.2f} stepping, "
            f"{r['sim_per_wall_end_to_end']:.2f} end to end; "
            f"rate {r['control_rate_hz']:.2f} Hz; missed {r['missed']} "
            f"({r['missed_percent']:.2f} %), late periods {r['overruns']}; "
            f"state-to-command latency p50 {r['latency_p50_ms']:.2f} ms, "
            f"p99 {r['latency_p99_ms']:.2f} ms, max {r['latency_max_ms']:.2f} ms"
        )
    with TemporaryDirectory() as tmp:
        kills = [kill_to_stop(rt, Path(tmp) / f"kill{int(rt)}") for rt in (True, False)]
    for k in kills:
        stopped, failed = (
            "never" if v is None else f"after {v:.3f} s"
            for v in (k["stop_s"], k["failed_status_s"])
        )
        print(
            f"{k['mode']:>9}: car 1 killed mid-push -> car 0 stopped {stopped}, "
            f"mission reported failed {failed}"
        )
    if args.json is not None:
        args.json.write_text(json.dumps({"modes": out, "kill": kills}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
