"""Record a fleet's traffic to MCAP and replay it: ``carpush record`` and ``carpush replay``.

A recording keeps the wire bytes: one MCAP channel per key expression, message encoding
``msgpack`` (schemaless), log time = receipt time (ns since the epoch), so a replay republishes
exactly what was said, when it was said. Liveliness changes are recorded beside the data on
channels named after the token, encoding ``json`` (``{"alive": true|false}``). ``--json`` adds a
decoded twin of every data channel (``<key>#json``) so that tools without msgpack support
(Foxglove) can open the file.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import queue
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import zenoh
from mcap.reader import make_reader
from mcap.writer import Writer

from carpush_common import __version__, keys
from carpush_common.errors import CarpushError, DecodeError
from carpush_common.messages import CarState, ObjectState, decode_any
from services import transport

log = logging.getLogger("carpush.recorder")
PROFILE = "carpush"
JSON_SUFFIX = "#json"


def message_json(data: bytes) -> bytes:
    """The decoded message as JSON bytes (arrays as nested lists); raises DecodeError."""
    msg = decode_any(data)

    def plain(v: Any) -> Any:
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        return v

    body = {f.name: plain(getattr(msg, f.name)) for f in dataclasses.fields(msg)}
    body["type"] = type(msg).__name__
    return json.dumps(body).encode()


class McapRecorder:
    """Writes samples to an MCAP file from a background thread (zenoh callbacks only enqueue).

    Use as a context manager; ``close()`` drains the queue, finishes the file and is safe twice.
    """

    def __init__(self, path: Path, metadata: dict[str, str], decoded_json: bool = False) -> None:
        self.path = path
        self._decoded = decoded_json
        self._stream: BinaryIO = path.open("wb")
        self._writer = Writer(self._stream)
        self._writer.start(profile=PROFILE, library=f"carpush {__version__}")
        self._writer.add_metadata("carpush", metadata)
        self._channels: dict[tuple[str, str], int] = {}
        self._queue: queue.SimpleQueue[tuple[str, str, bytes, int] | None] = queue.SimpleQueue()
        self._sequence = 0
        self.counts = {"messages": 0, "undecodable": 0, "write_errors": 0}
        self.failed: str | None = None  # the last write error, if any
        self._thread = threading.Thread(target=self._drain, name="mcap-writer", daemon=True)
        self._closed = False
        self._thread.start()

    def put(self, topic: str, encoding: str, data: bytes, log_time_ns: int | None = None) -> None:
        """Queue one message; callable from any thread."""
        self._queue.put((topic, encoding, data, log_time_ns or time.time_ns()))

    def _channel(self, topic: str, encoding: str) -> int:
        key = (topic, encoding)
        if key not in self._channels:
            self._channels[key] = self._writer.register_channel(topic, encoding, schema_id=0)
        return self._channels[key]

    def _write(self, topic: str, encoding: str, data: bytes, t_ns: int) -> None:
        self._sequence += 1
        self._writer.add_message(
            self._channel(topic, encoding),
            log_time=t_ns,
            data=data,
            publish_time=t_ns,
            sequence=self._sequence,
        )
        self.counts["messages"] += 1

    def _drain(self) -> None:
        while (item := self._queue.get()) is not None:
            topic, encoding, data, t_ns = item
            try:
                self._write(topic, encoding, data, t_ns)
            except OSError as err:
                # A full disk must not stop the fleet: count what could not be written, say so once.
                self.counts["write_errors"] += 1
                self.failed = str(err)
                if self.counts["write_errors"] == 1:
                    log.error(
                        "cannot write %s: %s; later messages are counted, not written",
                        self.path,
                        err,
                    )
                continue
            if self._decoded and encoding == "msgpack":
                try:
                    self._write(topic + JSON_SUFFIX, "json", message_json(data), t_ns)
                except DecodeError:
                    self.counts["undecodable"] += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join()
        try:
            self._writer.finish()
        except OSError as err:
            self.failed = str(err)
            log.error("cannot finish %s: %s", self.path, err)
        finally:
            with contextlib.suppress(OSError):  # the error was logged; the descriptor closes anyway
                self._stream.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def record_fleet(
    session: zenoh.Session,
    fleet: str,
    path: Path,
    metadata: dict[str, str] | None = None,
    decoded_json: bool = False,
) -> Iterator[McapRecorder]:
    """Record every sample under ``carpush/<fleet>/**`` and every liveliness change to ``path``."""
    meta = {"fleet": fleet, "started_unix_ns": str(time.time_ns()), **(metadata or {})}
    with McapRecorder(path, meta, decoded_json) as rec:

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


@dataclasses.dataclass(frozen=True)
class RecordedMessage:
    topic: str
    encoding: str
    log_time_ns: int
    data: bytes


def read_recording(path: Path) -> tuple[dict[str, dict[str, str]], list[RecordedMessage]]:
    """Metadata records and every message of a recording, in log-time order."""
    try:
        with path.open("rb") as stream:
            reader = make_reader(stream)
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            messages = [
                RecordedMessage(ch.topic, ch.message_encoding, msg.log_time, bytes(msg.data))
                for _, ch, msg in reader.iter_messages(log_time_order=True)
            ]
    except OSError as err:
        raise CarpushError(f"cannot read recording {path}: {err.strerror}") from None
    except Exception as err:  # the mcap reader raises several types for a damaged file
        raise CarpushError(f"{path} is not a readable MCAP file: {err}") from None
    return metadata, messages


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
    """Republish the recorded msgpack messages with their recorded spacing divided by ``rate``
    (``rate <= 0``: as fast as possible). Returns how many were published."""
    data = [m for m in messages if m.encoding == "msgpack"]
    if not data:
        return 0
    publishers: dict[str, zenoh.Publisher] = {}
    t0_rec, t0_wall = data[0].log_time_ns, time.monotonic()
    sent = 0
    try:
        for m in data:
            if stop is not None and stop.is_set():
                break
            if rate > 0:
                due = t0_wall + (m.log_time_ns - t0_rec) * 1e-9 / rate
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


def driven_paths(messages: list[RecordedMessage]) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Object poses ``(n, 3)`` and each car's poses ``(m, 3)`` decoded from a recording's states:
    the simulator's exact ones (``.../sim/truth/...``) when the recording has them, else the
    states the fleet measured."""
    obj: list[tuple[float, float, float]] = []
    cars: dict[int, list[tuple[float, float, float]]] = {}
    has_truth = any("/sim/truth/" in m.topic for m in messages)
    for m in messages:
        if m.encoding != "msgpack" or has_truth != ("/sim/truth/" in m.topic):
            continue
        try:
            decoded = decode_any(m.data)
        except DecodeError:
            continue
        if isinstance(decoded, ObjectState):
            obj.append(decoded.pose)
        elif isinstance(decoded, CarState):
            cars.setdefault(decoded.car, []).append(decoded.pose)
    return np.array(obj).reshape(-1, 3), {k: np.array(v) for k, v in sorted(cars.items())}


def save_replay_figure(
    path: Path, metadata: dict[str, dict[str, str]], messages: list[RecordedMessage]
) -> None:
    """Driven object and car paths from a recording, over the recorded scenario's arena."""
    from services.figures import draw_arena, object_polygon, plt

    obj, cars = driven_paths(messages)
    if len(obj) == 0:
        raise CarpushError("the recording holds no object states to plot")
    fig, ax = plt.subplots(figsize=(8, 6), dpi=120)
    toml_text = metadata.get("carpush", {}).get("scenario_toml")
    if toml_text:
        import tomllib

        from carpush_common.config import scenario_from_dict

        scenario = scenario_from_dict(tomllib.loads(toml_text))
        draw_arena(ax, scenario)
        for pose, colour in (
            (scenario.object.start, "tab:blue"),
            (scenario.object.goal, "tab:green"),
        ):
            ax.add_patch(plt.Polygon(object_polygon(scenario, pose), color=colour, alpha=0.6))
    else:
        ax.set_aspect("equal")
    ax.plot(obj[:, 0], obj[:, 1], color="tab:red", lw=1.5, label="object")
    for car, poses in cars.items():
        ax.plot(poses[:, 0], poses[:, 1], lw=0.8, label=f"car {car}")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"recorded run: {len(obj)} object states")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def summary(metadata: dict[str, dict[str, str]], messages: list[RecordedMessage]) -> str:
    """A readable table of the recording's channels."""
    shown = {
        name: {k: (v if len(v) <= 60 else v[:57] + "...") for k, v in rec.items()}
        for name, rec in metadata.items()
    }
    lines = [f"metadata: {json.dumps(shown)}"]
    if messages:
        span = (messages[-1].log_time_ns - messages[0].log_time_ns) * 1e-9
        lines.append(f"{len(messages)} messages over {span:.2f} s")
    per_topic: dict[tuple[str, str], int] = {}
    for m in messages:
        per_topic[(m.topic, m.encoding)] = per_topic.get((m.topic, m.encoding), 0) + 1
    for (topic, enc), n in sorted(per_topic.items()):
        lines.append(f"  {n:>7}  {enc:<8} {topic}")
    return "\n".join(lines)


def record_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="carpush record", description="Record a fleet's traffic to MCAP."
    )
    parser.add_argument("--out", type=Path, required=True, help="MCAP file to write")
    parser.add_argument(
        "--duration", type=float, default=0.0, help="stop after S seconds (0: Ctrl-C)"
    )
    parser.add_argument(
        "--json", action="store_true", help="add decoded JSON channels (for Foxglove)"
    )
    transport.add_transport_args(parser)
    args = parser.parse_args(argv)
    transport.setup_logging("record")
    stop = transport.StopFlag().install()
    try:
        cfg = transport.config_from_args(args)
    except CarpushError as err:
        print(f"carpush record: {err}", file=sys.stderr)
        return 2
    with (
        zenoh.open(cfg) as session,
        record_fleet(session, args.fleet, args.out, decoded_json=args.json) as rec,
    ):
        log.info("recording fleet %s to %s", args.fleet, args.out)
        stop.event.wait(args.duration if args.duration > 0 else None)
    log.info("wrote %d messages to %s", rec.counts["messages"], args.out)
    return 0


def replay_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="carpush replay", description="Replay an MCAP recording over zenoh."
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
    parser.add_argument("--to-fleet", default=None, help="republish under this fleet name instead")
    transport.add_transport_args(parser)
    args = parser.parse_args(argv)
    try:
        metadata, messages = read_recording(args.recording)
    except CarpushError as err:
        print(f"carpush replay: {err}", file=sys.stderr)
        return 1
    if args.info or args.plot:
        if args.info:
            print(summary(metadata, messages))
        if args.plot:
            try:
                save_replay_figure(args.plot, metadata, messages)
            except CarpushError as err:
                print(f"carpush replay: {err}", file=sys.stderr)
                return 1
            print(f"wrote {args.plot}")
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
