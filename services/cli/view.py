"""``carpush view``: a live Foxglove WebSocket view of a fleet (``services.foxglove_view``)."""

from __future__ import annotations

import argparse
import logging
import sys

import zenoh

from carpush_common.config import load_scenario
from carpush_common.errors import CarpushError
from services import flags, transport
from services.flags import add_scene_args
from services.foxglove_channels import watch_fleet_traffic
from services.foxglove_view import serve_fleet

log = logging.getLogger("carpush.view")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="carpush view",
        description="Serve a live Foxglove WebSocket view of a running fleet (carpush run "
        "prints its fleet's name and endpoint). Open ws://127.0.0.1:PORT in Foxglove.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port (0: any free)")
    add_scene_args(parser)
    flags.add_transport_args(parser)
    args = parser.parse_args(argv)
    transport.setup_logging("view")
    stop = transport.StopFlag().install()
    try:
        cfg = transport.config_from_args(args)
        scenario = load_scenario(args.scenario) if args.scenario is not None else None
    except CarpushError as err:
        print(f"carpush view: {err}", file=sys.stderr)
        return 2
    with zenoh.open(cfg) as session:
        try:
            with serve_fleet(session, args.fleet, args.port, scenario) as view:
                print(f"serving fleet {args.fleet} on ws://127.0.0.1:{view.port}", flush=True)
                watch_fleet_traffic(
                    stop.event, args.duration, lambda: view.received, "view", args.fleet
                )
                log.info("sent %d messages", view.counts["sent"])
        except CarpushError as err:
            print(f"carpush view: {err}", file=sys.stderr)
            return 1
    if view.received == 0 and not args.allow_empty:
        print(
            f"carpush view: nothing of fleet {args.fleet!r} arrived (check --fleet and the "
            "credentials; --allow-empty exits 0 all the same)",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
