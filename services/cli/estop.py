"""``carpush estop``: engage the fleet's emergency stop, now, from anywhere on the network.

Publishes an ``EmergencyStop`` (engaged) on ``carpush/<fleet>/estop`` every 0.1 s until the
coordinator confirms it (it re-asserts the stop itself, every 0.2 s) or ``--timeout`` s pass.
The simulator, every onboard adapter and every controller latch it on arrival, whoever sent it
(stopping is always honoured); only the coordinator releases it, as it starts a new mission.
There is no release here on purpose.

Exit status: 0 engaged and confirmed by the coordinator; 1 sent, but no coordinator confirmed it
in time (the latches hold it anyway, if the stop arrived: check the fleet name and the link);
2 bad arguments or zenoh settings.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Members
from services import flags, transport
from services.flags import add_membership_args
from services.fleet_link import FleetLink, Received, load_secret

REPEAT = 0.1  # s between two of our stops while waiting for the confirmation


def main(argv: Sequence[str] | None = None) -> int:
    parser = transport.cli_parser("carpush estop", __doc__, full=True)
    parser.add_argument(
        "--reason", default="operator stop", help="why (shown in the mission's failure)"
    )
    parser.add_argument(
        "--timeout", type=float, default=3.0, help="s to wait for the coordinator to confirm"
    )
    flags.add_transport_args(parser)
    add_membership_args(parser)
    return engage(parser.parse_args(argv))


def engage(args: Any) -> int:
    """Engage the stop of ``args.fleet`` (``args``: the transport and membership flags,
    ``reason``, ``timeout``); the exit status of the module docstring."""
    if not 0.0 < args.timeout < 3600.0:
        print("carpush estop: --timeout must be in (0, 3600) s", file=sys.stderr)
        return 2
    try:
        cfg = transport.config_from_args(args)
        secret = load_secret(args.fleet_secret_file)
        reason = msg.clean_text(args.reason)
    except CarpushError as err:
        print(f"carpush estop: {err}", file=sys.stderr)
        return 2
    log = transport.setup_logging("estop")
    confirmed = threading.Event()
    seen: list[str] = []

    with zenoh.open(cfg) as session:
        link = FleetLink(session, args.fleet, "operator", secret, Members(msg.MAX_CARS), log)
        sent_at = time.monotonic()

        def on_stop(rx: Received) -> None:
            m = link.drops.decode_payload(msg.EmergencyStop, rx.key, rx.payload)
            if m is None or not m.engaged or rx.at < sent_at:
                return
            if rx.role == "coordinator" or (rx.role is None and m.source == "coordinator"):
                seen.append(m.reason)
                confirmed.set()

        link.subscribe(keys.estop(args.fleet), on_stop, capacity=64)
        link.start()
        pub = link.publisher(
            keys.estop(args.fleet), congestion_control=zenoh.CongestionControl.BLOCK
        )
        stop = msg.EmergencyStop(source="operator", reason=reason, t=0.0).encode()
        deadline = sent_at + args.timeout
        sends = 0
        while not confirmed.is_set() and time.monotonic() < deadline:
            pub.put(stop)
            sends += 1
            confirmed.wait(REPEAT)
        link.close()
    if confirmed.is_set():
        print(
            f"emergency stop engaged on fleet {args.fleet}: the coordinator confirmed it "
            f"({seen[0]}); it holds until the coordinator starts a new mission"
        )
        return 0
    print(
        f"emergency stop sent {sends} times to fleet {args.fleet}, but no coordinator confirmed "
        f"it within {args.timeout:g} s. The simulator and the cars' adapters latch a stop on "
        "their own; check that the fleet runs under this --fleet name and that this machine "
        "reaches it (--connect, --mode).",
        file=sys.stderr,
    )
    return 1


if __name__ == "__main__":
    sys.exit(main())
