"""``carpush clcbs`` (solve a CL-CBS benchmark instance) and ``carpush clcbs-check`` (validate a
solution, ours or the reference implementation's). Thin shells: parse, call the core, write.

Exit status of ``clcbs``: 0 solved, 1 bad input, 2 no solution exists (proved), 3 time limit
reached, 4 another search bound reached first (high-level nodes, low-level expansions or the time
of one low-level search), 5 every branch of the search failed at its resolution (not a proof).
Exit status of ``clcbs-check``: 0 valid, 1 invalid, 2 bad input.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Any

import yaml

from carpush_common.clcbs.cbs import solve
from carpush_common.clcbs.config import (
    BENCHMARK,
    ClcbsCarConfig,
    ClcbsSearchParams,
    load_car_config,
)
from carpush_common.clcbs.formats import (
    instance_from_dict,
    load_yaml,
    schedule_from_dict,
    significant_digit_rounding,
    solution_to_text,
)
from carpush_common.clcbs.generate import random_instance
from carpush_common.clcbs.validate import validate_paths
from carpush_common.errors import ClcbsError, ScenarioError

# As grep's: 1 is the answer "no" (proved), 2 is trouble with the input (every carpush command's
# bad-input status). Before 2026-12-21, 1 was bad input and 2 no solution.
EXIT_SOLVED = 0
EXIT_NO_SOLUTION = 1
EXIT_BAD_INPUT = 2
EXIT_TIME_LIMIT = 3
EXIT_BUDGET = 4
EXIT_EXHAUSTED = 5
EXIT_FOR_REASON = {
    "no_solution": EXIT_NO_SOLUTION,
    "time_limit": EXIT_TIME_LIMIT,
    "budget": EXIT_BUDGET,
    "exhausted": EXIT_EXHAUSTED,
}
EXIT_STATUS_NAMES = {EXIT_SOLVED: "solved", EXIT_BAD_INPUT: "bad_input"} | {
    code: reason for reason, code in EXIT_FOR_REASON.items()
}
EXIT_EPILOG = (
    "exit status: 0 solved, 1 no solution (proved), 2 bad input, 3 time limit reached, 4 another "
    "search bound reached first (--max-nodes, low-level expansions), 5 search exhausted at its "
    "resolution (not a proof)"
)


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, so that usage errors get our own status; shows
    every option's default."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(formatter_class=argparse.ArgumentDefaultsHelpFormatter, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        raise _UsageError(message)


class _UsageError(Exception):
    pass


def _process_age() -> float:
    """Seconds since this process started (Linux; 0 elsewhere)."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - int(fields[19]) / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return 0.0


def _car(path: str | None) -> ClcbsCarConfig:
    return load_car_config(path) if path else BENCHMARK


