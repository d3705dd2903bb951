"""MCAP recordings of a fleet's traffic: writing, reading (a crashed one too) and recovering.

A recording keeps the wire bytes: one MCAP channel per key expression, message encoding
``msgpack`` (schemaless), publish time = receipt time (ns since the epoch), so a replay
republishes exactly what was said, when it was said. Liveliness changes are recorded beside the
data on channels named after the token, encoding ``json`` (``{"alive": true|false}``).

Beside them every recording carries decoded channels Foxglove can show
(``services.foxglove_channels``: JSON with JSON schemas per message, ``/scene`` and ``/tf``).
One timeline per file: every message's log time, the wire's included, is the fleet's sim time,
trials laid end to end (``--wire-only`` files, without decoding, log receipt time). ``--json``
also adds the older schemaless twin of every data channel (``<key>#json``).

Crash safety: the writer finishes its chunk and flushes the file every ``FLUSH_EVERY_S``
seconds, so after a SIGKILL everything up to then is on disk. Such a file lacks its summary and
footer; :func:`load_recording` reads it anyway (up to the last complete chunk) and marks it
``truncated``, and :func:`recover` rewrites it as a complete MCAP file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import queue
import threading
import time
import tomllib
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata
from mcap.records import Schema as SchemaRecord
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from carpush_common import __version__
from carpush_common.config import Scenario, scenario_from_dict
from carpush_common.errors import CarpushError, DecodeError
from carpush_common.fleet.messages import CarState, MissionStatus, ObjectState, decode_any
from carpush_common.mission.trial import TrialRecord
from services.foxglove_channels import (
    Decoded,
    FoxgloveConverter,
    Schema,
    message_json,
)

log = logging.getLogger("carpush.recording")


PROFILE = "carpush"


JSON_SUFFIX = "#json"


FLUSH_EVERY_S = 0.5  # s between chunk flushes: what a crash can lose at most


class McapRecorder:
    """Writes samples to an MCAP file from a background thread (zenoh callbacks only enqueue).

    ``foxglove``: converter for the decoded channels (None: wire bytes only; it counts what it
    could not decode in its own ``counts``); ``decoded_json``:
    also the schemaless ``<key>#json`` twins. Use as a context manager; ``close()`` drains the
    queue, finishes the file and is safe twice.
    """

    def __init__(
        self,
        path: Path,
        metadata: dict[str, str],
        decoded_json: bool = False,
        foxglove: FoxgloveConverter | None = None,
    ) -> None:
        self.path = path
        self._decoded = decoded_json
        self._foxglove = foxglove
        self._stream: BinaryIO = path.open("wb")
        self._writer = Writer(self._stream)
        self._writer.start(profile=PROFILE, library=f"carpush {__version__}")
        self._writer.add_metadata("carpush", metadata)
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._queue: queue.SimpleQueue[tuple[str, str, bytes, int] | None] = queue.SimpleQueue()
        self._sequence = 0
        self.counts = {
            "samples": 0,  # fleet samples handled by the writer (each written with its decodings)
            "messages": 0,
            "undecodable": 0,
            "write_errors": 0,
            "flushes": 0,
            "flush_errors": 0,
        }
        self.failed: str | None = None  # the last write error, if any
        self._thread = threading.Thread(target=self._drain, name="mcap-writer", daemon=True)
        self._closed = False
        self._next_flush = time.monotonic()
        self._thread.start()

    def put(self, topic: str, encoding: str, data: bytes, log_time_ns: int | None = None) -> None:
        """Queue one message; callable from any thread."""
        self._queue.put((topic, encoding, data, log_time_ns or time.time_ns()))

    def _channel(self, topic: str, encoding: str, schema: Schema | None = None) -> int:
        key = (topic, encoding)
        if key not in self._channels:
            schema_id = 0
            if schema is not None:
                if schema.name not in self._schemas:
                    self._schemas[schema.name] = self._writer.register_schema(
                        schema.name, schema.encoding, schema.data
                    )
                schema_id = self._schemas[schema.name]
            self._channels[key] = self._writer.register_channel(topic, encoding, schema_id)
        return self._channels[key]

    def _write(
        self,
        topic: str,
        encoding: str,
        data: bytes,
        t_ns: int,
        schema: Schema | None = None,
        received_ns: int | None = None,
    ) -> None:
        """One message at log time ``t_ns``; its publish time is ``received_ns``, when it was
        received (wall clock), or ``t_ns``."""
        self._sequence += 1
        self._writer.add_message(
            self._channel(topic, encoding, schema),
            log_time=t_ns,
            data=data,
            publish_time=t_ns if received_ns is None else received_ns,
            sequence=self._sequence,
        )
        self.counts["messages"] += 1

    def _write_error(self, err: OSError) -> None:
        # A full disk must not stop the fleet: count what could not be written, say so once.
        self.counts["write_errors"] += 1
        self.failed = str(err)
        if self.counts["write_errors"] == 1:
            log.error(
                "cannot write %s: %s; later messages are counted, not written", self.path, err
            )

    def _flush(self) -> None:
        self._next_flush = time.monotonic() + FLUSH_EVERY_S
        try:
            self._writer.flush()
            self.counts["flushes"] += 1
        except OSError as err:
            self.counts["flush_errors"] += 1
            self.failed = str(err)
            if self.counts["flush_errors"] == 1 and self.counts["write_errors"] == 0:
                log.error("cannot write %s: %s; the recording is cut short there", self.path, err)

    def _drain(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=max(0.0, self._next_flush - time.monotonic()))
            except queue.Empty:
                self._flush()
                continue
            if item is None:
                return
            topic, encoding, data, received_ns = item
            self.counts["samples"] += 1
            # one timeline per file: with decoded channels every message is logged at the
            # fleet's sim time (the decoding moves it on), its receipt time kept as publish time
            decoded = self._decode(topic, data) if encoding == "msgpack" else []
            t_ns = received_ns if self._foxglove is None else self._foxglove.timeline.ns()
            try:
                self._write(topic, encoding, data, t_ns, received_ns=received_ns)
            except OSError as err:
                self._write_error(err)
                continue
            except Exception as err:  # a bug here must not end the writer: count, say once
                self._write_error(OSError(f"{type(err).__name__}: {err}"))
                continue
            if encoding == "msgpack":
                self._write_decoded(topic, data, t_ns, decoded)
            if time.monotonic() >= self._next_flush:
                self._flush()

    def _decode(self, topic: str, data: bytes) -> list[Decoded]:
        return [] if self._foxglove is None else self._foxglove.convert_counted(topic, data)

    def _write_decoded(self, topic: str, data: bytes, t_ns: int, decoded: list[Decoded]) -> None:
        if self._decoded:
            try:
                decoded.append(Decoded(topic + JSON_SUFFIX, None, "json", message_json(data), t_ns))
            except DecodeError:
                self.counts["undecodable"] += 1
        for d in decoded:
            try:
                self._write(d.topic, d.encoding, d.data, d.log_time_ns, d.schema)
            except OSError as err:
                self._write_error(err)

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


def scenario_of(metadata: dict[str, str]) -> Scenario | None:
    """The scenario a recording's metadata carries (``scenario_toml``), if any and valid."""
    text = metadata.get("scenario_toml")
    if not text:
        return None
    try:
        return scenario_from_dict(tomllib.loads(text))
    except (CarpushError, tomllib.TOMLDecodeError):
        return None


