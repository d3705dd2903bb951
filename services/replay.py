"""Replay a recording into a fleet, or show it: ``carpush replay``.

:func:`replay` republishes the recorded wire bytes with their recorded spacing (optionally into
another fleet, :func:`retarget`); ``--plot`` draws the driven paths, ``--video``/``--viewer``
pose the recorded states in MuJoCo (``services.replay_view``).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import threading
import time
from pathlib import Path

import zenoh

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from services import transport
from services.recording import (
    RecordedMessage,
    load_recording,
    recorded_trials,
    scenario_of,
    summary,
)

log = logging.getLogger("carpush.replay")


def retarget(topic: str, old_fleet: str, new_fleet: str) -> str:
    """``topic`` moved from fleet ``old_fleet`` to ``new_fleet`` (data keys only)."""
    old_root = keys.fleet_root(old_fleet)
    if new_fleet == old_fleet or not (topic == old_root or topic.startswith(old_root + "/")):
        return topic
    return keys.fleet_root(new_fleet) + topic[len(old_root) :]


def replay(
    session: zenoh.Session,
    messages: list[RecordedMessage],
    old_fleet: str,
    new_fleet: str,
    rate: float,
    stop: threading.Event | None = None,
) -> int:
    """Republish the recorded msgpack messages in the order they were received, with their
    spacing divided by ``rate`` (``rate <= 0``: as fast as possible). Returns how many were
    published."""
    data = sorted((m for m in messages if m.encoding == "msgpack"), key=lambda m: m.said_ns)
    if not data:
        return 0
    publishers: dict[str, zenoh.Publisher] = {}
    t0_rec, t0_wall = data[0].said_ns, time.monotonic()
    sent = 0
    try:
        for m in data:
            if stop is not None and stop.is_set():
                break
            if rate > 0:
                due = t0_wall + (m.said_ns - t0_rec) * 1e-9 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            topic = retarget(m.topic, old_fleet, new_fleet)
            if topic not in publishers:
                publishers[topic] = session.declare_publisher(topic)
            publishers[topic].put(m.data)
            sent += 1
    finally:
        for pub in publishers.values():
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()
    return sent


def save_replay_figure(
    path: Path, metadata: dict[str, dict[str, str]], messages: list[RecordedMessage]
) -> None:
    """Driven object and car paths of each recorded trial (its own colour), the planned path,
    over the recorded scenario's arena."""
    from services.report import draw_figure

    trials = recorded_trials(messages)
    if not any(t.object_path for t in trials):
        raise CarpushError("the recording holds no object states to plot")
    meta = metadata.get("carpush", {})
    scenario = scenario_of(meta)
    name = meta.get("scenario") or (scenario.name if scenario is not None else "recorded run")
    draw_figure(scenario, trials, path, title=f"{name} (recording, fleet {meta.get('fleet', '?')})")


def replay_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="carpush replay",
        description="Replay an MCAP recording over zenoh, or look at it: --info, --plot, "
        "--video, --viewer (these rebuild the scene from the recorded states, no simulation). "
        "Files cut short by a crash are read up to their last whole chunk.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "recording", type=Path, help="MCAP file written by carpush record or carpush run"
    )
    parser.add_argument(
        "--rate", type=float, default=1.0, help="speed factor (0: as fast as possible)"
    )
    parser.add_argument("--info", action="store_true", help="print the channels and exit")
    parser.add_argument(
        "--plot", type=Path, default=None, help="draw the driven paths to this PNG and exit"
    )
    parser.add_argument(
        "--video",
        type=Path,
        default=None,
        metavar="OUT.mp4",
        help="render the recorded states in MuJoCo to a video (.mp4, .gif or a folder) and exit",
    )
    parser.add_argument(
        "--viewer", action="store_true", help="play the recorded states in MuJoCo's viewer"
    )
    parser.add_argument("--trial", type=int, default=None, help="--video/--viewer: only trial K")
    parser.add_argument("--to-fleet", default=None, help="republish under this fleet name instead")
    transport.add_transport_args(parser)
    args = parser.parse_args(argv)
    try:
        rec = load_recording(args.recording)
    except CarpushError as err:  # missing, unreadable or not MCAP: bad input
        print(f"carpush replay: {err}", file=sys.stderr)
        return 2
    metadata, messages = rec.metadata, rec.messages
    if args.info or args.plot or args.video or args.viewer:
        if args.info:
            print(summary(rec))
        try:
            if args.plot:
                save_replay_figure(args.plot, metadata, messages)
                print(f"wrote {args.plot}")
            if args.video or args.viewer:
                from carpush_common.sim.render import display_available
                from services.replay_view import play

                if args.viewer and not display_available():
                    raise CarpushError(
                        "no display: the interactive viewer needs DISPLAY or WAYLAND_DISPLAY; "
                        f"write a video instead: carpush replay {args.recording} --video out.mp4"
                    )

                wrote = play(rec, video=args.video, viewer=args.viewer, trial=args.trial)
                if wrote is not None:
                    print(f"wrote {wrote}")
        except CarpushError as err:
            print(f"carpush replay: {err}", file=sys.stderr)
            return 1
        return 0
    try:
        old_fleet = keys.check_fleet(metadata.get("carpush", {}).get("fleet", args.fleet))
        new_fleet = keys.check_fleet(args.to_fleet or old_fleet)
        cfg = transport.config_from_args(args)
    except CarpushError as err:
        print(f"carpush replay: {err}", file=sys.stderr)
        return 2
    transport.setup_logging("replay")
    stop = transport.StopFlag().install()
    with zenoh.open(cfg) as session:
        sent = replay(session, messages, old_fleet, new_fleet, args.rate, stop.event)
    log.info("replayed %d messages from %s on fleet %s", sent, args.recording, new_fleet)
    return 0
