"""The flags the commands and services share, each group declared once (as zenoh-python's
examples keep theirs in one ``common`` module): zenoh and the fleet, membership, the fleet a run
starts, the world's sensing and model mismatch, trial noise, the watch tools' scene. Their parsing
into settings stays with what they set (``transport.config_from_args``,
``sim_service.sensing_from_args``, ``world_args.mismatch_from_args``, ...). Python 3.8: the
onboard adapter builds its parser from here too.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from services.fleet_link import SECRET_ENV
from services.transport import MODES


def add_transport_args(parser: argparse.ArgumentParser) -> None:
    """The flags every service shares: --fleet, --mode, --connect, --listen, --zenoh-config."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--fleet", default="default", help="fleet name: keys live under carpush/FLEET")
    g.add_argument("--mode", choices=MODES, default=None, help="zenoh mode (default: peer)")
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default tcp/127.0.0.1:0 in peer mode)",
    )
    g.add_argument("--zenoh-config", type=Path, default=None, help="json5 file of zenoh settings")
    g.add_argument(
        "--credentials",
        type=Path,
        default=None,
        metavar="FILE",
        help="JSON file {user, password, dictionary_file} for zenoh's user/password "
        "authentication (carpush run writes one per run; mode 0600)",
    )


def add_insecure_arg(parser: argparse.ArgumentParser) -> None:
    """``--insecure``: run a real-car service without mutual TLS and access control."""
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="run without mutual TLS and access control (anyone who reaches the fleet can "
        "drive the cars); see docs/security.md",
    )


def add_membership_args(parser: Any) -> None:
    """``--fleet-secret-file``: the fleet's shared secret (hex), or "-" to read it from stdin."""
    parser.add_argument(
        "--fleet-secret-file",
        default=None,
        metavar="PATH",
        help=f"the fleet's shared secret (hex; '-' reads one line from stdin; default "
        f"${SECRET_ENV}); without one nothing is verified (docs/safety.md)",
    )


def add_scene_args(parser: Any) -> None:
    """``--scenario``, ``--duration`` and ``--allow-empty``: the options of the tools that watch
    a live fleet and draw its scene (``carpush view``, ``carpush record``)."""
    parser.add_argument(
        "--allow-empty",
        action="store_true",
        help="exit 0 even when nothing of the fleet arrived (default: exit 1, a wrong --fleet "
        "or missing credentials look like that)",
    )
    parser.add_argument(
        "--scenario",
        type=Path,
        default=None,
        help="the fleet's scenario TOML: adds the arena, obstacles and contacts to the scene",
    )
    parser.add_argument(
        "--duration", type=float, default=0.0, help="stop after S seconds (0: Ctrl-C)"
    )


def add_fleet_args(p: argparse.ArgumentParser) -> None:
    """The flags that say how a fleet runs (shared by ``carpush run`` and ``carpush bench``)."""
    from carpush_common.mission.metrics import SuccessTolerance  # numpy: off the adapter's path

    p.add_argument("--realtime", action="store_true", help="real-time mode (20 Hz)")
    p.add_argument(
        "--feedback", action="store_true", help="close the loop on the object (paper: open loop)"
    )
    p.add_argument("--no-noise", action="store_true", help="no trial perturbations")
    p.add_argument(
        "--no-drive-adapt",
        action="store_true",
        help="the cars trust the car model: no learned speed gain and steering offset, no start "
        "strategy (carpush car --no-drive-adapt; for comparisons)",
    )
    p.add_argument("--samples", type=int, default=None, help="MPPI samples per car")
    p.add_argument(
        "--router",
        default=None,
        metavar="ENDPOINT",
        help="connect everything in client mode to this router (carpush router) instead of "
        "the launcher's own peer endpoint",
    )
    p.add_argument(
        "--zenoh-config", type=Path, default=None, help="json5 zenoh settings for every process"
    )
    p.add_argument(
        "--success-tolerance",
        type=float,
        default=SuccessTolerance().position,
        metavar="M",
        help="a trial succeeds when its mission finished with the object this close to the goal",
    )
    p.add_argument(
        "--success-heading-tolerance",
        type=float,
        default=SuccessTolerance().heading,
        metavar="RAD",
        help="... and its heading this close to the goal's",
    )
    p.add_argument(
        "--scatter",
        type=_distance_range,
        default=None,
        metavar="MIN,MAX",
        help="start each trial's cars anywhere around the object: seeded collision-free poses "
        "MIN-MAX m from it (e.g. 2,3), not at their first contacts; the mission takes them there",
    )
    add_sensing_args(p)
    add_mismatch_args(p)


