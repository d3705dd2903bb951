"""``carpush replay``: republish a recording into a fleet (``services.replay``), or ``--info``, ``--plot``, ``--video``, ``--viewer``."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import zenoh

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from services import flags, transport
from services.recording import (
    load_recording,
    summary,
)
from services.replay import replay, save_replay_figure

log = logging.getLogger("carpush.replay")


def main(argv: list[str] | None = None) -> int:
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
    flags.add_transport_args(parser)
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
