"""``carpush router``: a Zenoh router in Python for fleets spread over several machines.

Services on other machines then run with ``--mode client --connect tcp/ROUTER_HOST:7447``.
Listens on tcp/127.0.0.1:7447 unless told otherwise. A router that listens or connects beyond
this machine's loopback refuses to start without a secure configuration (TLS listeners, mutual
TLS, access control: ``carpush zenoh-config``, docs/security.md) unless ``--insecure`` is given.
"""

from __future__ import annotations

import sys

import zenoh

from carpush_common.errors import CarpushError
from services import flags, transport


def main(argv: list[str] | None = None) -> int:
    parser = transport.cli_parser("carpush router", __doc__, full=True)
    flags.add_transport_args(parser)
    flags.add_insecure_arg(parser)
    parser.add_argument("--verbose", action="store_true", help="log at debug level")
    args = parser.parse_args(argv)
    log = transport.setup_logging("router", args.verbose)
    stop = transport.StopFlag().install()
    try:
        cfg = transport.build_config(
            "router", args.connect, args.listen, args.zenoh_config, args.credentials
        )
        off_machine = transport.talks_off_machine(cfg)
        transport.require_secure(cfg, "carpush router", args.insecure, log, off_machine)
    except CarpushError as err:
        log.error("%s", err)
        return 2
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