@dataclasses.dataclass(frozen=True)
class RecordedMessage:
    """One recorded message: ``log_time_ns`` on the file's one timeline (the fleet's sim time
    where the file has decoded channels), ``received_ns`` when the recorder received it (wall
    clock, ns since the epoch; the MCAP publish time)."""

    topic: str
    encoding: str
    log_time_ns: int
    data: bytes
    received_ns: int = 0

    @property
    def said_ns(self) -> int:
        """When it was said: its receipt, or its log time in files that kept no receipt."""
        return self.received_ns or self.log_time_ns


@dataclasses.dataclass(frozen=True)
class Recording:
    """What a recording holds: its metadata records, every message in log-time order, each
    channel's schema (None when schemaless), and whether the file ended early (no summary)."""

    metadata: dict[str, dict[str, str]]
    messages: list[RecordedMessage]
    schemas: dict[str, Schema | None]
    truncated: bool = False


def load_recording(path: Path) -> Recording:
    """Read a recording, also one cut short by a crash (then up to its last whole chunk)."""
    try:
        with path.open("rb") as stream:
            try:
                return _read_complete(stream)
            except Exception:  # the mcap reader raises several types for a damaged file
                stream.seek(0)
                return _read_truncated(stream, path)
    except OSError as err:
        raise CarpushError(f"cannot read recording {path}: {err.strerror}") from None


