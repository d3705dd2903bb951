"""The ``carpush`` command: one entry point, one subcommand per tool or service.

Subcommands are imported lazily so that ``carpush plan`` does not pay for torch, mujoco or zenoh.
"""

from __future__ import annotations

import importlib
import os
import sys

# name -> (module, function, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str, str]] = {
    "plan": ("services.cli.plan", "main", "plan a scenario: object path, contacts and forces"),
    "clcbs": ("services.cli.clcbs", "clcbs_main", "solve a CL-CBS benchmark instance (YAML)"),
    "clcbs-check": ("services.cli.clcbs", "check_main", "validate a CL-CBS solution file"),
    "clcbs-generate": ("services.cli.clcbs", "generate_main", "write a seeded CL-CBS instance"),
    "run": ("services.cli.run", "main", "run a simulated push over Zenoh: all services, trials"),
    "bench": (
        "services.cli.bench",
        "main",
        "the paper's experiment: trials of every case, Table I, figures",
    ),
    "sim": ("services.sim_service", "main", "fleet service: the MuJoCo world"),
    "car": ("services.car_service", "main", "fleet service: one car's MPPI controller"),
    "coordinator": ("services.coordinator", "main", "fleet service: missions, plans, references"),
    "router": ("services.router", "main", "a Zenoh router for multi-machine fleets"),
    "estop": ("services.cli.estop", "main", "engage the fleet's emergency stop (operators)"),
    "mission": (
        "services.cli.mission",
        "main",
        "an operator's missions: start, watch, abort, status",
    ),
    "zenoh-config": (
        "services.cli.zenoh_config",
        "main",
        "write a real fleet's zenoh configurations (mutual TLS, access control)",
    ),
    "mushr": (
        "services.mushr_adapter",
        "main",
        "onboard adapter for a real MuSHR car (or --world)",
    ),
    "render": (
        "services.cli.render",
        "main",
        "render a push to video, all controllers in one process",
    ),
    "record": ("services.cli.record", "main", "record a fleet's traffic to an MCAP file"),
    "replay": (
        "services.cli.replay",
        "main",
        "replay an MCAP recording over Zenoh, or --info, --plot, --video, --viewer",
    ),
    "recover": (
        "services.cli.recover",
        "main",
        "complete a recording cut short by a crash",
    ),
    "view": ("services.cli.view", "main", "live Foxglove WebSocket view of a fleet"),
    "config": (
        "services.cli.config",
        "main",
        "print a scenario with every default filled in, and every parameter set",
    ),
}


def _usage() -> str:
    width = max(len(n) for n in SUBCOMMANDS)
    lines = ["usage: carpush <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, _, help_) in SUBCOMMANDS.items()]
    lines += ["", "Run `carpush <command> --help` for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0 if args else 2
    if args[0] == "--version":
        from carpush_common import __version__

        print(__version__)
        return 0
    name = args[0]
    if name not in SUBCOMMANDS:
        print(f"carpush: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, func_name, _ = SUBCOMMANDS[name]
    func = getattr(importlib.import_module(module_name), func_name)
    try:
        return int(func(args[1:]) or 0)
    except BrokenPipeError:
        # Output piped into `head` and the like: stop quietly, as other command-line tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
