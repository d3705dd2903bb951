"""``carpush view --fleet NAME``: a live Foxglove WebSocket view of a running fleet.

Subscribes to the fleet's data keys and serves the same decoded channels a recording carries
(``services.foxglove_channels``: JSON per message, ``/scene``, ``/tf``) on a Foxglove WebSocket
server (foxglove-sdk). Open Foxglove, "Open connection", ``ws://127.0.0.1:8765``, and load the
layout ``deploy/foxglove/carpush-layout.json``. ``carpush run --foxglove [PORT]`` starts the same
view for its fleet. Decoding runs on one worker thread fed by a bounded queue (a flood is
dropped and counted, never queued without bound).
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Iterator
from typing import Any

import zenoh

from carpush_common.config import Scenario
from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from services import transport
from services.foxglove_channels import FoxgloveConverter

QUEUE_SIZE = 4096  # samples waiting to be decoded, at most


class FoxgloveView:
    """A Foxglove WebSocket server showing fleet ``fleet``; feed it wire samples with
    :meth:`put` (any thread). ``port`` 0 picks a free port (see :attr:`port`)."""

    def __init__(self, fleet: str, scenario: Scenario | None, port: int, host: str = "127.0.0.1"):
        import foxglove

        self._foxglove = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name=f"carpush fleet {fleet}", host=host, port=port, context=self.context
        )
        self.port: int = self.server.port
        self.converter = FoxgloveConverter(fleet, scenario, time.time_ns())
        self._channels: dict[str, Any] = {}
        self._queue: queue.Queue[tuple[str, bytes] | None] = queue.Queue(QUEUE_SIZE)
        self.counts = {"sent": 0, "dropped": 0}  # decoding failures: converter.counts
        self.received = 0  # samples of the fleet handed to put, sent or not
        self._thread = threading.Thread(target=self._run, name="foxglove-view", daemon=True)
        self._thread.start()
        self._closed = False

    def put(self, key: str, data: bytes) -> None:
        self.received += 1
        try:
            self._queue.put_nowait((key, data))
        except queue.Full:
            self.counts["dropped"] += 1

    def _channel(self, topic: str, schema: Any, encoding: str) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            fg = self._foxglove
            ch = fg.Channel(
                topic,
                schema=fg.Schema(name=schema.name, encoding=schema.encoding, data=schema.data),
                message_encoding=encoding,
                context=self.context,
            )
            self._channels[topic] = ch
        return ch

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            key, data = item
            decoded = self.converter.convert_counted(key, data)
            for d in decoded:
                self._channel(d.topic, d.schema, d.encoding).log(d.data, log_time=d.log_time_ns)
                self.counts["sent"] += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join(5)
        self.server.stop()

    def __enter__(self) -> FoxgloveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def serve_fleet(
    session: zenoh.Session, fleet: str, port: int, scenario: Scenario | None = None
) -> Iterator[FoxgloveView]:
    """Serve fleet ``fleet`` (seen from ``session``) on a Foxglove WebSocket at ``port``."""
    try:
        view = FoxgloveView(fleet, scenario, port)
    except Exception as err:  # the SDK raises its own error type when the port is taken
        raise CarpushError(f"cannot serve Foxglove on port {port}: {err}") from None
    with view:
        sub = session.declare_subscriber(
            keys.fleet_all(fleet),
            lambda s: view.put(str(s.key_expr), transport.payload_bytes(s)),
        )
        try:
            yield view
        finally:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