def _distance_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX in m, got {text!r}") from None
    if not 0.0 <= lo <= hi < float("inf"):
        raise argparse.ArgumentTypeError(f"need 0 <= MIN <= MAX, got {text!r}")
    return lo, hi


def add_world_args(parser: argparse.ArgumentParser) -> None:
    """Sensing and model-mismatch options (``carpush run`` passes them through)."""
    add_sensing_args(parser)
    add_mismatch_args(parser)


def add_sensing_args(parser: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """``--sensing PRESET`` and ``--sensing-latency S`` (the simulator measures with them, the
    cars tune their pose estimators to them)."""
    g = parser.add_argument_group("sensing")
    g.add_argument(
        "--sensing",
        default=None,
        metavar="PRESET",
        help="how the fleet measures poses: ideal, mocap or vision (default: the scenario's "
        "[sensing] table, else mocap)",
    )
    g.add_argument(
        "--sensing-latency", type=float, default=None, metavar="S", help="override the latency"
    )
    return g


def add_mismatch_args(parser: argparse.ArgumentParser) -> None:
    """``--mass-scale``, ``--mu-ground-scale``, ``--mu-contact-scale``, ``--speed-scale``."""
    g = parser.add_argument_group("model mismatch (the simulator only)")
    g.add_argument("--mass-scale", type=float, default=1.0, help="simulated object mass factor")
    g.add_argument("--mu-ground-scale", type=float, default=1.0, help="simulated mu_ground factor")
    g.add_argument(
        "--mu-contact-scale", type=float, default=1.0, help="simulated mu_contact factor"
    )
    g.add_argument(
        "--speed-scale",
        default="",
        metavar="K0,K1,..",
        help="per car, the fraction of its commanded speed it really drives (e.g. 0.8: car 0 is "
        "20 %% slower than modelled; multiplies the scenario's [actuation] speed_gain)",
    )
    g.add_argument(
        "--breakaway",
        default="",
        metavar="SPEED[,HOLD]",
        help="the cars do not move from rest below SPEED m/s and, once moving, stop below HOLD "
        "(default SPEED); 'mushr': 0.30,0.17, as measured on real MuSHRs (overrides "
        "[actuation] breakaway_speed, holding_speed)",
    )
    g.add_argument(
        "--throttle-accel",
        type=float,
        default=None,
        metavar="M/S2",
        help="the rate the cars' throttle really ramps at (real MuSHRs: 5.1; overrides "
        "[actuation] throttle_accel)",
    )
    g.add_argument(
        "--steer-offset",
        default="",
        metavar="O0,O1,..",
        help="per car, rad its wheels steer left of the commanded angle (overrides [actuation] "
        "steer_offset)",
    )


def add_noise_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("trial noise (drawn from the reset seed)")
    g.add_argument(
        "--noise-object",
        type=_triple,
        default=(0.0, 0.0, 0.0),
        metavar="DX,DY,DTH",
        help="std of the object's start pose (m, m, rad)",
    )
    g.add_argument(
        "--noise-car",
        type=_triple,
        default=(0.0, 0.0, 0.0),
        metavar="DX,DY,DTH",
        help="std of each car's start pose (m, m, rad)",
    )
    g.add_argument(
        "--noise-mu-ground",
        type=float,
        default=0.0,
        metavar="REL",
        help="object-floor friction varies by up to this fraction",
    )
    g.add_argument(
        "--noise-mu-contact",
        type=float,
        default=0.0,
        metavar="REL",
        help="bumper-object friction varies by up to this fraction",
    )


def _triple(text: str) -> tuple[float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    return (parts[0], parts[1], parts[2])
