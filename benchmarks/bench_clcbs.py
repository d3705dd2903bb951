"""Benchmark carpush's CL-CBS beside the C++ reference (APRIL-ZJU/CL-CBS) on the CL-CBS benchmark.

For every instance, one at a time, the reference (when ``--reference`` names a built binary of
it) and then ``carpush clcbs`` are run as processes under the same time limit, so that a loaded
machine slows both alike; each schedule is then checked by ``carpush clcbs-check``. Per instance
and solver it records the outcome, whether the schedule is valid, the solver's own runtime (the
``runtime`` statistic both write: the search, without start-up and file reading), the process's
wall-clock and CPU time, the sum of costs and the makespan.

    bash benchmarks/build_clcbs_reference.sh PATH/TO/CHECKOUT   # prints the binary's path
    python benchmarks/bench_clcbs.py --reference PATH/TO/CL-CBS \\
        --folders map100by100/agents20/obstacle map300by300/agents50/obstacle \\
        --first 10 --time-limit 60 --jsonl clcbs.jsonl

The reference runs with its default batch size (``--reference-batch``, 10), reads its car
configuration from where it was built (the benchmark scale, the same as carpush's default), has
no time limit of its own (it is killed at the limit: "timeout") and writes numbers with 6
significant digits: its schedules are validated with ``--significant-digits 6``, which widens
the validator's tolerances by exactly what that rounding can cause (on a 300 x 300 map positions
keep 3 decimals: 5e-4 m). carpush writes full precision and is validated with the defaults.

A "false no solution" is an instance on which carpush claims that no schedule exists (exit 2)
while the reference's schedule for it is valid. ``--data`` defaults to
../shared/data/clcbs-benchmark relative to the repository root.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from carpush_common.clcbs.config import BENCHMARK
from carpush_common.clcbs.formats import load_instance, load_yaml, schedule_from_dict
from carpush_common.clcbs.validate import path_cost
from services.cli.clcbs import EXIT_STATUS_NAMES

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO / ".." / "shared" / "data" / "clcbs-benchmark"
DEFAULT_FOLDERS = [
    "map50by50/agents10/obstacle",
    "map100by100/agents20/obstacle",
    "map300by300/agents50/obstacle",
]
CARPUSH_STATUS = EXIT_STATUS_NAMES


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(cmd: Sequence[str], timeout: float, env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run ``cmd``; its exit code (None when killed at ``timeout``), wall and CPU seconds."""
    c0 = _children_cpu()
    t0 = time.monotonic()
    try:
        proc = subprocess.run(
            list(cmd), capture_output=True, text=True, timeout=timeout, env=env, check=False
        )
        code: int | None = proc.returncode
        err = proc.stderr.strip().splitlines()[-1:] if proc.stderr.strip() else []
    except subprocess.TimeoutExpired:
        code, err = None, []
    return {
        "code": code,
        "wall": time.monotonic() - t0,
        "cpu": _children_cpu() - c0,
        "message": err[0][:300] if err else "",
    }


