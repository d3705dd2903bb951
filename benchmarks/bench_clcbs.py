"""Benchmark CL-CBS on the CL-CBS benchmark (../shared/data/clcbs-benchmark).

Per folder (e.g. map50by50/agents10/obstacle): success rate over the instances not proved
unsolvable, how many were proved unsolvable (start or goal in collision, overlapping starts or
goals, an enclosed goal), timeouts, median wall-clock and CPU runtime of the solved ones (CPU
time shows the cost when the machine is shared), mean sum of costs, mean makespan, and the validator's violations (each solution is written in the benchmark format, read
back and checked by the independent validator).

    python benchmarks/bench_clcbs.py --folders map50by50/agents5/empty map50by50/agents10/obstacle \
        --time-limit 60 --jobs 2 --jsonl results.jsonl

``--data`` defaults to ../shared/data/clcbs-benchmark relative to the repository root.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import yaml

from carpush_common.clcbs.cbs import check_solvable, solve
from carpush_common.clcbs.config import BENCHMARK, ClcbsSearchParams, load_car_config
from carpush_common.clcbs.formats import (
    instance_from_dict,
    load_yaml,
    schedule_from_dict,
    solution_to_text,
)
from carpush_common.clcbs.validate import validate_paths
from carpush_common.errors import ClcbsError

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO / ".." / "shared" / "data" / "clcbs-benchmark"
TARGET_FOLDERS = [
    "map50by50/agents5/empty",
    "map50by50/agents5/obstacle",
    "map50by50/agents10/empty",
    "map50by50/agents10/obstacle",
]


def run_one(
    job: tuple[str, str, float, int, float, str | None, dict[str, float]],
) -> dict[str, Any]:
    path, folder, time_limit, batch, weight, car_path, extra = job
    car = load_car_config(car_path) if car_path else BENCHMARK
    inst = instance_from_dict(load_yaml(path), car)
    params = ClcbsSearchParams(
        batch_size=batch, time_limit=time_limit, heuristic_weight=weight, **extra
    )
    rec: dict[str, Any] = {"file": Path(path).name, "folder": folder, "agents": inst.n_agents}
    t0 = time.monotonic()
    c0 = time.process_time()
    try:
        check_solvable(inst, car, params)
    except ClcbsError as err:
        rec.update(status="proved_unsolvable", runtime=time.monotonic() - t0, reason=str(err))
        return rec
    try:
        sol = solve(inst, car, params, time_limit=time_limit, validate=False)
    except ClcbsError as err:
        status = "time_limit" if err.reason == "time_limit" else "no_solution"
        rec.update(status=status, runtime=time.monotonic() - t0, reason=str(err))
        return rec
    runtime = time.monotonic() - t0
    cpu = time.process_time() - c0
    text = solution_to_text(sol, inst, car)
    poses, times, _ = schedule_from_dict(yaml.safe_load(text), inst)
    bad = validate_paths(inst, car, poses, times)
    rec.update(
        status="solved",
        runtime=runtime,
        cpu=cpu,
        cost=sol.cost,
        makespan=sol.makespan(car.step),
        flowtime=sol.flowtime(car.step),
        high_level=sol.high_level_expanded,
        violations=len(bad),
        violation_text=[str(v) for v in bad[:5]],
    )
    return rec


def summarise(records: list[dict[str, Any]], folders: list[str]) -> str:
    head = (
        "| folder | n | solved | proved unsolvable | no solution | timeout | success | "
        "median s | median CPU s | mean SoC | mean makespan | violations |"
    )
    lines = [head, "|" + "---|" * 12]
    for f in folders:
        rs = [r for r in records if r["folder"] == f]
        if not rs:
            continue
        solved = [r for r in rs if r["status"] == "solved"]
        proved = sum(r["status"] == "proved_unsolvable" for r in rs)
        nosol = sum(r["status"] == "no_solution" for r in rs)
        tout = sum(r["status"] == "time_limit" for r in rs)
        denom = len(rs) - proved
        rate = f"{100.0 * len(solved) / denom:.1f} %" if denom else "-"
        med = f"{statistics.median(r['runtime'] for r in solved):.3f}" if solved else "-"
        cpu = f"{statistics.median(r['cpu'] for r in solved):.3f}" if solved else "-"
        soc = f"{statistics.mean(r['cost'] for r in solved):.1f}" if solved else "-"
        mk = f"{statistics.mean(r['makespan'] for r in solved):.1f}" if solved else "-"
        viol = sum(r.get("violations", 0) for r in solved)
        lines.append(
            f"| {f} | {len(rs)} | {len(solved)} | {proved} | {nosol} | {tout} | {rate} | "
            f"{med} | {cpu} | {soc} | {mk} | {viol} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--data", default=str(DEFAULT_DATA), help="benchmark root folder")
    p.add_argument("--folders", nargs="*", default=TARGET_FOLDERS, help="folders under --data")
    p.add_argument(
        "--first", type=int, default=0, help="only the first N instances per folder (0: all)"
    )
    p.add_argument("--time-limit", type=float, default=60.0)
    p.add_argument("--batch-size", type=int, default=0)
    p.add_argument("--weight", type=float, default=1.1, help="heuristic weight (default 1.1)")
    p.add_argument("--car", default=None, help="car configuration YAML")
    p.add_argument("--jobs", type=int, default=1, help="parallel processes")
    p.add_argument("--jsonl", default=None, help="append one JSON record per instance here")
    p.add_argument(
        "--param", action="append", default=[], help="search parameter override, NAME=VALUE"
    )
    args = p.parse_args(argv)
    extra: dict[str, float] = {}
    for item in args.param:
        name, _, value = item.partition("=")
        extra[name] = int(value) if value.isdigit() else float(value)
    root = Path(args.data)
    jobs = []
    for f in args.folders:
        files = sorted((root / f).glob("*.yaml"), key=lambda q: (len(q.name), q.name))
        if not files:
            print(f"no instances in {root / f}", file=sys.stderr)
            return 2
        if args.first:
            files = files[: args.first]
        jobs += [
            (str(q), f, args.time_limit, args.batch_size, args.weight, args.car, extra)
            for q in files
        ]
    records: list[dict[str, Any]] = []
    out = open(args.jsonl, "a") if args.jsonl else None  # noqa: SIM115
    t0 = time.monotonic()
    with mp.Pool(args.jobs) if args.jobs > 1 else _Serial() as pool:
        for rec in pool.imap_unordered(run_one, jobs):
            records.append(rec)
            if out:
                out.write(json.dumps(rec) + "\n")
                out.flush()
            print(
                f"[{len(records)}/{len(jobs)}] {rec['folder']}/{rec['file']}: {rec['status']} "
                f"{rec['runtime']:.2f} s"
                + (f" violations {rec['violations']}" if "violations" in rec else ""),
                file=sys.stderr,
                flush=True,
            )
    if out:
        out.close()
    print(summarise(records, list(args.folders)))
    print(
        f"\n{len(jobs)} instances in {time.monotonic() - t0:.0f} s wall, time limit {args.time_limit} s"
    )
    return 0


class _Serial:
    def __enter__(self) -> _Serial:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def imap_unordered(self, fn: Any, jobs: list[Any]) -> Any:
        return map(fn, jobs)


if __name__ == "__main__":
    sys.exit(main())
