"""The robustness table: accuracy of the paper's cases, open loop and with feedback, under
sensing noise and latency, model mismatch and a slow car.

    python benchmarks/robustness.py --out runs/robustness [--cases 1,2,3,4] [--trials 20]
        [--conditions mocap,vision,...] [--modes open,feedback] [--jobs J] [--table-only]

Every cell is one ``carpush run SCENARIO --trials N --seed 0 [--feedback] FLAGS`` (lockstep, the
default trial noise) into ``OUT/case<k>-<mode>-<condition>/``; a cell whose result.json already
holds the trials asked for is skipped, so an interrupted table resumes; a cell where the fleet
itself failed (a service's liveliness lease lost on an overloaded machine, then every later
mission refused) runs again, twice at most, and is left out of the table if it fails again. Conditions (the flags
``carpush run`` gets):

| condition | flags |
| --- | --- |
| ideal | ``--sensing ideal`` (the simulator's exact poses at once: the loop before sensing existed) |
| mocap | ``--sensing mocap`` (the default: 1 mm, 0.005 rad, 10 ms, 100 Hz, 1 % lost) |
| vision | ``--sensing vision`` (2 cm, 0.03 rad, 50 ms, 30 Hz, 5 % lost) |
| lat0, lat50, lat100 | ``--sensing mocap --sensing-latency 0 / 0.05 / 0.1`` |
| mismatch | ``--mass-scale 1.3 --mu-ground-scale 1.3 --mu-contact-scale 0.7`` (each 30 % off what the planner assumed, the harmful way) |
| slowcar | ``--speed-scale 0.8`` (car 0 drives 80 % of the speed it is commanded) |

Every cell runs with the fleet's safety margins widened (``$CARPUSH_SAFETY``, default
``SAFETY_MARGINS``: a 2 s lease in lockstep): lockstep results do not depend on wall time, and on a machine
loaded far beyond its cores the default 0.8 s lockstep lease lapses and stops the fleet (a trial so
stopped, like any failure of the fleet itself, makes the cell run again).

Writes OUT/table.md (and prints it): per cell the signed errors of the final object pose in the
goal frame (along, lateral: mean +/- standard error; heading: mean), the success rate within the
success tolerance (0.05 m, 0.1 rad) and the rate of finished missions. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from carpush_common.mission.metrics import mean_and_sem

ROOT = Path(__file__).resolve().parents[1]
RETRIES = 2  # runs of a cell again after a failure of the fleet itself
CONDITIONS: dict[str, list[str]] = {
    "ideal": ["--sensing", "ideal"],
    "mocap": ["--sensing", "mocap"],
    "vision": ["--sensing", "vision"],
    "lat0": ["--sensing", "mocap", "--sensing-latency", "0"],
    "lat50": ["--sensing", "mocap", "--sensing-latency", "0.05"],
    "lat100": ["--sensing", "mocap", "--sensing-latency", "0.1"],
    "mismatch": ["--mass-scale", "1.3", "--mu-ground-scale", "1.3", "--mu-contact-scale", "0.7"],
    "slowcar": ["--speed-scale", "0.8"],
}
LABELS = {
    "ideal": "exact poses, no delay",
    "mocap": "motion capture (default)",
    "vision": "vision / particle filter",
    "lat0": "mocap, 0 ms",
    "lat50": "mocap, 50 ms",
    "lat100": "mocap, 100 ms",
    "mismatch": "mass, mu_ground x1.3, mu_contact x0.7",
    "slowcar": "car 0 20 % slower",
}
PAPER = {1: (0.004, 0.0016), 2: (-0.057, 0.009), 3: (0.129, 0.0045), 4: (-0.086, 0.0039)}


def cell_dir(out: Path, case: int, mode: str, condition: str) -> Path:
    return out / f"case{case}-{mode}-{condition}"


# a trial that failed for the fleet's own sake (a service's liveliness lease lost on a machine
# too loaded to keep it, then every later mission refused), not the push's: the cell runs again
INFRASTRUCTURE = re.compile(
    r"missing services|_lost:|no state from the simulator|busy with|lease lapsed|no answer on"
)
# a lockstep trial's outcome does not depend on wall time; the fleet's safety margins (wall time)
# only decide whether a process starved on a loaded machine stops the fleet: wider ones, unless
# $CARPUSH_SAFETY says otherwise (docs/safety.md)
SAFETY_MARGINS = "lease_timeout_lockstep=2.0,lost_after_lockstep=2.0"


def infrastructure_failures(result: dict[str, Any]) -> int:
    return sum(bool(INFRASTRUCTURE.search(t.get("reason", ""))) for t in result.get("trials", []))


def done(folder: Path, trials: int) -> bool:
    try:
        result = json.loads((folder / "result.json").read_text())
    except (OSError, ValueError):
        return False
    return (
        bool(result.get("complete"))
        and len(result.get("trials", [])) >= trials
        and infrastructure_failures(result) == 0
    )


def run_cell(
    out: Path, case: int, mode: str, condition: str, trials: int, jobs: int, log: Any
) -> int:
    folder = cell_dir(out, case, mode, condition)
    cmd = [
        sys.executable,
        "-m",
        "services.cli",
        "run",
        str(ROOT / "scenarios" / f"case{case}.toml"),
        "--out",
        str(folder),
        "--trials",
        str(trials),
        "--seed",
        "0",
        "--jobs",
        str(jobs),
        "--no-record",
        "--quiet",
        *CONDITIONS[condition],
    ]
    if mode == "feedback":
        cmd.append("--feedback")
    env = dict(os.environ)
    env.setdefault("CARPUSH_SAFETY", SAFETY_MARGINS)
    proc = subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, check=False, env=env)
    return proc.returncode


def _pm(mean: float | None, sem: float | None, scale: float = 100.0) -> str:
    if mean is None:
        return "-"
    if sem is None:  # one trial: no standard error
        return f"{mean * scale:+.2f}"
    return f"{mean * scale:+.2f} ± {sem * scale:.2f}"


def table(out: Path, cases: list[int], modes: list[str], conditions: list[str]) -> str:
    lines = [
        "Signed errors of the final object pose in the goal frame, cm (mean ± standard error over "
        "the missions that finished); heading in mrad; success within 5 cm and 0.1 rad (over all "
        "trials); finished: missions that ended 'done'. Paper (lateral, Table I): "
        + ", ".join(f"case {c} {m * 100:+.1f} ± {s * 100:.2f}" for c, (m, s) in PAPER.items())
        + ".",
        "",
        "| case | condition | mode | trials | along (cm) | lateral (cm) | heading (mrad) "
        "| success | finished |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for case in cases:
        for condition in conditions:
            for mode in modes:
                path = cell_dir(out, case, mode, condition) / "result.json"
                try:
                    r = json.loads(path.read_text())
                except (OSError, ValueError):
                    continue
                s = r["summary"]
                if not s.get("trials") or infrastructure_failures(r):
                    continue  # not a measurement of the push (see INFRASTRUCTURE)
                # errors over the missions that finished (a failed one, e.g. a positioning that
                # found no path, leaves the object where it was: its "error" is the whole path)
                ok = [t for t in r["trials"] if t.get("mission_finished")]
                along = mean_and_sem([t["longitudinal_error_m"] for t in ok])
                lateral = mean_and_sem([t["lateral_error_m"] for t in ok])
                heading = mean_and_sem([t["heading_error_rad"] for t in ok])[0]
                lines.append(
                    f"| {case} | {LABELS[condition]} | {mode} | {s['trials']} | "
                    f"{_pm(*along)} | {_pm(*lateral)} | "
                    f"{'-' if heading is None else f'{heading * 1000:+.1f}'} | "
                    f"{s['success_rate']:.2f} | {len(ok)} |"
                )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--cases", default="1,2,3,4")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--conditions", default=",".join(CONDITIONS))
    parser.add_argument("--modes", default="open,feedback")
    parser.add_argument("--jobs", type=int, default=1, help="fleets side by side per cell")
    parser.add_argument("--table-only", action="store_true", help="only gather the table")
    args = parser.parse_args(argv)
    cases = [int(c) for c in args.cases.split(",")]
    modes = args.modes.split(",")
    conditions = args.conditions.split(",")
    bad = [c for c in conditions if c not in CONDITIONS] + [
        m for m in modes if m not in ("open", "feedback")
    ]
    if bad:
        print(f"robustness: unknown condition or mode {bad}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.table_only:
        cells = [(c, m, k) for k in conditions for m in modes for c in cases]
        todo = [cell for cell in cells if not done(cell_dir(args.out, *cell), args.trials)]
        print(f"{len(cells) - len(todo)} of {len(cells)} cells done already", file=sys.stderr)
        t0 = time.monotonic()
        env_note = os.environ.get("PYTHONPATH", "")
        with (args.out / "runs.log").open("a") as log:
            log.write(f"--- {time.ctime()} PYTHONPATH={env_note}\n")
            for k, (case, mode, condition) in enumerate(todo):
                start = time.monotonic()
                for attempt in range(1 + RETRIES):
                    log.write(f"--- case {case} {mode} {condition} (attempt {attempt + 1})\n")
                    log.flush()
                    rc = run_cell(args.out, case, mode, condition, args.trials, args.jobs, log)
                    if done(cell_dir(args.out, case, mode, condition), args.trials):
                        break
                elapsed = time.monotonic() - t0
                left = elapsed / (k + 1) * (len(todo) - k - 1)
                print(
                    f"[{k + 1}/{len(todo)}] case {case} {mode} {condition}: rc {rc}, "
                    f"{time.monotonic() - start:.0f} s (about {left / 60:.0f} min left)",
                    file=sys.stderr,
                    flush=True,
                )
    text = table(args.out, cases, modes, conditions)
    (args.out / "table.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
