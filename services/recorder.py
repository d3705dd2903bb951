"""The recorder: a fleet's traffic to an MCAP file (``carpush record``), and ``carpush recover``.

:func:`record_fleet` subscribes to every sample and liveliness change of one fleet and writes
them with :class:`services.recording.McapRecorder` (the file format is described there).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import zenoh

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from services import transport
from services.foxglove_channels import (
    FoxgloveConverter,
    add_scene_args,
    watch_fleet_traffic,
)
from services.recording import McapRecorder, recover, scenario_of

log = logging.getLogger("carpush.recorder")


@contextlib.contextmanager
def record_fleet(
    session: zenoh.Session,
    fleet: str,
    path: Path,
    metadata: dict[str, str] | None = None,
    decoded_json: bool = False,
    foxglove: bool = True,
) -> Iterator[McapRecorder]:
    """Record every sample under ``carpush/<fleet>/**`` and every liveliness change to ``path``
    (with the decoded Foxglove channels unless ``foxglove`` is False)."""
    t0 = time.time_ns()
    meta = {"fleet": fleet, "started_unix_ns": str(t0), **(metadata or {})}
    converter = FoxgloveConverter(fleet, scenario_of(meta), t0) if foxglove else None
    with McapRecorder(path, meta, decoded_json, converter) as rec:

        def on_data(sample: zenoh.Sample) -> None:
            rec.put(str(sample.key_expr), "msgpack", transport.payload_bytes(sample))

        def on_token(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            rec.put(str(sample.key_expr), "json", json.dumps({"alive": alive}).encode())

        data_sub = session.declare_subscriber(keys.fleet_all(fleet), on_data)
        token_sub = session.liveliness().declare_subscriber(
            keys.alive_all(fleet), on_token, history=True
        )
        try:
            yield rec
        finally:
            for sub in (data_sub, token_sub):
                with contextlib.suppress(zenoh.ZError):
                    sub.undeclare()


def record_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="carpush record",
        description="Record a fleet's traffic to MCAP (carpush run prints its fleet's name). "
        "The file is flushed every half second: after a crash, `carpush recover` completes it.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--out", type=Path, required=True, help="MCAP file to write")
    add_scene_args(parser)
    parser.add_argument(
        "--json", action="store_true", help="also add schemaless <key>#json twins of every channel"
    )
    parser.add_argument(
        "--wire-only", action="store_true", help="no decoded (Foxglove) channels, wire bytes only"
    )
    transport.add_transport_args(parser)
    args = parser.parse_args(argv)
    transport.setup_logging("record")
    stop = transport.StopFlag().install()
    meta: dict[str, str] = {}
    try:
        cfg = transport.config_from_args(args)
        if args.scenario is not None:
            from carpush_common.config import load_scenario

            scenario = load_scenario(args.scenario)
            meta = {"scenario": scenario.name, "scenario_toml": args.scenario.read_text()}
    except CarpushError as err:
        print(f"carpush record: {err}", file=sys.stderr)
        return 2
    try:
        out = args.out.open("wb")
        out.close()
    except OSError as err:
        print(f"carpush record: cannot write {args.out}: {err.strerror}", file=sys.stderr)
        return 2
    with (
        zenoh.open(cfg) as session,
        record_fleet(
            session,
            args.fleet,
            args.out,
            meta,
            decoded_json=args.json,
            foxglove=not args.wire_only,
        ) as rec,
    ):
        log.info("recording fleet %s to %s", args.fleet, args.out)
        watch_fleet_traffic(
            stop.event, args.duration, lambda: rec.counts["messages"], "record", args.fleet
        )
    if rec.failed is not None:
        errors = rec.counts["write_errors"] + rec.counts["flush_errors"]
        log.error(
            "the recording %s failed: %s (%d writes failed; %d messages written before)",
            args.out,
            rec.failed,
            errors,
            rec.counts["messages"],
        )
        return 1
    log.info("wrote %d messages to %s", rec.counts["messages"], args.out)
    if rec.counts["messages"] == 0 and not args.allow_empty:
        print(
            f"carpush record: nothing of fleet {args.fleet!r} arrived: {args.out} is empty "
            "(check --fleet and the credentials; --allow-empty accepts an empty recording)",
            file=sys.stderr,
        )
        return 1
    return 0


def recover_main(argv: list[str] | None = None) -> int:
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