def _schema(s: Any) -> Schema | None:
    return None if s is None or s.id == 0 else Schema(s.name, s.encoding, bytes(s.data))


def _read_complete(stream: BinaryIO) -> Recording:
    reader = make_reader(stream)
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    messages: list[RecordedMessage] = []
    schemas: dict[str, Schema | None] = {}
    for sc, ch, m in reader.iter_messages(log_time_order=True):
        messages.append(
            RecordedMessage(
                ch.topic, ch.message_encoding, m.log_time, bytes(m.data), m.publish_time
            )
        )
        schemas.setdefault(ch.topic, _schema(sc))
    return Recording(metadata, messages, schemas, truncated=False)


def _read_truncated(stream: BinaryIO, path: Path) -> Recording:
    records_schemas: dict[int, SchemaRecord] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    messages: list[RecordedMessage] = []
    try:
        for record in StreamReader(stream, skip_magic=False).records:
            if isinstance(record, SchemaRecord):
                records_schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Message) and record.channel_id in channels:
                ch = channels[record.channel_id]
                messages.append(
                    RecordedMessage(
                        ch.topic,
                        ch.message_encoding,
                        record.log_time,
                        bytes(record.data),
                        record.publish_time,
                    )
                )
    except Exception as err:  # the end of what was written: a record cut short
        if not channels and not metadata:
            raise CarpushError(f"{path} is not a readable MCAP file: {err}") from None
    messages.sort(key=lambda m: m.log_time_ns)
    schemas = {ch.topic: _schema(records_schemas.get(ch.schema_id)) for ch in channels.values()}
    return Recording(metadata, messages, schemas, truncated=True)


def read_recording(path: Path) -> tuple[dict[str, dict[str, str]], list[RecordedMessage]]:
    """Metadata records and every message of a recording, in log-time order."""
    rec = load_recording(path)
    return rec.metadata, rec.messages


def recover(src: Path, dst: Path) -> Recording:
    """Rewrite what ``src`` holds (complete or cut short) as a complete MCAP file ``dst``."""
    rec = load_recording(src)
    with dst.open("wb") as stream:
        w = Writer(stream)
        w.start(profile=PROFILE, library=f"carpush {__version__} (recovered)")
        for name, data in rec.metadata.items():
            w.add_metadata(name, data)
        schema_ids: dict[str, int] = {}
        channel_ids: dict[tuple[str, str], int] = {}
        for seq, m in enumerate(rec.messages, start=1):
            key = (m.topic, m.encoding)
            if key not in channel_ids:
                schema = rec.schemas.get(m.topic)
                sid = 0
                if schema is not None:
                    if schema.name not in schema_ids:
                        schema_ids[schema.name] = w.register_schema(
                            schema.name, schema.encoding, schema.data
                        )
                    sid = schema_ids[schema.name]
                channel_ids[key] = w.register_channel(m.topic, m.encoding, sid)
            w.add_message(
                channel_ids[key],
                log_time=m.log_time_ns,
                data=m.data,
                publish_time=m.log_time_ns,
                sequence=seq,
            )
        w.finish()
    return rec


