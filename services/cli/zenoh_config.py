"""``carpush zenoh-config``: write a real fleet's zenoh configurations (``services.zenoh_config``)."""

from __future__ import annotations

import sys
from pathlib import Path

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys, security
from services import transport
from services.zenoh_config import flow_table, permission_table, write_configs


def main(argv: list[str] | None = None) -> int:
    p = transport.cli_parser("carpush zenoh-config", __doc__)
    p.add_argument("--fleet", default="lab", help="fleet name (keys under carpush/FLEET)")
    p.add_argument("--cars", type=int, default=2, help="cars 0..N-1")
    p.add_argument(
        "--certs",
        default="/etc/carpush/certs",
        metavar="DIR",
        help="where ca.crt and ROLE.key/ROLE.crt are on each machine",
    )
    p.add_argument(
        "--router",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="the router as the clients reach it, e.g. tls/192.168.1.10:7447 (repeatable); its "
        "host must be in the router's certificate (make-certs.sh --router-host)",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"the router's listeners (default tls/0.0.0.0:{security.ROUTER_PORT})",
    )
    p.add_argument("--out", type=Path, default=None, help="directory for the json5 files")
    p.add_argument("--table", action="store_true", help="print the role/permission table")
    p.add_argument(
        "--flows", action="store_true", help="print the fleet's keys: who sends, who receives"
    )
    args = p.parse_args(argv)
    try:
        keys.check_fleet(args.fleet)
        security.roles(args.cars)
        if args.flows:
            sys.stdout.write(flow_table())
            return 0
        if args.table:
            sys.stdout.write(permission_table(args.fleet, args.cars))
            return 0
        if args.out is None or not args.router:
            raise CarpushError("give --out DIR and --router tls/HOST:PORT (or --table)")
        endpoints = [*args.router, *(args.listen or [])]
        bad = [e for e in endpoints if security.endpoint_host(e) and e.split("/", 1)[0] != "tls"]
        if bad:
            raise CarpushError(f"endpoints must be tls/HOST:PORT, got {', '.join(bad)}")
        written = write_configs(
            args.out,
            args.fleet,
            args.cars,
            args.certs,
            args.router,
            args.listen or [f"tls/0.0.0.0:{security.ROUTER_PORT}"],
            " ".join(sys.argv[1:] if argv is None else argv),
        )
    except CarpushError as err:
        print(f"carpush zenoh-config: {err}", file=sys.stderr)
        return 2
    print(
        f"wrote {len(written)} configurations to {args.out}: {', '.join(w.name for w in written)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
