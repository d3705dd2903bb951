"""Freshness across restarts, clock steps and duplicates: the coordinator's rules (docs/safety.md,
"Freshness").

Pure: every ``now`` is ``time.monotonic()`` seconds given by the caller; nothing here reads a
clock, opens a socket or logs.

- :class:`MemberRecord`: what the coordinator heard of each member: its *incarnations* (the
  random nonce of its seals, new at every process start), the highest mission lease it has seen
  (its ``lease_floor``) and how far its wall clock is from the coordinator's. A mission's
  heartbeats and release name the incarnation of every member as the mission starts
  (:meth:`MemberRecord.epochs`), so a member takes none captured before it started; its lease
  id is above every floor (:meth:`MemberRecord.above`), so ids grow from coordinator to
  coordinator whatever their clocks say; two incarnations of one role heard at once are two
  processes posing as one member (:meth:`MemberRecord.twins`).
- :class:`Leadership`: one coordinator per fleet. Every coordinator claims on a well-known key;
  one leads (it was there first, or has the smallest incarnation among those that came at
  once), the others stand by, taking over when the leader's claims stop.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass

from carpush_common.errors import ScenarioError
from carpush_common.fleet.membership import Members

TWIN_WINDOW = 0.5  # s: two incarnations of one role both heard within this are two processes
NONCES_PER_ROLE = 4  # incarnations remembered per role
CLOCK_SKEW_WARN = 1.0  # s of wall-clock difference worth a warning (nothing depends on it)


class MemberRecord:
    """The coordinator's record of the declared ``members``' incarnations, lease floors and
    wall clocks. Bounded: ``NONCES_PER_ROLE`` incarnations per declared role."""

    def __init__(self, members: Members, window: float = TWIN_WINDOW) -> None:
        self.members = members
        self.window = window
        self._heard: dict[str, OrderedDict[bytes, float]] = {}
        self._floors: dict[str, int] = {}
        self._offsets: dict[str, float] = {}

    def heard(
        self,
        role: str | None,
        nonce: bytes,
        now: float,
        floor: int = 0,
        wall: float = 0.0,
        wall_here: float = 0.0,
    ) -> bool:
        """A sample of ``role``'s incarnation ``nonce`` (empty: unsealed) arrived at ``now``,
        reporting lease ``floor`` and its wall clock ``wall`` (s, 0: not given) against this
        coordinator's ``wall_here``. False (ignored) for a role that is not a declared member."""
        if role is None or role not in self.members:
            return False
        if nonce:
            seen = self._heard.setdefault(role, OrderedDict())
            seen[nonce] = max(seen.get(nonce, now), now)
            seen.move_to_end(nonce)
            while len(seen) > NONCES_PER_ROLE:
                seen.popitem(last=False)
        if floor > self._floors.get(role, 0):
            self._floors[role] = int(floor)
        if wall > 0.0 and wall_here > 0.0 and math.isfinite(wall - wall_here):
            self._offsets[role] = wall - wall_here
        return True

    def current(self, role: str) -> bytes | None:
        """The incarnation of ``role`` heard last (None: none heard, or an unsealed fleet)."""
        seen = self._heard.get(role)
        return next(reversed(seen)) if seen else None

    def epochs(self, roles: Iterable[str]) -> tuple[tuple[str, bytes], ...]:
        """(role, current incarnation) of each of ``roles`` heard from, in their order: what a
        mission's heartbeats and release name."""
        out = []
        for role in roles:
            nonce = self.current(role)
            if nonce is not None:
                out.append((role, nonce))
        return tuple(out)

    def above(self) -> int:
        """The highest lease any member reported (0: none): a new lease must be above it."""
        return max(self._floors.values(), default=0)

    def twins(self, now: float) -> dict[str, list[bytes]]:
        """Roles heard from more than one incarnation within ``window`` s of ``now``, with those
        incarnations (the one heard first first)."""
        out: dict[str, list[bytes]] = {}
        for role, seen in self._heard.items():
            recent = [n for n, at in seen.items() if now - at <= self.window]
            if len(recent) > 1:
                out[role] = sorted(recent, key=lambda n: seen[n])
        return out

    def offsets(self) -> dict[str, float]:
        """Each member's last wall-clock offset from the coordinator's (s, + ahead)."""
        return dict(sorted(self._offsets.items()))


