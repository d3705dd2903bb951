"""``carpush mission start | watch | abort``: an operator's mission on any fleet, simulated or
real, without Python. ``status`` lives in :mod:`services.cli.mission`.

- ``start``: ask the fleet's coordinator for a mission (the scenario's goal, or ``--goal``);
  ``--watch`` then follows it to its end.
- ``watch``: a line per change of the mission's state or segment, and a line every ``--every``
  s: distance to the goal (the planned path's end), each car's state and whether the mission's
  lease is live; on a terminal the last line is a progress bar redrawn in place.
- ``abort``: the fleet's emergency stop with a reason (``carpush estop``): every car stops and
  the coordinator fails the mission with that reason.

Exit status: ``start`` 0 accepted (with ``--watch``: as ``watch``), 1 refused or no coordinator
answered; ``watch`` 0 the mission ended done, 3 it failed, 1 nothing heard of it within
``--wait`` s or ``--timeout`` passed; ``abort`` as ``carpush estop`` (0 confirmed, 1 not
confirmed); every command 2 for bad arguments or zenoh settings, 130 after Ctrl-C.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, TextIO

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg

EXIT_OK, EXIT_NOT_FOUND, EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
FINAL_STATES = ("done", "failed")
LEASE_LIVE_S = 0.5  # s since the last live heartbeat for the watch to call the lease live
START_TIMEOUT = 10.0  # s for the coordinator to answer a mission request


def add_commands(sub: Any, common: Any) -> None:
    """The ``start``, ``watch`` and ``abort`` subparsers; ``common(parser)`` adds the zenoh and
    membership flags every command shares."""
    st = sub.add_parser(
        "start",
        help="start a mission (the scenario's goal or --goal)",
        description="Ask the fleet's coordinator for a mission; --watch follows it to its end.",
    )
    st.add_argument("--mission", default=None, help="mission id (default: op-<unix time>)")
    st.add_argument("--goal", default=None, metavar="X,Y,TH", help="object goal (m, m, rad)")
    mode = st.add_mutually_exclusive_group()
    mode.add_argument("--feedback", dest="feedback", action="store_true", default=None)
    mode.add_argument("--open-loop", dest="feedback", action="store_false")
    st.add_argument("--watch", action="store_true", help="then follow it (as mission watch)")
    _watch_args(st)
    common(st)
    wa = sub.add_parser(
        "watch",
        help="follow a mission: a line per leg, cars and lease",
        description="Follow the fleet's mission (or --mission ID) until it ends.",
    )
    wa.add_argument("--mission", default=None, help="this mission (default: the next one heard)")
    _watch_args(wa)
    common(wa)
    ab = sub.add_parser(
        "abort",
        help="stop the mission: the fleet's emergency stop with a reason",
        description="Engage the fleet's emergency stop (carpush estop): every car stops and the "
        "mission fails with the reason.",
    )
    ab.add_argument("--reason", default="aborted by the operator", help="why (in the failure)")
    ab.add_argument("--timeout", type=float, default=3.0, help="s to wait for the confirmation")
    common(ab)


def _watch_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--every", type=float, default=1.0, help="s between progress lines")
    p.add_argument("--wait", type=float, default=10.0, help="s to wait for the first status")
    p.add_argument("--timeout", type=float, default=0.0, help="s to follow at most (0: no limit)")


def parse_goal(text: str | None) -> tuple[float, float, float] | None:
    """``X,Y,TH`` (m, m, rad) as a pose; CarpushError when it is not three finite numbers."""
    if text is None:
        return None
    try:
        x, y, th = (float(v) for v in text.split(","))
    except ValueError:
        raise CarpushError(f"--goal must be X,Y,TH (m, m, rad), got {text!r}") from None
    if not all(math.isfinite(v) for v in (x, y, th)):
        raise CarpushError(f"--goal must be finite, got {text!r}")
    return (x, y, th)


# ------------------------------------------------------------------------------------------------
# what the watch knows (pure: fed by the fleet link's handlers, read by the printer)


@dataclass
class MissionView:
    """The watched mission as the operator sees it: its last status, the goal (the last planned
    path's end), each car's last status, and when the lease was last heard live (monotonic s)."""

    mission: str | None = None
    status: msg.MissionStatus | None = None
    goal: tuple[float, float, float] | None = None
    cars: dict[int, msg.CarStatus] = field(default_factory=dict)
    lease_at: float = -math.inf
    lease: int = 0

    def on_status(self, st: msg.MissionStatus) -> bool:
        """Take a status; True when it changed the state or segment (worth a line)."""
        if self.mission is None:
            self.mission = st.mission
        if st.mission != self.mission:
            return False
        if len(st.planned_path):
            end = st.planned_path[-1]
            self.goal = (float(end[0]), float(end[1]), float(end[2]))
        old = self.status
        self.status = st
        return old is None or (old.state, old.segment, old.reason) != (
            st.state,
            st.segment,
            st.reason,
        )

    def on_heartbeat(self, hb: msg.MissionHeartbeat, at: float) -> None:
        if hb.mission == self.mission and hb.live:
            self.lease_at, self.lease = at, hb.lease

    @property
    def final(self) -> bool:
        return self.status is not None and self.status.state in FINAL_STATES

    def distance(self) -> float | None:
        """The measured object's distance (m) to the goal, when both are known."""
        if self.status is None or self.goal is None:
            return None
        x, y, _ = self.status.object_pose
        return math.hypot(x - self.goal[0], y - self.goal[1])

    def line(self, now: float) -> str:
        """One progress line: state, segment, distance, each car, the lease."""
        st = self.status
        if st is None:
            return "waiting for the mission's first status"
        seg = f"segment {st.segment + 1}/{st.n_segments}" if st.n_segments else "no plan yet"
        dist = self.distance()
        parts = [f"mission {st.mission}: {st.state}", seg]
        if dist is not None:
            parts.append(f"{dist:.3f} m to goal")
        if st.reason:
            parts.append(st.reason)
        cars = " ".join(f"car{i} {c.state}" for i, c in sorted(self.cars.items()))
        if cars:
            parts.append(cars)
        if not self.final:
            live = now - self.lease_at <= LEASE_LIVE_S
            parts.append(f"lease {self.lease} live" if live else "no live lease")
        return "; ".join(parts)

    def bar(self, width: int = 20) -> str:
        """A text progress bar over the plan's segments."""
        st = self.status
        if st is None or not st.n_segments:
            return "[" + " " * width + "]"
        done = 1.0 if st.state == "done" else max(0, st.segment) / st.n_segments
        n = round(done * width)
        return "[" + "#" * n + " " * (width - n) + "]"


# ------------------------------------------------------------------------------------------------
# the commands


def _session(args: argparse.Namespace) -> tuple[Any, Any]:
    """The zenoh configuration and the fleet secret of the command's flags."""
    from services import transport
    from services.fleet_link import load_secret

    return transport.config_from_args(args), load_secret(args.fleet_secret_file)


def start(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    import zenoh

    from carpush_common.fleet.membership import Members
    from services import transport
    from services.fleet_link import FleetLink

    goal = parse_goal(args.goal)
    mission = args.mission or f"op-{int(time.time())}"
    request = msg.MissionRequest(mission=msg.clean_text(mission), goal=goal, feedback=args.feedback)
    cfg, secret = _session(args)
    log = transport.setup_logging("mission")
    with zenoh.open(cfg) as session:
        link = FleetLink(session, args.fleet, "operator", secret, Members(msg.MAX_CARS), log)
        try:
            replies = link.query_answered(keys.mission(args.fleet), request.encode(), START_TIMEOUT)
        finally:
            link.close()
    for rx in replies:
        st = msg.MissionStatus.decode(rx.payload)
        if st.state == "failed":
            print(f"carpush mission start: {mission} refused: {st.reason}", file=sys.stderr)
            return EXIT_NOT_FOUND
        print(f"mission {st.mission} {st.state} by the coordinator of fleet {args.fleet}", file=out)
        if args.watch:
            args.mission = st.mission
            return watch(args, out)
        return EXIT_OK
    print(
        f"carpush mission start: no coordinator of fleet {args.fleet} answered within "
        f"{START_TIMEOUT:g} s (check --fleet, the connection and the credentials)",
        file=sys.stderr,
    )
    return EXIT_NOT_FOUND


def watch(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    import zenoh

    from carpush_common.fleet.membership import Members
    from services import transport
    from services.fleet_link import FleetLink, Received

    if args.every <= 0 or args.wait <= 0 or args.timeout < 0:
        raise CarpushError("--every and --wait must be > 0 s, --timeout >= 0 s")
    cfg, secret = _session(args)
    log = transport.setup_logging("mission")
    view = MissionView(mission=args.mission)
    changed = threading.Event()
    lock = threading.Lock()
    tty = out.isatty()
    stop = transport.StopFlag().install()
    with zenoh.open(cfg) as session:
        link = FleetLink(session, args.fleet, "operator", secret, Members(msg.MAX_CARS), log)

        def on_status(rx: Received) -> None:
            st = link.drops.decode_payload(msg.MissionStatus, rx.key, rx.payload)
            if st is not None:
                with lock:
                    if view.on_status(st):
                        changed.set()

        def on_car(rx: Received) -> None:
            cs = link.drops.decode_payload(msg.CarStatus, rx.key, rx.payload)
            if cs is not None:
                with lock:
                    view.cars[cs.car] = cs

        def on_heartbeat(rx: Received) -> None:
            hb = link.drops.decode_payload(msg.MissionHeartbeat, rx.key, rx.payload)
            if hb is not None:
                with lock:
                    view.on_heartbeat(hb, rx.at)

        link.subscribe(keys.mission_status(args.fleet), on_status, capacity=64)
        link.subscribe(keys.car_status_all(args.fleet), on_car, capacity=256)
        link.subscribe(keys.mission_heartbeat(args.fleet), on_heartbeat, capacity=256)
        link.start()
        which = f"mission {args.mission}" if args.mission else "the next mission"
        print(f"watching {which} of fleet {args.fleet}", file=sys.stderr, flush=True)
        code = _follow(args, view, lock, changed, stop.event, out, tty)
        link.close()
    return code


def _follow(
    args: argparse.Namespace,
    view: MissionView,
    lock: threading.Lock,
    changed: threading.Event,
    stop: threading.Event,
    out: TextIO,
    tty: bool,
) -> int:
    t0 = time.monotonic()
    next_line = t0
    while not stop.is_set():
        now = time.monotonic()
        with lock:
            heard, final, line, bar = (
                view.status is not None,
                view.final,
                view.line(now),
                view.bar(),
            )
        if not heard and now - t0 > args.wait:
            which = f"mission {args.mission}" if args.mission else "a mission"
            print(
                f"carpush mission watch: nothing heard of {which} on fleet {args.fleet} within "
                f"{args.wait:g} s (check --fleet, the connection and the credentials)",
                file=sys.stderr,
            )
            return EXIT_NOT_FOUND
        if heard and (changed.is_set() or now >= next_line or final):
            changed.clear()
            next_line = now + args.every
            if tty:
                out.write(f"\r\x1b[2K{bar} {line}" + ("\n" if final else ""))
            else:
                out.write(line + "\n")
            out.flush()
        if final:
            with lock:
                state = view.status.state if view.status is not None else "failed"
            return EXIT_OK if state == "done" else EXIT_FAILED
        if args.timeout and now - t0 > args.timeout:
            print(f"carpush mission watch: still running after {args.timeout:g} s", file=sys.stderr)
            return EXIT_NOT_FOUND
        changed.wait(min(0.1, max(0.0, next_line - time.monotonic())) or 0.05)
    print("carpush mission watch: interrupted (the mission goes on)", file=sys.stderr)
    return EXIT_INTERRUPTED
