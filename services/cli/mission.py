"""``carpush mission COMMAND``: the fleet's missions, for operators.

Commands:
  start    ask the coordinator for a mission (``--goal X,Y,TH``, ``--watch`` to follow it)
  watch    follow a mission: a line per leg, distance to goal, each car, the lease
  abort    the fleet's emergency stop with a reason: every car stops, the mission fails
  status   the last mission's fate: from the coordinator's durable record (offline; the
           default), or ``--live`` from the coordinator itself (a query on mission/status).

Exit status: ``status`` 0 a mission was found and shown, 1 no mission recorded, no record at
that path, or no coordinator answered; ``start``, ``watch`` and ``abort``: see
:mod:`services.mission_ops` (0 accepted / done / confirmed, 1 refused or nothing heard, 3 the
watched mission failed); every command 2 for bad arguments or zenoh settings.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from carpush_common.errors import CarpushError
from carpush_common.mission.record import Transition, utc_text
from services import flags, mission_ops, transport
from services.cli import estop
from services.flags import add_membership_args

EXIT_OK, EXIT_NOT_FOUND, EXIT_BAD_INPUT = 0, 1, 2
LIVE_TIMEOUT = 3.0  # s a live query waits for the coordinator


def parser() -> argparse.ArgumentParser:
    p = transport.cli_parser("carpush mission", __doc__, full=True)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True, help="what to do")
    st = sub.add_parser(
        "status",
        help="the last mission's fate (durable record, or --live)",
        description="The last mission's fate and every transition recorded for it, from the "
        "coordinator's record (offline), or the coordinator's own answer (--live).",
        formatter_class=transport.HelpFormatter,
    )
    st.add_argument(
        "--mission-db",
        type=Path,
        default=None,
        metavar="PATH",
        help="the coordinator's record (default as the coordinator's: "
        "$CARPUSH_STATE_DIR/missions-FLEET.sqlite)",
    )
    st.add_argument("--mission", default=None, help="this mission instead of the last one")
    st.add_argument("--live", action="store_true", help="ask the running coordinator instead")
    st.add_argument("--json", action="store_true", help="print JSON instead of text")
    flags.add_transport_args(st)
    add_membership_args(st)

    def common(q: argparse.ArgumentParser) -> None:
        flags.add_transport_args(q)
        add_membership_args(q)

    mission_ops.add_commands(sub, common)
    return p


def _offline(args: argparse.Namespace) -> tuple[int, dict[str, Any]]:
    from services.mission_store import MissionStore, default_path

    path = args.mission_db or default_path(args.fleet)
    with MissionStore(path, readonly=True) as store:
        history = store.history(args.mission)
    if not history:
        which = f"mission {args.mission}" if args.mission else "mission"
        return EXIT_NOT_FOUND, {"error": f"no {which} recorded in {path}"}
    last = history[-1]
    return EXIT_OK, {
        "source": str(path),
        "mission": last.mission,
        "state": last.state,
        "reason": last.reason,
        "since": utc_text(last.wall),
        "transitions": [_transition(t) for t in history],
    }


def _transition(t: Transition) -> dict[str, Any]:
    return {"state": t.state, "reason": t.reason, "at": utc_text(t.wall), "by": t.coordinator}


def _live(args: argparse.Namespace) -> tuple[int, dict[str, Any]]:
    import zenoh

    from carpush_common.fleet import keys
    from carpush_common.fleet import messages as msg
    from carpush_common.fleet.membership import Members
    from services.fleet_link import FleetLink, load_secret

    cfg = transport.config_from_args(args)
    secret = load_secret(args.fleet_secret_file)
    log = transport.setup_logging("mission")
    with zenoh.open(cfg) as session:
        link = FleetLink(session, args.fleet, "operator", secret, Members(msg.MAX_CARS), log)
        try:
            replies = link.query_answered(keys.mission_status(args.fleet), b"", LIVE_TIMEOUT)
        finally:
            link.close()
    for rx in replies:
        st = msg.MissionStatus.decode(rx.payload)
        if st.mission == "none":
            return EXIT_NOT_FOUND, {"error": f"the coordinator of {args.fleet}: {st.reason}"}
        return EXIT_OK, {
            "source": f"coordinator of fleet {args.fleet}",
            "mission": st.mission,
            "state": st.state,
            "reason": st.reason,
            "segment": st.segment,
            "n_segments": st.n_segments,
            "t": st.t,
        }
    return EXIT_NOT_FOUND, {
        "error": f"no coordinator of fleet {args.fleet} answered within {LIVE_TIMEOUT:g} s"
    }


def _show(out: dict[str, Any]) -> str:
    head = f"mission {out['mission']}: {out['state']}"
    if out.get("reason"):
        head += f" ({out['reason']})"
    lines = [head, f"  from {out['source']}"]
    for t in out.get("transitions", []):
        why = f": {t['reason']}" if t["reason"] else ""
        lines.append(f"  {t['at']}  {t['state']}{why}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if args.command in ("start", "watch", "abort"):
        run = {"start": mission_ops.start, "watch": mission_ops.watch, "abort": estop.engage}
        try:
            return run[args.command](args)
        except CarpushError as err:
            print(f"carpush mission {args.command}: {err}", file=sys.stderr)
            return EXIT_BAD_INPUT
    try:
        code, out = _live(args) if args.live else _offline(args)
    except CarpushError as err:
        from services.mission_store import StoreError

        code = EXIT_NOT_FOUND if isinstance(err, StoreError) else EXIT_BAD_INPUT
        out = {"error": str(err)}
    if args.json:
        print(json.dumps(out, indent=1))
    elif code == EXIT_OK:
        print(_show(out))
    else:
        print(f"carpush mission {args.command}: {out['error']}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
