"""Fair, bounded, per-sender rate-limited intake of requests (the coordinator's mission queries).

A request is admitted (queued) or refused at once, with the true reason, by :meth:`Intake.offer`;
the service takes admitted requests with :meth:`Intake.take`, round-robin over the senders that
have one waiting, so that a flood from one sender delays another sender's request by at most one
of the flood's. Everything is bounded: ``max_senders`` senders are remembered (the least recently
heard is forgotten first), each with at most ``queue`` waiting requests and a token bucket of
``burst`` requests refilled at ``rate`` per s. A sender's identity is the caller's choice (the
coordinator uses the seal's role and incarnation); refused requests cost nothing that stays.

Pure: time is passed in (s, ``time.monotonic()``); not thread-safe (the caller holds a lock).
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Generic, TypeVar

from carpush_common.errors import ScenarioError

T = TypeVar("T")


@dataclass(frozen=True)
class IntakeParams:
    """``rate`` (requests/s) and ``burst`` (requests) of each sender's token bucket; ``queue``:
    requests one sender may have waiting; ``max_senders``: senders remembered at once."""

    rate: float = 2.0
    burst: int = 5
    queue: int = 4
    max_senders: int = 64

    def __post_init__(self) -> None:
        if not 0.0 < self.rate <= 1e6:
            raise ScenarioError("intake.rate", f"must be in (0, 1e6] requests/s, got {self.rate}")
        for name in ("burst", "queue", "max_senders"):
            v = getattr(self, name)
            if not 1 <= v <= 1_000_000:
                raise ScenarioError(f"intake.{name}", f"must be in [1, 1e6], got {v}")


@dataclass(frozen=True)
class Admission:
    """The verdict on one offered request: ``ok`` (queued) or ``reason`` it was refused."""

    reason: str = ""

    @property
    def ok(self) -> bool:
        return not self.reason


class TokenBucket:
    """``burst`` tokens, refilled at ``rate`` per s; :meth:`take` spends one if there is one."""

    def __init__(self, rate: float, burst: int, now: float) -> None:
        self.rate = rate
        self.burst = float(burst)
        self.tokens = float(burst)
        self.at = now

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + max(0.0, now - self.at) * self.rate)
        self.at = max(self.at, now)
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class _Sender(Generic[T]):
    def __init__(self, params: IntakeParams, now: float) -> None:
        self.bucket = TokenBucket(params.rate, params.burst, now)
        self.waiting: deque[T] = deque()
        self.refused = 0


class Intake(Generic[T]):
    """Per-sender token buckets and queues with round-robin service (module docstring)."""

    def __init__(self, params: IntakeParams | None = None) -> None:
        self.params = params if params is not None else IntakeParams()
        self._senders: OrderedDict[str, _Sender[T]] = OrderedDict()
        self._turns: deque[str] = deque()  # senders with a request waiting, in service order
        self.refused = 0
        self.admitted = 0

    def __len__(self) -> int:
        return sum(len(s.waiting) for s in self._senders.values())

    @property
    def senders(self) -> int:
        return len(self._senders)

    def _sender(self, who: str, now: float) -> _Sender[T]:
        p = self.params
        s = self._senders.get(who)
        if s is None:
            # forget the least recently heard idle sender (one with requests waiting stays)
            while len(self._senders) >= p.max_senders:
                idle = next((k for k, v in self._senders.items() if not v.waiting), None)
                if idle is None:
                    break
                del self._senders[idle]
            s = self._senders[who] = _Sender(p, now)
        else:
            self._senders.move_to_end(who)
        return s

    def offer(self, who: str, item: T, now: float) -> Admission:
        """Queue ``item`` from sender ``who`` at ``now``, or say why not (nothing is kept then)."""
        p = self.params
        full = who not in self._senders and len(self._senders) >= p.max_senders
        if full and all(v.waiting for v in self._senders.values()):
            self.refused += 1
            return Admission(f"too many senders at once ({p.max_senders})")
        s = self._sender(who, now)
        if len(s.waiting) >= p.queue:
            return self._refuse(s, f"{p.queue} requests from {who} are already waiting")
        if not s.bucket.take(now):
            return self._refuse(
                s, f"rate limited: {who} sent more than {p.burst} at once or {p.rate:g} per s"
            )
        if not s.waiting:
            self._turns.append(who)
        s.waiting.append(item)
        self.admitted += 1
        return Admission()

    def _refuse(self, s: _Sender[T], reason: str) -> Admission:
        s.refused += 1
        self.refused += 1
        return Admission(reason)

    def take(self) -> tuple[str, T] | None:
        """The next request to serve and its sender (round-robin over senders), or None."""
        while self._turns:
            who = self._turns.popleft()
            s = self._senders.get(who)
            if s is None or not s.waiting:
                continue
            item = s.waiting.popleft()
            if s.waiting:
                self._turns.append(who)
            return who, item
        return None

    def drain(self) -> list[tuple[str, T]]:
        """Every waiting request, in service order (at shutdown: to answer them all)."""
        out = []
        while (got := self.take()) is not None:
            out.append(got)
        return out
