"""An in-process stand-in for ``zenoh.Session`` (the way dora-rs tests a node with a mock node):
a service under test takes a :class:`FakeSession` where it takes a session, and builds its real
:class:`services.fleet_link.FleetLink` (sealing, verification, lanes) on it.

The fake is a local bus with zenoh's semantics where the services rely on them: a put reaches
every subscriber whose key expression intersects the key (the publisher's own session included),
callbacks run on one delivery thread of the fake (zenoh's threads, not the caller's), a
``RingChannel`` subscriber keeps the newest samples, a ``FifoChannel`` queryable queues queries (a callback one answers on the querier's thread),
liveliness tokens reach liveliness subscribers (with history). Every put is recorded
(:attr:`FakeSession.puts`) for the test to assert on, and the test delivers samples with
:meth:`FakeSession.put` (sealed as a role with :meth:`FakeSession.put_as`).

It stands beside real zenoh sessions, never instead of them: each service class is also tested
with a real session on 127.0.0.1 (tests/services/test_services_inprocess.py).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import zenoh

from carpush_common.fleet.membership import Sealer

RING_CAPACITY = 64  # zenoh.handlers.RingChannel does not expose its capacity


def _matches(expr: str, key: str) -> bool:
    return bool(zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key)))


def _zbytes(data: bytes | None) -> zenoh.ZBytes | None:
    return None if data is None else zenoh.ZBytes(data)


@dataclass(frozen=True)
class Put:
    """One recorded put: the key, the payload, the attachment (the seal) or None, and the
    ``time.monotonic()`` of the put."""

    key: str
    payload: bytes
    attachment: bytes | None
    at: float


class FakeSample:
    def __init__(self, key: str, payload: bytes, attachment: bytes | None, kind: Any) -> None:
        self.key_expr = zenoh.KeyExpr(key)
        self.payload = zenoh.ZBytes(payload)
        self.attachment = _zbytes(attachment)
        self.kind = kind


class FakePublisher:
    def __init__(self, session: FakeSession, key: str, qos: dict[str, Any]) -> None:
        self.session = session
        self.key = key
        self.qos = qos
        self.undeclared = False

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        if self.undeclared:
            raise zenoh.ZError(f"publisher {self.key} undeclared")
        self.session.put(self.key, payload, attachment=attachment)

    def undeclare(self) -> None:
        self.undeclared = True


class FakeSubscriber:
    """A callback subscriber, or a ring channel (``try_recv``)."""

    def __init__(self, session: FakeSession, key: str, handler: Any, liveliness: bool) -> None:
        self.session = session
        self.key = key
        self.liveliness = liveliness
        self.callback: Callable[[FakeSample], None] | None = handler if callable(handler) else None
        self.ring: deque[FakeSample] = deque(maxlen=RING_CAPACITY)
        self._lock = threading.Lock()

    def deliver(self, sample: FakeSample) -> None:
        if self.callback is not None:
            self.callback(sample)
        else:
            with self._lock:
                self.ring.append(sample)

    def try_recv(self) -> FakeSample | None:
        with self._lock:
            return self.ring.popleft() if self.ring else None

    def undeclare(self) -> None:
        self.session._drop(self)


@dataclass
class FakeQuery:
    """A query waiting in a queryable's channel; the service answers with :meth:`reply`."""

    key: str
    payload_bytes: bytes | None
    attachment_bytes: bytes | None
    replies: list[tuple[str, bytes, bytes | None]] = field(default_factory=list)
    answered: threading.Event = field(default_factory=threading.Event)

    @property
    def key_expr(self) -> zenoh.KeyExpr:
        return zenoh.KeyExpr(self.key)

    @property
    def payload(self) -> zenoh.ZBytes | None:
        return _zbytes(self.payload_bytes)

    @property
    def attachment(self) -> zenoh.ZBytes | None:
        return _zbytes(self.attachment_bytes)

    def reply(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        self.replies.append((key, bytes(payload), attachment))
        self.answered.set()


class FakeQueryable:
    def __init__(self, session: FakeSession, key: str, handler: Any = None) -> None:
        self.session = session
        self.key = key
        self.callback = handler if callable(handler) else None  # else a channel: try_recv
        self.queries: queue.Queue[FakeQuery] = queue.Queue()

    def try_recv(self) -> FakeQuery | None:
        try:
            return self.queries.get_nowait()
        except queue.Empty:
            return None

    def undeclare(self) -> None:
        self.session._drop(self)


class _Ok:
    def __init__(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        self.key_expr = zenoh.KeyExpr(key)
        self.payload = zenoh.ZBytes(payload)
        self.attachment = _zbytes(attachment)


class FakeReply:
    def __init__(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        self.ok: _Ok | None = _Ok(key, payload, attachment)


class FakeToken:
    def __init__(self, session: FakeSession, key: str) -> None:
        self.session = session
        self.key = key

    def undeclare(self) -> None:
        self.session._token_gone(self)


class FakeLiveliness:
    def __init__(self, session: FakeSession) -> None:
        self.session = session

    def declare_token(self, key: str) -> FakeToken:
        return self.session._token(key)

    def declare_subscriber(self, key: str, handler: Any, history: bool = False) -> FakeSubscriber:
        return self.session._subscribe(key, handler, liveliness=True, history=history)

    def get(self, key: str, timeout: float = 10.0, **_: Any) -> list[FakeReply]:
        """A reply for every token declared on ``key`` (a liveliness query)."""
        with self.session._lock:
            found = [t.key for t in self.session._tokens if _matches(key, t.key)]
        return [FakeReply(k, b"", None) for k in found]


class FakeSession:
    """The fake session (module docstring). Close it (or use it as a context manager) to stop
    its delivery thread."""

    def __init__(self) -> None:
        self.puts: list[Put] = []
        self._lock = threading.Lock()
        self._subs: list[FakeSubscriber] = []
        self._queryables: list[FakeQueryable] = []
        self._tokens: list[FakeToken] = []
        self._inbox: queue.Queue[tuple[FakeSubscriber, FakeSample] | None] = queue.Queue()
        self._idle = threading.Condition()
        self._pending = 0
        self.errors: list[BaseException] = []
        self._thread = threading.Thread(target=self._deliver, name="fake-zenoh", daemon=True)
        self._thread.start()

    # -------------------------------------------------------------------------------------
    # what a service calls

    def declare_publisher(self, key: str, **qos: Any) -> FakePublisher:
        return FakePublisher(self, key, qos)

    def declare_subscriber(self, key: str, handler: Any, **_: Any) -> FakeSubscriber:
        return self._subscribe(key, handler, liveliness=False, history=False)

    def declare_queryable(self, key: str, handler: Any = None, **_: Any) -> FakeQueryable:
        q = FakeQueryable(self, key, handler)
        with self._lock:
            self._queryables.append(q)
        return q

    def liveliness(self) -> FakeLiveliness:
        return FakeLiveliness(self)

    def put(self, key: str, payload: bytes, attachment: bytes | None = None, **_: Any) -> None:
        """Record the put and deliver it to every matching subscriber (on the delivery
        thread)."""
        data = bytes(payload)
        att = None if attachment is None else bytes(attachment)
        with self._lock:
            self.puts.append(Put(key, data, att, time.monotonic()))
            subs = [s for s in self._subs if not s.liveliness and _matches(s.key, key)]
        for s in subs:
            self._enqueue(s, FakeSample(key, data, att, zenoh.SampleKind.PUT))

    def get(
        self,
        key: str,
        payload: bytes | None = None,
        attachment: bytes | None = None,
        timeout: float = 10.0,
        **_: Any,
    ) -> Iterator[FakeReply]:
        """Queue a query in every matching queryable; the replies once each answered (or
        ``timeout`` s passed)."""
        for q in self.query(key, payload, attachment):
            q.answered.wait(timeout)
            for k, data, att in q.replies:
                yield FakeReply(k, data, att)

    def close(self) -> None:
        self._inbox.put(None)
        self._thread.join(timeout=5.0)

    def __enter__(self) -> FakeSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------------------------------------
    # what a test calls

    def put_as(self, role: str, secret: bytes, key: str, payload: bytes) -> None:
        """Put ``payload`` on ``key`` sealed by ``role`` of the fleet with ``secret``."""
        self.put(key, payload, attachment=Sealer(secret, role).seal(key, payload))

    def query(
        self, key: str, payload: bytes | None = None, attachment: bytes | None = None
    ) -> list[FakeQuery]:
        """Queue a query (one per matching queryable, none when nobody serves ``key``); the
        test waits on ``FakeQuery.answered``."""
        with self._lock:
            targets = [q for q in self._queryables if _matches(q.key, key)]
        out = []
        for t in targets:
            fq = FakeQuery(key, None if payload is None else bytes(payload), attachment)
            if t.callback is not None:
                t.callback(fq)  # on the querier's thread, as zenoh's own would run it
            else:
                t.queries.put(fq)
            out.append(fq)
        return out

    def published(self, key: str) -> list[Put]:
        """The recorded puts on keys matching ``key`` (a key expression), in order."""
        with self._lock:
            return [p for p in self.puts if _matches(key, p.key)]

    def tokens(self) -> list[str]:
        with self._lock:
            return [t.key for t in self._tokens]

    def settle(self, timeout: float = 5.0) -> None:
        """Wait until every sample put so far went through its subscriber's callback."""
        with self._idle:
            if not self._idle.wait_for(lambda: self._pending == 0, timeout):
                raise AssertionError(f"fake session: {self._pending} samples undelivered")

    # -------------------------------------------------------------------------------------

    def _subscribe(self, key: str, handler: Any, liveliness: bool, history: bool) -> FakeSubscriber:
        sub = FakeSubscriber(self, key, handler, liveliness)
        with self._lock:
            self._subs.append(sub)
            alive = [t.key for t in self._tokens if _matches(key, t.key)] if history else []
        for k in alive:
            self._enqueue(sub, FakeSample(k, b"", None, zenoh.SampleKind.PUT))
        return sub

    def _token(self, key: str) -> FakeToken:
        token = FakeToken(self, key)
        with self._lock:
            self._tokens.append(token)
        self._liveliness_sample(key, zenoh.SampleKind.PUT)
        return token

    def _token_gone(self, token: FakeToken) -> None:
        with self._lock:
            if token not in self._tokens:
                return
            self._tokens.remove(token)
        self._liveliness_sample(token.key, zenoh.SampleKind.DELETE)

    def _liveliness_sample(self, key: str, kind: Any) -> None:
        with self._lock:
            subs = [s for s in self._subs if s.liveliness and _matches(s.key, key)]
        for s in subs:
            self._enqueue(s, FakeSample(key, b"", None, kind))

    def _drop(self, item: FakeSubscriber | FakeQueryable) -> None:
        with self._lock:
            if isinstance(item, FakeSubscriber) and item in self._subs:
                self._subs.remove(item)
            elif isinstance(item, FakeQueryable) and item in self._queryables:
                self._queryables.remove(item)

    def _enqueue(self, sub: FakeSubscriber, sample: FakeSample) -> None:
        with self._idle:
            self._pending += 1
        self._inbox.put((sub, sample))

    def _deliver(self) -> None:
        while (item := self._inbox.get()) is not None:
            sub, sample = item
            try:
                sub.deliver(sample)
            except Exception as err:  # kept for the test: zenoh would log and go on
                self.errors.append(err)
            finally:
                with self._idle:
                    self._pending -= 1
                    self._idle.notify_all()
