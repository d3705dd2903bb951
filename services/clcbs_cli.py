"""``carpush clcbs`` (solve a CL-CBS benchmark instance) and ``carpush clcbs-check`` (validate a
solution, ours or the reference implementation's). Thin shells: parse, call the core, write.

Exit status of ``clcbs``: 0 solved, 2 no solution exists, 3 time limit reached, 1 bad input.
Exit status of ``clcbs-check``: 0 valid, 1 invalid, 2 bad input.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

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
    solution_to_text,
)
from carpush_common.clcbs.validate import validate_paths
from carpush_common.errors import ClcbsError, ScenarioError

EXIT_SOLVED = 0
EXIT_BAD_INPUT = 1
EXIT_NO_SOLUTION = 2
EXIT_TIME_LIMIT = 3


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, so that usage errors get our own status; shows
    every option's default."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(formatter_class=argparse.ArgumentDefaultsHelpFormatter, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        raise _UsageError(message)


class _UsageError(Exception):
    pass


def _car(path: str | None) -> ClcbsCarConfig:
    return load_car_config(path) if path else BENCHMARK


def clcbs_main(argv: list[str] | None = None) -> int:
    """``carpush clcbs INSTANCE.yaml -o SOLUTION.yaml [--time-limit S] [--batch-size B] [--car C]``"""
    p = _Parser(prog="carpush clcbs", description="Solve a CL-CBS benchmark instance.")
    p.add_argument("instance", help="instance YAML (benchmark format)")
    p.add_argument("-o", "--output", required=True, help="solution YAML to write")
    p.add_argument("--time-limit", type=float, default=60.0, help="seconds (default 60)")
    p.add_argument(
        "--batch-size",
        type=int,
        default=0,
        help="cars per batch (0: all at once, then batches of 10 after a quarter of the time limit)",
    )
    p.add_argument(
        "--car", help="car configuration YAML (our fields or the reference's config.yaml)"
    )
    p.add_argument("--weight", type=float, default=1.1, help="heuristic weight >= 1 (default 1.1)")
    try:
        args = p.parse_args(argv)
    except _UsageError as err:
        print(f"carpush clcbs: {err}\n{p.format_usage()}", file=sys.stderr, end="")
        return EXIT_BAD_INPUT
    try:
        car = _car(args.car)
        params = ClcbsSearchParams(
            batch_size=args.batch_size, time_limit=args.time_limit, heuristic_weight=args.weight
        )
        instance = instance_from_dict(load_yaml(args.instance), car)
    except ScenarioError as err:
        print(f"carpush clcbs: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        sol = solve(instance, car, params, time_limit=args.time_limit)
    except ScenarioError as err:  # the instance is too large for the search's resolution
        print(f"carpush clcbs: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ClcbsError as err:
        print(f"carpush clcbs: {err}", file=sys.stderr)
        return EXIT_TIME_LIMIT if err.reason == "time_limit" else EXIT_NO_SOLUTION
    try:
        Path(args.output).write_text(solution_to_text(sol, instance, car))
    except OSError as err:
        print(f"carpush clcbs: cannot write {args.output}: {err.strerror}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(
        f"solved {instance.n_agents} agents in {sol.runtime:.3f} s: cost {sol.cost:.3f}, "
        f"makespan {sol.makespan(car.step):.3f}, high-level nodes {sol.high_level_expanded}"
    )
    return EXIT_SOLVED


def check_main(argv: list[str] | None = None) -> int:
    """``carpush clcbs-check INSTANCE.yaml SOLUTION.yaml [--car C] [--tolerance M]``"""
    p = _Parser(prog="carpush clcbs-check", description="Validate a CL-CBS solution file.")
    p.add_argument("instance", help="instance YAML (benchmark format)")
    p.add_argument("solution", help="solution YAML to check")
    p.add_argument("--car", help="car configuration YAML (default: the benchmark preset)")
    p.add_argument("--tolerance", type=float, default=1e-3, help="penetration (m) reported (1e-3)")
    p.add_argument(
        "--pose-tolerance", type=float, default=1e-3, help="m/rad at starts, goals, slip"
    )
    try:
        args = p.parse_args(argv)
        for flag, v in (("--tolerance", args.tolerance), ("--pose-tolerance", args.pose_tolerance)):
            if not (math.isfinite(v) and v >= 0.0):  # NaN would make every check pass
                raise _UsageError(f"{flag} must be a finite number >= 0, got {v}")
        car = _car(args.car)
        instance = instance_from_dict(load_yaml(args.instance), car)
        poses, times, _ = schedule_from_dict(load_yaml(args.solution), instance)
    except (_UsageError, ScenarioError) as err:
        print(f"carpush clcbs-check: {err}", file=sys.stderr)
        return 2
    bad = validate_paths(
        instance, car, poses, times, tol=args.tolerance, pose_tol=args.pose_tolerance
    )
    for v in bad:
        print(v)
    n_steps = sum(max(0, len(ps) - 1) for ps in poses)
    if bad:
        print(f"INVALID: {len(bad)} violations in {n_steps} steps of {instance.n_agents} agents")
        return 1
    print(f"valid: {instance.n_agents} agents, {n_steps} steps")
    return 0


def main(argv: list[str] | None = None) -> int:
    return clcbs_main(argv)


__all__ = ["check_main", "clcbs_main"]
