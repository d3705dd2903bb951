"""Where a lockstep tick goes: each fleet process's time per tick, phase by phase, from one run.

Starts a fleet the way ``carpush bench`` does (``services.executors.FleetWorker``) with every
service writing its :class:`carpush_common.fleet.tick_profile.TickProfile` (``CARPUSH_TICK_PROFILE``),
runs ``--trials`` trials of the scenario on it and, per trial, the same trial in one process
(``benchmarks/inprocess.py``) for the critical path. Prints, in ms per simulator tick, for the
sim, the coordinator and each car: the work (sim step, mission update, MPPI), the messaging
(encode, seal, put, and on receipt verify in zenoh's thread, the handoff to the link's worker,
decode, handlers), the waits (for the coordinator's ack, the cars' commands, a tick, the states),
and the states' delivery (sim publish to car receipt, per state); then wall and CPU time per tick
of fleet and in process. Phases overlap across threads (verify runs in zenoh's thread while the
main thread waits), so a service's phases do not add up to its wall time.

Usage: python -m benchmarks.bench_tick [--trials 1] [--scenario scenarios/case1.toml]
       [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

from benchmarks.bench_lockstep import _cpu_s, in_process_trial
from carpush_common.fleet.tick_profile import per_tick_ms
from services.executors import FleetSpec, FleetWorker
from services.fleet_link import PROFILE_ENV, PROFILE_PERIOD
from services.launcher import FleetOptions

ROOT = Path(__file__).resolve().parents[1]
ROLES = ("sim", "coordinator", "car-0", "car-1", "car-2", "car-3")


def read_profiles(folder: Path, after: float, timeout: float = 5.0) -> dict[str, dict[str, Any]]:
    """Every service's profile in ``folder`` written after ``after`` (monotonic s), waiting for
    the next write of each at most ``timeout`` s."""
    deadline = time.monotonic() + timeout
    out: dict[str, dict[str, Any]] = {}
    while True:
        for path in folder.glob("*.json"):
            try:
                snap = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                continue  # replaced while read: the next round reads the new one
            if snap.get("written", 0.0) > after:
                out[path.stem] = snap
        present = {p.stem for p in folder.glob("*.json")}
        if (present and present <= set(out)) or time.monotonic() > deadline:
            return out
        time.sleep(PROFILE_PERIOD / 5)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=1)
    p.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "case1.toml")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    rows = []
    with TemporaryDirectory() as tmp:
        folder = Path(tmp) / "profiles"
        folder.mkdir()
        os.environ[PROFILE_ENV] = str(folder)
        spec = FleetSpec(
            name="benchtick",
            scenario_toml=args.scenario.read_text(),
            options=FleetOptions(),
            log_dir=Path(tmp) / "fleet",
        )
        worker = FleetWorker(spec)
        try:
            worker.start(threading.Event())
            assert worker.fleet is not None
            for seed in range(args.trials):
                inproc = in_process_trial(args.scenario, seed, None)
                pids = {name: proc.pid for name, proc in worker.fleet.procs.items()}
                before = read_profiles(folder, time.monotonic())
                cpu0 = {name: _cpu_s(pid) for name, pid in pids.items()}
                outcome = worker.trial(seed, threading.Event(), lambda text: None)
                cpu = {name: _cpu_s(pid) - cpu0[name] for name, pid in pids.items()}
                after = read_profiles(folder, time.monotonic())
                res = outcome.result.to_dict()
                ticks = int(
                    after["sim"]["counts"].get("ticks", 0)
                    - before.get("sim", {}).get("counts", {}).get("ticks", 0)
                )
                phases = {
                    role: per_tick_ms(before.get(role, {}), snap, ticks)
                    for role, snap in sorted(after.items(), key=lambda kv: _order(kv[0]))
                }
                delivery = {}
                for role, snap in after.items():
                    states = snap["counts"].get("states", 0) - before.get(role, {}).get(
                        "counts", {}
                    ).get("states", 0)
                    if states:
                        phases[role].pop("delivery", None)
                        s0 = before.get(role, {}).get("seconds", {}).get("delivery", 0.0)
                        delivery[role] = 1e3 * (snap["seconds"]["delivery"] - s0) / states
                row = {
                    "seed": seed,
                    "ticks": ticks,
                    "fleet_ms_per_tick": 1e3 * res["wall_time_s"] / max(1, ticks),
                    "in_process_ms_per_tick": 1e3 * inproc["wall_s"] / inproc["ticks"],
                    "in_process": {
                        "sim step": inproc["sim_ms_per_tick"],
                        "mission update": inproc["mission_ms_per_tick"],
                        "cars": inproc["car_ms_per_tick"],
                    },
                    "cpu_ms_per_tick": {k: 1e3 * v / max(1, ticks) for k, v in cpu.items()},
                    "phases_ms_per_tick": phases,
                    "delivery_ms_per_state": delivery,
                    "success": res["success"],
                }
                rows.append(row)
                _print(row)
        finally:
            worker.close()
            os.environ.pop(PROFILE_ENV, None)
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": rows}, indent=2) + "\n")
    return 0


def _order(role: str) -> int:
    return ROLES.index(role) if role in ROLES else len(ROLES)


def _print(row: dict[str, Any]) -> None:
    print(
        f"seed {row['seed']}: {row['ticks']} ticks, fleet {row['fleet_ms_per_tick']:.1f} ms per "
        f"tick, in process {row['in_process_ms_per_tick']:.1f} ms (sim step "
        f"{row['in_process']['sim step']:.2f}, mission {row['in_process']['mission update']:.2f}, "
        "cars "
        + ", ".join(f"{c:.2f}" for c in row["in_process"]["cars"])
        + " ms); load "
        + " ".join(f"{v:.2f}" for v in os.getloadavg())
    )
    for role, phases in row["phases_ms_per_tick"].items():
        shown = ", ".join(f"{k} {v:.2f}" for k, v in sorted(phases.items(), key=lambda kv: -kv[1]))
        extra = row["delivery_ms_per_state"].get(role)
        tail = "" if extra is None else f"; delivery {extra:.2f} ms per state"
        print(f"  {role:>12} ms/tick: {shown}{tail}")
    print(
        "  CPU ms/tick: "
        + ", ".join(f"{k} {v:.2f}" for k, v in row["cpu_ms_per_tick"].items())
        + f" (total {sum(row['cpu_ms_per_tick'].values()):.2f})",
        flush=True,
    )


if __name__ == "__main__":
    sys.exit(main())
