"""The recorder: a fleet's traffic to an MCAP file (``carpush record``), and ``carpush recover``.

:func:`record_fleet` subscribes to every sample and liveliness change of one fleet and writes
them with :class:`services.recording.McapRecorder` (the file format is described there).
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator
from pathlib import Path

import zenoh

from carpush_common.fleet import keys
from services import transport
from services.foxglove_channels import (
    FoxgloveConverter,
)
from services.recording import McapRecorder, scenario_of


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