def driven_paths(messages: list[RecordedMessage]) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Object poses ``(n, 3)`` and each car's poses ``(n, 3)`` of a recording, its trials one
    after the other (see :func:`recorded_trials`)."""
    trials = recorded_trials(messages)
    obj = [p[1:] for t in trials for p in t.object_path]
    cars: dict[int, list[tuple[float, float, float]]] = {}
    for t in trials:
        for car, poses in t.car_paths.items():
            cars.setdefault(car, []).extend(poses)
    return np.array(obj).reshape(-1, 3), {k: np.array(v) for k, v in sorted(cars.items())}


def recorded_trials(messages: list[RecordedMessage]) -> list[TrialRecord]:
    """The trials of a recording, in order, as :class:`carpush_common.mission.trial.TrialRecord` objects.

    A trial starts where the simulator's clock goes back (a reset). Its ``object_path`` has one
    row per new object state and each car's path one pose per row of it (the car's latest state
    then: the sim publishes a tick's car states before the object's), so row k is one recorded
    instant. ``seed``: the number of the trial's ``trial-N`` mission, else its index; the planned
    path is the one the trial's mission status announced. Trials before any mission in which
    nothing moved (the sim republishing while idle) are left out when there are others. The
    states are the simulator's exact ones (``.../sim/truth/...``) when the recording has them,
    else those the fleet measured."""
    trials: list[TrialRecord] = []
    cars: dict[int, tuple[float, float, float]] = {}
    last_t = -1.0
    has_truth = any("/sim/truth/" in m.topic for m in messages)
    for m in messages:
        if m.encoding != "msgpack":
            continue
        try:
            decoded = decode_any(m.data)
        except DecodeError:
            continue
        if isinstance(decoded, CarState | ObjectState) and has_truth != ("/sim/truth/" in m.topic):
            continue  # the other stream of the same states
        if isinstance(decoded, CarState):
            cars[decoded.car] = decoded.pose
        elif isinstance(decoded, ObjectState):
            if not trials or decoded.t < last_t - 1e-6:
                trials.append(TrialRecord(seed=len(trials)))
            rec = trials[-1]
            if not rec.object_path or decoded.t > last_t:
                rec.object_path.append((decoded.t, *decoded.pose))
                for car, pose in cars.items():
                    rec.car_paths.setdefault(car, []).append(pose)
            last_t = decoded.t
        elif isinstance(decoded, MissionStatus) and trials:
            rec = trials[-1]
            if len(decoded.planned_path):
                rec.planned_path = np.asarray(decoded.planned_path)
            rec.status = decoded
            head, _, number = decoded.mission.rpartition("-")
            if head == "trial" and number.isdigit():
                rec.seed = int(number)
    moving = [t for t in trials if t.status is not None or _moved(t)]
    return moving or trials


def _moved(rec: TrialRecord) -> bool:
    p = np.array([q[1:3] for q in rec.object_path])
    return len(p) > 1 and float(np.max(np.hypot(*(p - p[0]).T))) > 1e-3


def summary(rec: Recording) -> str:
    """A readable table of the recording's channels."""
    shown = {
        name: {k: (v if len(v) <= 60 else v[:57] + "...") for k, v in meta.items()}
        for name, meta in rec.metadata.items()
    }
    lines = [f"metadata: {json.dumps(shown)}"]
    messages = rec.messages
    if rec.truncated:
        lines.append(
            "truncated: the file ends early (its writer was killed); read up to its last whole "
            "chunk. `carpush recover FILE` rewrites it as a complete file"
        )
    wire = [m for m in messages if m.encoding == "msgpack"]
    if wire:
        span = (wire[-1].log_time_ns - wire[0].log_time_ns) * 1e-9
        lines.append(f"{len(messages)} messages, wire messages over {span:.2f} s")
    per_topic: dict[tuple[str, str], int] = {}
    for m in messages:
        per_topic[(m.topic, m.encoding)] = per_topic.get((m.topic, m.encoding), 0) + 1
    for (topic, enc), n in sorted(per_topic.items()):
        schema = rec.schemas.get(topic)
        lines.append(f"  {n:>7}  {enc:<8} {topic}" + (f"  [{schema.name}]" if schema else ""))
    return "\n".join(lines)