def clcbs_main(argv: list[str] | None = None) -> int:
    """``carpush clcbs INSTANCE.yaml -o SOLUTION.yaml [--time-limit S] [--batch-size B] [--car C]
    [--weight W] [--focal-weight W]``"""
    p = _Parser(
        prog="carpush clcbs", description="Solve a CL-CBS benchmark instance.", epilog=EXIT_EPILOG
    )
    p.add_argument("instance", help="instance YAML (benchmark format)")
    p.add_argument("-o", "--output", required=True, help="solution YAML to write")
    p.add_argument(
        "--time-limit",
        type=float,
        default=60.0,
        help="seconds, the interpreter's start-up and the final validation included",
    )
    p.add_argument(
        "--batch-size",
        type=int,
        default=0,
        help="cars per batch (0: all at once for up to a quarter of the time limit, then, if "
        "that fails, batches of 10)",
    )
    p.add_argument(
        "--car", help="car configuration YAML (our fields or the reference's config.yaml)"
    )
    default = ClcbsSearchParams()
    p.add_argument(
        "--weight",
        type=float,
        default=default.heuristic_weight,
        help="low-level heuristic weight >= 1",
    )
    p.add_argument(
        "--focal-weight",
        type=float,
        default=default.focal_weight,
        help="high-level suboptimality bound >= 1: the sum of costs is at most this times the "
        "lowest open node's",
    )
    p.add_argument(
        "--max-nodes",
        type=int,
        default=default.high_level_max_nodes,
        help="high-level nodes per batch before giving up with exit status 4",
    )
    try:
        args = p.parse_args(argv)
    except _UsageError as err:
        print(f"carpush clcbs: {err}\n{p.format_usage()}", file=sys.stderr, end="")
        return EXIT_BAD_INPUT
    try:
        car = _car(args.car)
        params = ClcbsSearchParams(
            batch_size=args.batch_size,
            time_limit=args.time_limit,
            heuristic_weight=args.weight,
            focal_weight=args.focal_weight,
            high_level_max_nodes=args.max_nodes,
        )
        instance = instance_from_dict(load_yaml(args.instance), car)
    except ScenarioError as err:
        print(f"carpush clcbs: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        # run as `carpush clcbs ...`: the interpreter's start-up counts against the limit
        startup = _process_age() if sys.argv[1:2] == ["clcbs"] else 0.0
        remaining = max(0.05, args.time_limit - startup)
        sol = solve(instance, car, params, time_limit=remaining)
    except ScenarioError as err:  # the instance is too large for the search's resolution
        print(f"carpush clcbs: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ClcbsError as err:
        print(f"carpush clcbs: {err}", file=sys.stderr)
        return EXIT_FOR_REASON[err.reason]
    try:
        Path(args.output).write_text(solution_to_text(sol, instance, car))
    except OSError as err:
        print(f"carpush clcbs: cannot write {args.output}: {err.strerror}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(
        f"solved {instance.n_agents} agents in {sol.runtime:.3f} s: cost {sol.cost:.3f}, "
        f"makespan {sol.makespan(car.step):.3f}, high-level nodes {sol.high_level_expanded}, "
        f"cost <= {sol.focal_weight:g} x lower bound {sol.lower_bound:.3f}"
    )
    return EXIT_SOLVED


def check_main(argv: list[str] | None = None) -> int:
    """``carpush clcbs-check INSTANCE.yaml SOLUTION.yaml [--car C] [--tolerance M]
    [--pose-tolerance M] [--significant-digits N]``"""
    p = _Parser(prog="carpush clcbs-check", description="Validate a CL-CBS solution file.")
    p.add_argument("instance", help="instance YAML (benchmark format)")
    p.add_argument("solution", help="solution YAML to check")
    p.add_argument("--car", help="car configuration YAML (default: the benchmark preset)")
    p.add_argument("--tolerance", type=float, default=1e-3, help="penetration (m) reported")
    p.add_argument(
        "--pose-tolerance", type=float, default=1e-3, help="m/rad at starts, goals, slip"
    )
    p.add_argument(
        "--significant-digits",
        type=int,
        default=None,
        help="the solution's numbers were written with N significant digits (the reference "
        "writes 6): the tolerances grow by what that rounding can cause (see validate_paths)",
    )
    try:
        args = p.parse_args(argv)
        if args.significant_digits is not None and args.significant_digits < 1:
            raise _UsageError(f"--significant-digits must be >= 1, got {args.significant_digits}")
        for flag, v in (("--tolerance", args.tolerance), ("--pose-tolerance", args.pose_tolerance)):
            if not (math.isfinite(v) and v >= 0.0):  # NaN would make every check pass
                raise _UsageError(f"{flag} must be a finite number >= 0, got {v}")
        car = _car(args.car)
        instance = instance_from_dict(load_yaml(args.instance), car)
        poses, times, _ = schedule_from_dict(load_yaml(args.solution), instance)
    except (_UsageError, ScenarioError) as err:
        print(f"carpush clcbs-check: {err}", file=sys.stderr)
        return 2
    rounding = heading_rounding = 0.0
    if args.significant_digits is not None:
        rounding, heading_rounding = significant_digit_rounding(poses, args.significant_digits)
    bad = validate_paths(
        instance,
        car,
        poses,
        times,
        tol=args.tolerance,
        pose_tol=args.pose_tolerance,
        rounding=rounding,
        heading_rounding=heading_rounding,
    )
    for v in bad:
        print(v)
    n_steps = sum(max(0, len(ps) - 1) for ps in poses)
    if bad:
        print(f"INVALID: {len(bad)} violations in {n_steps} steps of {instance.n_agents} agents")
        return 1
    print(f"valid: {instance.n_agents} agents, {n_steps} steps")
    return 0


def generate_main(argv: list[str] | None = None) -> int:
    """``carpush clcbs-generate -o INSTANCE.yaml [--size W,H] [--agents N] [--obstacles K]
    [--seed S] [--car C]``"""
    p = _Parser(
        prog="carpush clcbs-generate",
        description="Write a seeded CL-CBS instance in the benchmark's format (collision-free "
        "starts and goals; point obstacles).",
    )
    p.add_argument("-o", "--output", required=True, help="instance YAML to write")
    p.add_argument("--size", default="50,50", help="map width,height (m, integers)")
    p.add_argument("--agents", type=int, default=10, help="number of cars")
    p.add_argument("--obstacles", type=int, default=25, help="number of point obstacles")
    p.add_argument("--seed", type=int, default=0, help="the same seed writes the same instance")
    p.add_argument("--car", help="car configuration YAML (default: the benchmark preset)")
    try:
        args = p.parse_args(argv)
        try:
            width, height = (int(v) for v in args.size.split(","))
        except ValueError:
            raise _UsageError(f"--size must be W,H (integers), got {args.size!r}") from None
        data = random_instance(
            args.seed, width, height, args.agents, args.obstacles, _car(args.car)
        )
    except (_UsageError, ScenarioError) as err:
        print(f"carpush clcbs-generate: {err}", file=sys.stderr)
        return 2
    try:
        Path(args.output).write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
    except OSError as err:
        print(
            f"carpush clcbs-generate: cannot write {args.output}: {err.strerror}", file=sys.stderr
        )
        return 1
    print(
        f"wrote {args.output}: {args.agents} agents, {args.obstacles} obstacles, {width} x {height} m"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    return clcbs_main(argv)


__all__ = ["check_main", "clcbs_main", "generate_main"]