def _read_solution(path: Path) -> dict[str, Any] | None:
    """The statistics of a solution file, or None when there is none (or no schedule)."""
    if not path.exists():
        return None
    try:
        data = yaml.load(path.read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError:
        return None
    if not isinstance(data, dict) or not data.get("schedule"):
        return None
    stats = data.get("statistics") or {}
    return {k: float(v) for k, v in stats.items() if isinstance(v, (int, float))}


def _measures(instance: Path, solution: Path) -> dict[str, float]:
    """Sum of costs (m, carpush's cost model on the motions reconstructed from the poses, the
    same for both solvers: their own cost statistics are not computed alike) and makespan
    (steps) of a schedule."""
    inst = load_instance(instance, BENCHMARK)
    poses, _times, _ = schedule_from_dict(load_yaml(solution), inst)
    return {
        "soc": sum(path_cost(BENCHMARK, ps) for ps in poses),
        "makespan_steps": max(len(ps) - 1 for ps in poses),
    }


def _check(
    python: str, instance: Path, solution: Path, env: dict[str, str], digits: int | None
) -> tuple[bool, str]:
    cmd = [python, "-m", "services.cli", "clcbs-check", str(instance), str(solution)]
    if digits is not None:
        cmd += ["--significant-digits", str(digits)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    lines = proc.stdout.strip().splitlines()
    return proc.returncode == 0, (lines[0] if lines and proc.returncode else "")[:300]


def run_reference(
    binary: str, instance: Path, out: Path, batch: int, time_limit: float
) -> dict[str, Any]:
    out.unlink(missing_ok=True)
    r = _run([binary, "-i", str(instance), "-o", str(out), "-b", str(batch)], time_limit)
    stats = _read_solution(out)
    if r["code"] is None:
        status = "timeout"
    elif stats is None:
        status = "failed"  # it says "Fail to find paths" (e.g. a start or goal in collision)
    else:
        status = "solved"
    return {**r, "status": status, "stats": stats}


def run_carpush(
    python: str, instance: Path, out: Path, time_limit: float, extra: Sequence[str], env: dict
) -> dict[str, Any]:
    out.unlink(missing_ok=True)
    cmd = [python, "-m", "services.cli", "clcbs", str(instance), "-o", str(out)]
    cmd += ["--time-limit", str(time_limit), *extra]
    # a margin for the interpreter's start-up; the solver keeps its own limit
    r = _run(cmd, time_limit + 30.0, env)
    status = "killed" if r["code"] is None else CARPUSH_STATUS.get(r["code"], f"exit {r['code']}")
    stats = _read_solution(out) if status == "solved" else None
    return {**r, "status": status, "stats": stats}


def _median(values: Sequence[float]) -> str:
    return f"{statistics.median(values):.3f}" if values else "-"


def summarise(records: list[dict[str, Any]], folders: Sequence[str], with_ref: bool) -> str:
    """One table row per folder and solver. "both": the instances on which both solvers returned
    a schedule (valid or not), the same instances for both rows: runtime (the solver's own
    statistic) and process CPU medians, the search's CPU (carpush's ``cpu_time`` statistic,
    without the interpreter's start-up and the final validation; the reference's process CPU),
    mean sum of costs (one cost model for both, see :func:`_measures`) and makespan in steps."""
    head = (
        "| folder | solver | n | solved | valid | no solution (false) | time limit | other | "
        "median runtime s | both | median runtime s (both) | median CPU s (both) | "
        "median search CPU s (both) | mean SoC (both) | mean makespan steps (both) |"
    )
    lines = [head, "|" + "---|" * 15]
    solvers = ["reference", "carpush"] if with_ref else ["carpush"]
    for f in folders:
        rs = [r for r in records if r["folder"] == f]
        if not rs:
            continue
        both = [r for r in rs if all(r[s]["status"] == "solved" for s in solvers)]
        for s in solvers:
            mine = [r[s] for r in rs]
            solved = [m for m in mine if m["status"] == "solved"]
            valid = [m for m in solved if m.get("valid")]
            nosol = sum(m["status"] in ("no_solution", "failed") for m in mine)
            false_nosol = sum(r["false_no_solution"] for r in rs) if s == "carpush" else 0
            tl = sum(m["status"] in ("time_limit", "timeout", "killed") for m in mine)
            other = len(mine) - len(solved) - nosol - tl
            bm = [r[s] for r in both]
            soc = f"{statistics.mean(m['soc'] for m in bm):.1f}" if bm else "-"
            mk = f"{statistics.mean(m['makespan_steps'] for m in bm):.1f}" if bm else "-"
            false_txt = f" ({false_nosol})" if s == "carpush" and with_ref else ""
            lines.append(
                f"| {f} | {s} | {len(mine)} | {len(solved)} | {len(valid)} | {nosol}{false_txt} | "
                f"{tl} | {other} | {_median([m['stats']['runtime'] for m in solved])} | "
                f"{len(both)} | {_median([m['stats']['runtime'] for m in bm])} | "
                f"{_median([m['cpu'] for m in bm])} | "
                f"{_median([m['stats'].get('cpu_time', m['cpu']) for m in bm])} | {soc} | {mk} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--data", default=str(DEFAULT_DATA), help="benchmark root folder")
    p.add_argument("--folders", nargs="*", default=DEFAULT_FOLDERS, help="folders under --data")
    p.add_argument("--first", type=int, default=0, help="the first N instances per folder (0: all)")
    p.add_argument("--skip", type=int, default=0, help="skip the first N instances per folder")
    p.add_argument("--time-limit", type=float, default=60.0, help="seconds per solver and instance")
    p.add_argument("--reference", default=None, help="path of a built reference CL-CBS binary")
    p.add_argument("--reference-batch", type=int, default=10, help="the reference's -b (10)")
    p.add_argument("--jsonl", default=None, help="append one JSON record per instance here")
    p.add_argument("--keep", default=None, help="keep the solution files in this folder")
    p.add_argument(
        "--carpush-arg",
        action="append",
        default=[],
        help="extra argument for carpush clcbs (repeat), e.g. --carpush-arg=--focal-weight=1.5",
    )
    args = p.parse_args(argv)
    if args.reference and not os.access(args.reference, os.X_OK):
        print(f"--reference {args.reference}: not an executable file", file=sys.stderr)
        return 2
    root = Path(args.data)
    jobs: list[tuple[str, Path]] = []
    for f in args.folders:
        files = sorted((root / f).glob("*.yaml"), key=lambda q: (len(q.name), q.name))
        if not files:
            print(f"no instances in {root / f}", file=sys.stderr)
            return 2
        files = files[args.skip :]
        if args.first:
            files = files[: args.first]
        jobs += [(f, q) for q in files]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    python = sys.executable
    keep = Path(args.keep) if args.keep else None
    if keep:
        keep.mkdir(parents=True, exist_ok=True)
    records: list[dict[str, Any]] = []
    out = open(args.jsonl, "a") if args.jsonl else None  # noqa: SIM115
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench_clcbs_") as tmp:
        work = keep or Path(tmp)
        for n, (folder, inst) in enumerate(jobs, start=1):
            rec: dict[str, Any] = {"folder": folder, "file": inst.name}
            stem = f"{folder.replace('/', '_')}_{inst.stem}"
            if args.reference:
                sol = work / f"{stem}.reference.yaml"
                ref = run_reference(
                    args.reference, inst, sol, args.reference_batch, args.time_limit
                )
                if ref["status"] == "solved":
                    ref["valid"], ref["violation"] = _check(python, inst, sol, env, 6)
                    ref.update(_measures(inst, sol))
                rec["reference"] = ref
            sol = work / f"{stem}.carpush.yaml"
            ours = run_carpush(python, inst, sol, args.time_limit, args.carpush_arg, env)
            if ours["status"] == "solved":
                ours["valid"], ours["violation"] = _check(python, inst, sol, env, None)
                ours.update(_measures(inst, sol))
            rec["carpush"] = ours
            rec["false_no_solution"] = ours["status"] == "no_solution" and bool(
                rec.get("reference", {}).get("valid")
            )
            records.append(rec)
            if out:
                out.write(json.dumps(rec) + "\n")
                out.flush()
            parts = []
            for s in ("reference", "carpush"):
                if s in rec:
                    m = rec[s]
                    rt = m["stats"]["runtime"] if m.get("stats") else math.nan
                    v = "" if m["status"] != "solved" else (" valid" if m["valid"] else " INVALID")
                    parts.append(f"{s} {m['status']}{v} {rt:.2f} s (wall {m['wall']:.1f})")
            flag = "  FALSE NO SOLUTION" if rec["false_no_solution"] else ""
            print(
                f"[{n}/{len(jobs)}] {folder}/{inst.name}: " + "; ".join(parts) + flag,
                file=sys.stderr,
                flush=True,
            )
    if out:
        out.close()
    print(summarise(records, list(args.folders), bool(args.reference)))
    print(
        f"\n{len(jobs)} instances in {time.monotonic() - t0:.0f} s wall, "
        f"time limit {args.time_limit} s, reference batch size {args.reference_batch}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
