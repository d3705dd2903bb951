"""``carpush record``: record a fleet's traffic to an MCAP file (``services.recorder``)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import zenoh

from carpush_common.errors import CarpushError
from services import flags, transport
from services.flags import add_scene_args
from services.foxglove_channels import watch_fleet_traffic
from services.recorder import record_fleet

log = logging.getLogger("carpush.record")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="carpush record",
        description="Record a fleet's traffic to MCAP (carpush run prints its fleet's name). "
        "The file is flushed every half second: after a crash, `carpush recover` completes it.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--out", type=Path, required=True, help="MCAP file to write")
    add_scene_args(parser)
    parser.add_argument(
        "--json", action="store_true", help="also add schemaless <key>#json twins of every channel"
    )
    parser.add_argument(
        "--wire-only", action="store_true", help="no decoded (Foxglove) channels, wire bytes only"
    )
    flags.add_transport_args(parser)
    args = parser.parse_args(argv)
    transport.setup_logging("record")
    stop = transport.StopFlag().install()
    meta: dict[str, str] = {}
    try:
        cfg = transport.config_from_args(args)
        if args.scenario is not None:
            from carpush_common.config import load_scenario

            scenario = load_scenario(args.scenario)
            meta = {"scenario": scenario.name, "scenario_toml": args.scenario.read_text()}
    except CarpushError as err:
        print(f"carpush record: {err}", file=sys.stderr)
        return 2
    try:
        out = args.out.open("wb")
        out.close()
    except OSError as err:
        print(f"carpush record: cannot write {args.out}: {err.strerror}", file=sys.stderr)
        return 2
    with (
        zenoh.open(cfg) as session,
        record_fleet(
            session,
            args.fleet,
            args.out,
            meta,
            decoded_json=args.json,
            foxglove=not args.wire_only,
        ) as rec,
    ):
        log.info("recording fleet %s to %s", args.fleet, args.out)
        watch_fleet_traffic(
            stop.event, args.duration, lambda: rec.counts["messages"], "record", args.fleet
        )
    if rec.failed is not None:
        errors = rec.counts["write_errors"] + rec.counts["flush_errors"]
        log.error(
            "the recording %s failed: %s (%d writes failed; %d messages written before)",
            args.out,
            rec.failed,
            errors,
            rec.counts["messages"],
        )
        return 1
    log.info("wrote %d messages to %s", rec.counts["messages"], args.out)
    if rec.counts["messages"] == 0 and not args.allow_empty:
        print(
            f"carpush record: nothing of fleet {args.fleet!r} arrived: {args.out} is empty "
            "(check --fleet and the credentials; --allow-empty accepts an empty recording)",
            file=sys.stderr,
        )
        return 1
    return 0