def describe_twins(twins: dict[str, list[bytes]]) -> str:
    """``car/0 runs 2 times (incarnations 1a2b3c4d, 5e6f7a8b)``; "" for none."""
    return "; ".join(
        f"{role} runs {len(ns)} times (incarnations {', '.join(n.hex()[:8] for n in ns)})"
        for role, ns in sorted(twins.items())
    )


def describe_offsets(offsets: dict[str, float]) -> str:
    """``car/0 +0.002 s, driver/0 -3600.104 s``; "" for none."""
    return ", ".join(f"{role} {off:+.3f} s" for role, off in offsets.items())


# --------------------------------------------------------------------------------------------
# one coordinator per fleet


@dataclass(frozen=True)
class LeaderParams:
    """``period``: a coordinator's claim, every this many s. ``timeout``: a claim not renewed for
    this long is gone (its coordinator died or was cut off). ``wait``: a coordinator listens this
    long after it starts before it may lead (it must hear a leader that is already there)."""

    period: float = 0.1
    timeout: float = 1.0  # a starved leader's mission lapses after 0.25 s anyway; no flapping
    wait: float = 1.5

    def __post_init__(self) -> None:
        for name in ("period", "timeout", "wait"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ScenarioError(f"leader.{name}", f"must be a finite number > 0, got {v!r}")
        if self.timeout < 3 * self.period:
            raise ScenarioError("leader.timeout", "must be at least three claim periods")
        if self.wait <= self.timeout:
            raise ScenarioError("leader.wait", "must be longer than the timeout")


@dataclass(frozen=True)
class Standing:
    """A coordinator's standing: ``leading``, and when standing by, ``leader`` (the incarnation
    it defers to, empty when it is still listening) and ``why``."""

    leading: bool
    leader: bytes = b""
    why: str = ""


class Leadership:
    """One coordinator's view of the fleet's coordinators (incarnation ``nonce``, started at
    ``start``).

    Rules: a coordinator leads only after listening for ``wait`` s; it does not take the lead
    while another coordinator claims it, or while one that does not lead yet has a smaller
    incarnation (two that start at once: the smaller leads). Of two that both lead (a partition
    healed), the larger steps down. A leader whose claims stopped for ``timeout`` s is gone: a
    standby then takes over. Claims name the claimant's incarnation, so two processes agree on
    who leads without comparing clocks.
    """

    def __init__(self, nonce: bytes, start: float, params: LeaderParams | None = None) -> None:
        self.nonce = nonce
        self.params = params if params is not None else LeaderParams()
        self._start = start
        self._rivals: dict[bytes, tuple[bool, float]] = {}
        self.leading = False
        self.stepped_down = 0

    def heard(self, nonce: bytes, leading: bool, now: float) -> None:
        """Another coordinator's claim (``leading``: it says it leads) arrived at ``now``."""
        if nonce == self.nonce or not nonce:
            return
        self._rivals[nonce] = (leading, now)
        if len(self._rivals) > 16:  # forget the oldest: a flood of claims cannot grow it
            oldest = min(self._rivals, key=lambda n: self._rivals[n][1])
            del self._rivals[oldest]

    def standing(self, now: float) -> Standing:
        """Whether this coordinator leads at ``now`` (updates :attr:`leading`)."""
        p = self.params
        live = {n: lead for n, (lead, at) in self._rivals.items() if now - at <= p.timeout}
        leaders = sorted(n for n, lead in live.items() if lead)
        if self.leading:
            if leaders and leaders[0] < self.nonce:
                self.leading = False
                self.stepped_down += 1
                return Standing(False, leaders[0], "another coordinator leads too (kept: smaller)")
            return Standing(True)
        if leaders:
            return Standing(False, leaders[0], "another coordinator leads this fleet")
        if now - self._start < p.wait:
            return Standing(False, b"", "listening for a coordinator that leads already")
        smaller = sorted(n for n in live if n < self.nonce)
        if smaller:
            return Standing(False, smaller[0], "another coordinator started at the same time")
        self.leading = True
        return Standing(True)
