"""Lockstep fleet against the same trial in one process: what the fleet's messaging costs.

For each seed, one after the other on the same machine state:
- in process: the simulator (carpush_common.sim), the coordinator's mission state machine
  (carpush_common.mission.legs.Mission, CL-CBS repositioning included) and every car's controller
  exactly as the car service runs it (``carpush_common.control.car_agent.CarAgent`` with a live lease
  around the MPPI controller), stepped in one loop, no zenoh, exact poses;
- the fleet: the same trial on a running fleet (separate processes, zenoh on 127.0.0.1),
  the way ``carpush run`` and ``carpush bench`` run it (the fleet is started once, before the
  first seed, and kept).

Prints, per seed and as medians: sim seconds per wall second of each, their ratio (target:
fleet >= 60 % of in process), the wall time per tick and the fleet's per-tick overhead (its
wall time per tick minus its critical path: sim step + mission update + the slowest car, timed
in process), and both trials' final errors (the same seed: they agree closely, though the fleet's
simulator measures poses through its sensor model, motion capture by default, and the cars filter
them, where the in-process loop uses the exact poses).

Usage: python benchmarks/bench_lockstep.py [--trials 3] [--scenario scenarios/case1.toml]
       [--samples K] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import threading
import time
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

from benchmarks import inprocess
from carpush_common.config import load_scenario
from carpush_common.control.params import MppiParams
from services.executors import FleetSpec, FleetWorker
from services.launcher import FleetOptions

ROOT = Path(__file__).resolve().parents[1]


def _cpu_s(pid: int) -> float:
    """User plus system CPU time (s) process ``pid`` has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def in_process_trial(scenario_path: Path, seed: int, samples: int | None) -> dict[str, Any]:
    """One lockstep trial in this process; sim time, wall time (reset to done), ticks, error."""
    mppi = MppiParams() if samples is None else MppiParams(num_samples=samples)
    r = inprocess.run_trial(scenario_path, seed, mppi=mppi)
    if not r.mission.finished:
        raise RuntimeError("in-process trial did not finish")
    goal = load_scenario(scenario_path).object.goal
    final = r.final_object_pose
    return {
        "sim_s": r.sim_s,
        "wall_s": r.wall_s,
        "ticks": r.ticks,
        "error_m": math.hypot(final[0] - goal[0], final[1] - goal[1]),
        "state": r.mission.state,
        # the fleet runs the cars side by side: its least possible wall time per tick
        "critical_path_ms_per_tick": 1e3
        * (r.stepping_s + r.planning_s + float(r.control_s.max()))
        / r.ticks,
        "sim_ms_per_tick": 1e3 * r.stepping_s / r.ticks,
        "mission_ms_per_tick": 1e3 * r.planning_s / r.ticks,
        "car_ms_per_tick": [1e3 * c / r.ticks for c in r.control_s],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "case1.toml")
    p.add_argument("--samples", type=int, default=None, help="MPPI samples per car")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    rows = []
    with TemporaryDirectory() as tmp:
        spec = FleetSpec(
            name="benchlockstep",
            scenario_toml=args.scenario.read_text(),
            options=FleetOptions(samples=args.samples),
            log_dir=Path(tmp) / "fleet",
        )
        worker = FleetWorker(spec)
        t0 = time.monotonic()
        try:
            worker.start(threading.Event())
            print(f"fleet started in {time.monotonic() - t0:.1f} s", flush=True)
            for seed in range(args.trials):
                inproc = in_process_trial(args.scenario, seed, args.samples)
                assert worker.fleet is not None
                pids = {name: p.pid for name, p in worker.fleet.procs.items()}
                pids["launcher"] = os.getpid()
                cpu0 = {name: _cpu_s(pid) for name, pid in pids.items()}
                outcome = worker.trial(seed, threading.Event(), lambda text: None)
                cpu = {name: _cpu_s(pid) - cpu0[name] for name, pid in pids.items()}
                res = outcome.result.to_dict()
                ticks = res["sim_stats"]["steps"] if "sim_stats" in res else inproc["ticks"]
                fleet = {
                    "sim_s": res["sim_time_s"],
                    "wall_s": res["wall_time_s"],
                    "ticks": ticks,
                    "error_m": res["final_error_m"],
                    "state": "done" if res["success"] else res["reason"],
                }
                row = {
                    "seed": seed,
                    "in_process": inproc,
                    "fleet": fleet,
                    "ratio": (fleet["sim_s"] / fleet["wall_s"])
                    / (inproc["sim_s"] / inproc["wall_s"]),
                    "in_process_ms_per_tick": 1e3 * inproc["wall_s"] / inproc["ticks"],
                    "fleet_ms_per_tick": 1e3 * fleet["wall_s"] / max(1, fleet["ticks"]),
                }
                row["messaging_ms_per_tick"] = (
                    row["fleet_ms_per_tick"] - inproc["critical_path_ms_per_tick"]
                )
                # CPU each fleet process spent per tick (computing and messaging), and in total
                row["fleet_cpu_ms_per_tick"] = {
                    k: 1e3 * v / max(1, fleet["ticks"]) for k, v in cpu.items()
                }
                row["in_process_cpu_ms_per_tick"] = 1e3 * inproc["wall_s"] / inproc["ticks"]
                rows.append(row)
                print(
                    f"seed {seed}: in process {inproc['sim_s'] / inproc['wall_s']:.2f} sim s/wall s "
                    f"({row['in_process_ms_per_tick']:.1f} ms/tick, error {inproc['error_m']:.4f} m,"
                    f" {inproc['state']}); fleet {fleet['sim_s'] / fleet['wall_s']:.2f} "
                    f"({row['fleet_ms_per_tick']:.1f} ms/tick, error {fleet['error_m']:.4f} m, "
                    f"{fleet['state']}); fleet/in process {row['ratio']:.2f}; in process per tick: "
                    f"sim {inproc['sim_ms_per_tick']:.1f} ms, mission "
                    f"{inproc['mission_ms_per_tick']:.1f} ms, cars "
                    + ", ".join(f"{c:.1f}" for c in inproc["car_ms_per_tick"])
                    + f" ms; fleet messaging {row['messaging_ms_per_tick']:+.1f} ms per tick; fleet CPU "
                    "per tick: "
                    + ", ".join(f"{k} {v:.1f}" for k, v in row["fleet_cpu_ms_per_tick"].items())
                    + f" ms (total {sum(row['fleet_cpu_ms_per_tick'].values()):.1f})",
                    flush=True,
                )
        finally:
            worker.close()
    med = statistics.median
    summary = {
        "scenario": str(args.scenario.name),
        "trials": len(rows),
        "median_ratio_fleet_over_in_process": med(r["ratio"] for r in rows),
        "median_in_process_ms_per_tick": med(r["in_process_ms_per_tick"] for r in rows),
        "median_fleet_ms_per_tick": med(r["fleet_ms_per_tick"] for r in rows),
    }
    summary["median_messaging_ms_per_tick"] = med(r["messaging_ms_per_tick"] for r in rows)
    summary["median_fleet_cpu_ms_per_tick"] = med(
        sum(r["fleet_cpu_ms_per_tick"].values()) for r in rows
    )
    print(
        f"median over {len(rows)} trials: fleet at {100 * summary['median_ratio_fleet_over_in_process']:.0f} % "
        f"of the in-process speed; {summary['median_fleet_ms_per_tick']:.1f} ms per tick against "
        f"{summary['median_in_process_ms_per_tick']:.1f} ms; the fleet's messaging costs "
        f"{summary['median_messaging_ms_per_tick']:+.1f} ms per tick beyond its critical path "
        "(sim step + mission update + the slowest car, the cars running side by side); "
        f"the fleet's processes use {summary['median_fleet_cpu_ms_per_tick']:.1f} ms of CPU per "
        f"tick against {summary['median_in_process_ms_per_tick']:.1f} ms in one process"
    )
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": rows, "summary": summary}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
