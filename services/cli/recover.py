"""``carpush recover``: complete a recording cut short by a crash (``services.recording.recover``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from carpush_common.errors import CarpushError
from services.recording import recover


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="carpush recover",
        description="Rewrite a recording cut short by a crash (no summary, no footer) as a "
        "complete MCAP file, keeping everything up to its last whole chunk.",
    )
    parser.add_argument("recording", type=Path, help="the damaged MCAP file")
    parser.add_argument(
        "--out", type=Path, default=None, help="where to write (default: FILE.recovered.mcap)"
    )
    args = parser.parse_args(argv)
    dst = args.out or args.recording.with_suffix(".recovered.mcap")
    try:
        rec = recover(args.recording, dst)
    except CarpushError as err:  # the recording could not be read: bad input
        print(f"carpush recover: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"carpush recover: cannot write {dst}: {err.strerror}", file=sys.stderr)
        return 1
    state = "was cut short" if rec.truncated else "was complete"
    print(f"carpush recover: {args.recording} {state}; wrote {len(rec.messages)} messages to {dst}")
    return 0
