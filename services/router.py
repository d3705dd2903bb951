"""``carpush router``: a Zenoh router in Python for fleets spread over several machines.

Services on other machines then run with ``--mode client --connect tcp/ROUTER_HOST:7447``.
Listens on tcp/127.0.0.1:7447 unless told otherwise (``--listen tcp/0.0.0.0:7447`` to accept
other machines; secure it with a json5 file, see docs/real-cars.md and deploy/zenoh/).
"""

from __future__ import annotations

import sys

import zenoh

from services import transport


def main(argv: list[str] | None = None) -> int:
    parser = transport.cli_parser("carpush router", __doc__, full=True)
    transport.add_transport_args(parser)
    parser.add_argument("--verbose", action="store_true", help="log at debug level")
    args = parser.parse_args(argv)
    log = transport.setup_logging("router", args.verbose)
    stop = transport.StopFlag().install()
    cfg = transport.build_config("router", args.connect, args.listen, args.zenoh_config)
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as err:
        log.error("cannot start the router: %s", err)
        return 1
    with session:
        log.info("router %s listening on %s", session.zid(), cfg.get_json("listen/endpoints"))
        print("READY", flush=True)
        stop.event.wait()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
