"""One service's message plumbing: sealed sending, verified receiving, bounded lanes decoded off
zenoh's threads (docs/safety.md: membership and bounded resources).

- Sending: every ``put``, query and reply carries the service's seal
  (:class:`carpush_common.fleet.membership.Sealer`) when the fleet has a secret.
- Receiving: zenoh's callback thread only checks the seal (a stranger's sample is counted and
  dropped there: one HMAC, a few microseconds) and appends the payload to the subscription's
  *lane*, a queue bounded in samples and bytes (a full lane drops the newest, counted). One worker
  thread takes the samples of every lane, each lane in its order and the lanes by arrival (zenoh
  itself does not order samples of different subscriptions), and runs the service's handler on
  it, so that a slow decoder never stalls zenoh and a flood on one key fills only its own lane.
- Heartbeats: :meth:`FleetLink.channel` keeps a key's samples in zenoh's own ring buffer (no
  Python runs when they arrive) for a checker to take (:meth:`Polled.take`) just before it judges
  a lease or a member: a process whose Python threads are starved (CPU, the GIL) then never
  mistakes a heartbeat still waiting for a callback for a silent sender. A sample taken is
  dated the previous take (it arrived after that; the early end, the safe side).
- Queries: :meth:`FleetLink.verify_query` checks a query's seal before the service acts on it;
  :meth:`FleetLink.query` keeps only replies sealed by a role that may answer.

Memory held here is at most the sum of the lanes' ``max_bytes`` (a payload above
``messages.MAX_PAYLOAD_BYTES`` is dropped before it is copied). Python 3.8 compatible (the
onboard adapter uses it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from carpush_common.errors import CarpushError, MembershipError
from carpush_common.fleet import membership
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Members, Sealer, Verdict, Verifier
from carpush_common.fleet.messages import MAX_PAYLOAD_BYTES
from carpush_common.fleet.safety import HeartbeatVerdict, Lapse, LapseNotice, SafetyParams
from carpush_common.fleet.tick_profile import TickProfile
from services import transport

SECRET_ENV = "CARPUSH_FLEET_SECRET_FILE"
SAFETY_ENV = "CARPUSH_SAFETY"
# a folder: every link writes its service's TickProfile there as <role>.json, 4 times a second
PROFILE_ENV = "CARPUSH_TICK_PROFILE"
PROFILE_PERIOD = 0.25  # s


@dataclass(frozen=True)
class Received:
    """A sample taken off zenoh: its key, payload, the sender's verified role (None when the
    fleet has no secret, or for a stranger on an open lane), ``stranger`` (its seal failed) and
    ``at``, the ``time.monotonic()`` it arrived; ``nonce``: the sender's incarnation (empty
    when unverified)."""

    key: str
    payload: bytes
    role: str | None
    at: float
    stranger: bool = False
    nonce: bytes = b""


def stop_message(
    drops: transport.DropCounter, rx: Received, engage: bool
) -> msg.EmergencyStop | None:
    """The EmergencyStop in ``rx``: an engage on the ``estop`` key (``engage``), a release on
    ``estop/release``; anything else there (malformed, or the other kind) is a logged, counted
    drop and gives None. Every member that obeys stops reads its stops through this."""
    m = drops.decode_payload(msg.EmergencyStop, rx.key, rx.payload)
    if m is None:
        return None
    if m.engaged != engage:
        why = (
            "a release on the engage key (releases go on estop/release)"
            if engage
            else "an engage on the release key"
        )
        drops.drop(rx.key, why)
        return None
    return m


@dataclass(frozen=True)
class HeardBeat:
    """A mission heartbeat as a receiver's lease took it: the message, the lease's verdict, and
    ``again``: for a stale one, the lapse to tell the coordinator again (or None)."""

    message: msg.MissionHeartbeat
    verdict: HeartbeatVerdict
    again: Lapse | None

    def log_change(self, log: logging.Logger, longest_gap: float | None = None) -> None:
        """Log a mission's start or end, with the lease's longest heartbeat gap (s) if given."""
        if self.verdict not in ("started", "ended"):
            return
        m = self.message
        gap = "" if longest_gap is None else f"; longest heartbeat gap {longest_gap:.3f} s"
        log.info("mission %s (lease %d) %s%s", m.mission, m.lease, self.verdict, gap)


def hear_heartbeat(
    drops: transport.DropCounter,
    rx: Received,
    heartbeat: Callable[..., HeartbeatVerdict],
    notice: LapseNotice,
    strangers: transport.DropCounter | None = None,
) -> HeardBeat | None:
    """The MissionHeartbeat in ``rx`` handed to the receiver's lease (``heartbeat``: a
    ``DriveGate``'s, a car agent's or an onboard driver's) at its arrival time; a malformed one is
    a logged, counted drop (None), one naming another incarnation of this member is counted in
    ``strangers`` (captured earlier and replayed). Every member that holds a lease hears
    heartbeats through this."""
    m = drops.decode_payload(msg.MissionHeartbeat, rx.key, rx.payload)
    if m is None:
        return None
    verdict = heartbeat(m.mission, m.lease, m.live, rx.at, m.epochs)
    if verdict == "foreign" and strangers is not None:
        strangers.drop(rx.key, foreign_reason(m.lease))
    again = notice.stale_heartbeat(m.lease, rx.at) if verdict == "stale" else None
    return HeardBeat(m, verdict, again)


def foreign_reason(lease: int) -> str:
    return (
        f"lease {lease} names another incarnation of this member (captured before this process "
        "started and replayed, or a coordinator that never heard it)"
    )


TWIN_QUERY_S = 1.0  # s a starting member asks whether its role's token is declared already


def refuse_a_twin(session: zenoh.Session, token_key: str, role: str) -> None:
    """Raise CarpushError when ``role``'s liveliness token ``token_key`` is declared already:
    another process runs as this member (a second ``carpush car --id 0``), and a second one
    would mix its commands into the first's and hide its death (zenoh reports a token gone only
    when the last one goes). Call before declaring the token."""
    replies = session.liveliness().get(token_key, timeout=TWIN_QUERY_S)
    if any(r.ok is not None for r in replies):
        raise CarpushError(
            f"{role} already runs on this fleet (its liveliness token {token_key} is declared): "
            "a second one is refused; stop the other first"
        )


class TwinWatch:
    """Tells a member when another process seals well-formed messages (of type ``message``, by
    default any) as its role on ``key`` (one of its own keys): two processes answer as one
    member. ``on_twin(nonce)`` runs once per
    other incarnation, on the link's worker thread. Needs the fleet's secret (no seal, no
    nonce). A malformed sample is no twin: the key's own handler counts and drops it."""

    def __init__(
        self,
        link: FleetLink,
        key: str,
        on_twin: Callable[[bytes], None],
        message: type[msg.Message] | None = None,
    ) -> None:
        self._link = link
        self._on_twin = on_twin
        self._decode = msg.decode_any if message is None else message.decode
        self.twins: list[bytes] = []
        link.subscribe(key, self._on_sample, capacity=16)

    def _on_sample(self, rx: Received) -> None:
        mine = self._link.epoch
        if rx.role != self._link.role or not rx.nonce or mine is None or rx.nonce == mine:
            return
        if rx.nonce in self.twins:
            return
        try:
            self._decode(rx.payload)  # the key's own message type, well formed
        except CarpushError:
            return
        if len(self.twins) < 8:
            self.twins.append(rx.nonce)
            self._on_twin(rx.nonce)


class _Lane:
    def __init__(
        self,
        name: str,
        handler: Callable[[Received], None],
        capacity: int,
        max_bytes: int,
        open_: bool,
    ):
        self.name = name
        self.handler = handler
        self.capacity = capacity
        self.max_bytes = max_bytes
        self.open = open_
        self.items: deque[tuple[int, Received]] = deque()
        self.bytes = 0
        self.dropped = 0
        self.high_water = 0


def safety_from_env() -> SafetyParams:
    """The fleet's safety periods: the defaults, or ``$CARPUSH_SAFETY`` ("lease_timeout=0.4,
    lost_after=0.4"): it must be the same for every process of a fleet, like carpush.env.
    Raises ScenarioError for a bad entry."""
    import os

    return SafetyParams.parse(os.environ.get(SAFETY_ENV, ""))


def member_settings(args: argparse.Namespace) -> tuple[zenoh.Config, bytes | None, SafetyParams]:
    """A fleet member's zenoh configuration (its transport flags), fleet secret
    (``--fleet-secret-file``) and safety periods (``$CARPUSH_SAFETY``). Raises CarpushError for
    a bad one: the service's main exits 2."""
    return transport.config_from_args(args), load_secret(args.fleet_secret_file), safety_from_env()


def load_secret(path: str | None) -> bytes | None:
    """The secret named by ``--fleet-secret-file`` (or ``$CARPUSH_FLEET_SECRET_FILE``); None
    when neither is set. Raises MembershipError for an unreadable or malformed secret, or a
    file its group or others may read (``chmod 600``)."""
    import os
    import sys

    from carpush_common.fleet.security import exposure

    path = path or os.environ.get(SECRET_ENV) or None
    if path is None:
        return None
    try:
        if path == "-":
            text = sys.stdin.readline()
        else:
            problem = exposure("the fleet secret", path, os.stat(path).st_mode)
            if problem:
                raise MembershipError(problem)
            text = Path(path).read_text()
    except OSError as err:
        raise MembershipError(f"cannot read the fleet secret {path}: {err}") from None
    return membership.parse_secret(text)


class FleetLink:
    """Sealed publishers, verified lanes and queries for one service of ``fleet``.

    ``role``: this service's role ("car/0", "coordinator", ...). ``secret``: the fleet's secret,
    or None to verify nothing (a warning is logged). ``members``: the declared members.
    Call :meth:`start` once every subscription is declared, :meth:`close` at the end.
    """

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        role: str,
        secret: bytes | None,
        members: Members,
        log: logging.Logger,
        drops: transport.DropCounter | None = None,
    ) -> None:
        self.session = session
        self.fleet = fleet
        self.role = role
        self.members = members
        self.log = log
        self.drops = drops if drops is not None else transport.DropCounter(log)
        # where this service's time goes (module docstring of carpush_common.fleet.tick_profile)
        self.profile = TickProfile()
        self.drops.profile = self.profile
        self.strangers = transport.DropCounter(log, "sample from a stranger")
        self.lane_drops = transport.DropCounter(log, "sample (lane full)")
        self._secret = secret
        self._sealer = Sealer(secret, role) if secret is not None else None
        self._verifier = Verifier(secret, members)
        self._verify_lock = threading.Lock()
        self._cv = threading.Condition()
        self._lanes: list[_Lane] = []
        self._subs: list[Any] = []
        self._stamp = 0
        self._closed = False
        self._thread: threading.Thread | None = None
        if secret is None:
            log.warning(
                "no fleet secret: samples are not verified, any process on the network can pose "
                "as a member (give --fleet-secret-file; docs/safety.md)"
            )

    @property
    def sealed(self) -> bool:
        return self._sealer is not None

    @property
    def epoch_text(self) -> str:
        """The incarnation's first 8 hex digits, for the log ("-" without a secret)."""
        return self.epoch.hex()[:8] if self.epoch is not None else "-"

    @property
    def epoch(self) -> bytes | None:
        """This process's incarnation: the random nonce of its seals (None without a secret).
        A member's drive gate takes only heartbeats and releases that name it."""
        return self._sealer.nonce if self._sealer is not None else None

    # ---------------------------------------------------------------------------------------
    # sending

    def seal(self, key: str, payload: bytes) -> bytes | None:
        if self._sealer is None:
            return None
        t0 = time.perf_counter()
        att = self._sealer.seal(key, payload)
        self.profile.add("seal", time.perf_counter() - t0)
        return att

    def put(self, publisher: zenoh.Publisher, key: str, payload: bytes) -> None:
        att = self.seal(key, payload)
        t0 = time.perf_counter()
        publisher.put(payload, attachment=att)
        self.profile.add("put", time.perf_counter() - t0)

    def publisher(self, key: str, **qos: Any) -> SealedPublisher:
        return SealedPublisher(self, key, self.session.declare_publisher(key, **qos))

    def reply(self, query: zenoh.Query, key: str, payload: bytes) -> None:
        query.reply(key, payload, attachment=self.seal(key, payload))

    def query(self, key: str, payload: bytes, timeout: float) -> list[Received]:
        """Query ``key``; the replies sealed by a role that may answer (all when unverified)."""
        att = self.seal(key, payload)
        roles = membership.allowed(self.fleet, key, "reply")
        out = []
        for r in self.session.get(key, payload=payload, attachment=att, timeout=timeout):
            if r.ok is None:
                continue
            data = bytes(r.ok.payload.to_bytes())
            verdict = self._verify(key, data, r.ok.attachment, roles)
            if verdict.ok:
                out.append(Received(key, data, verdict.role, time.monotonic(), nonce=verdict.nonce))
            else:
                self.strangers.drop(key, f"reply: {verdict.reason}")
        return out

    def query_answered(self, key: str, payload: bytes, timeout: float) -> list[Received]:
        """:meth:`query`, sent again while nobody answered, until ``timeout`` s: a session just
        opened (or a queryable just declared) may not be known yet, and then a query reaches
        nobody and ends at once, so resending it cannot reach anyone twice."""
        deadline = time.monotonic() + timeout
        replies = self.query(key, payload, timeout)
        while not replies and time.monotonic() < deadline - 0.1:
            time.sleep(0.1)
            replies = self.query(key, payload, max(0.1, deadline - time.monotonic()))
        return replies

    # ---------------------------------------------------------------------------------------
    # receiving

    def _verify(
        self,
        key: str,
        data: bytes,
        attachment: zenoh.ZBytes | None,
        roles: Iterable[str],
        verifier: Verifier | None = None,
    ) -> Verdict:
        att = None if attachment is None else bytes(attachment.to_bytes())
        t0 = time.perf_counter()
        with self._verify_lock:
            verdict = (verifier or self._verifier).verify(key, data, att, roles)
        self.profile.add("verify", time.perf_counter() - t0)
        return verdict

    def verifier(self) -> Verifier:
        """A verifier of its own (its own replay windows) for a subscription that may see the
        same samples as another one."""
        return Verifier(self._secret, self.members)

    def verify_query(self, query: zenoh.Query, key: str) -> tuple[bytes, Verdict]:
        """A query's payload and what its seal proves (the caller refuses it when not ok and
        counts it: :meth:`refused`)."""
        data = b"" if query.payload is None else bytes(query.payload.to_bytes())
        roles = membership.allowed(self.fleet, key, "query")
        return data, self._verify(key, data, query.attachment, roles)

    def refused(self, key: str, reason: str) -> None:
        self.strangers.drop(key, reason)

    def channel(self, key: str, capacity: int = 64) -> Polled:
        """A polled subscription to ``key`` (module docstring): the newest ``capacity`` samples
        wait in zenoh's ring buffer until :meth:`Polled.take`."""
        polled = Polled(self, key, capacity)
        self._subs.append(polled.sub)
        return polled

    def subscribe(
        self,
        key: str,
        handler: Callable[[Received], None],
        capacity: int = 64,
        max_bytes: int = 2 * MAX_PAYLOAD_BYTES,
        open_to_strangers: bool = False,
    ) -> None:
        """Run ``handler`` on the worker thread for every sample on ``key`` (a key expression)
        from a role that may send there. ``open_to_strangers``: a stranger's sample is counted
        but still handled, with ``stranger`` set (the e-stop: stopping is always honoured)."""
        lane = _Lane(key, handler, capacity, max_bytes, open_to_strangers)
        self._lanes.append(lane)
        self._subs.append(self.session.declare_subscriber(key, self._callback(lane)))

    def _callback(self, lane: _Lane) -> Callable[[zenoh.Sample], None]:
        fleet = self.fleet

        def on_sample(sample: zenoh.Sample) -> None:
            at = time.monotonic()
            key = str(sample.key_expr)
            data = bytes(sample.payload.to_bytes())
            if len(data) > MAX_PAYLOAD_BYTES:
                self.drops.drop(key, f"payload of {len(data)} B above {MAX_PAYLOAD_BYTES} B")
                return
            verdict = self._verify(key, data, sample.attachment, membership.allowed(fleet, key))
            if not verdict.ok:
                self.strangers.drop(key, verdict.reason)
                if not lane.open:
                    return
            self._push(lane, Received(key, data, verdict.role, at, not verdict.ok, verdict.nonce))

        return on_sample

    def _push(self, lane: _Lane, rx: Received) -> None:
        with self._cv:
            if len(lane.items) >= lane.capacity or lane.bytes + len(rx.payload) > lane.max_bytes:
                lane.dropped += 1
                full = True
            else:
                self._stamp += 1
                lane.items.append((self._stamp, rx))
                lane.bytes += len(rx.payload)
                lane.high_water = max(lane.high_water, len(lane.items))
                self._cv.notify()
                full = False
        if full:
            self.lane_drops.drop(rx.key, f"lane {lane.name} full ({lane.capacity} samples)")

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="fleet-link", daemon=True)
            self._thread.start()
            folder = os.environ.get(PROFILE_ENV)
            if folder:
                path = Path(folder) / (self.role.replace("/", "-") + ".json")
                threading.Thread(
                    target=self._write_profile, args=(path,), name="tick-profile", daemon=True
                ).start()

    def _write_profile(self, path: Path) -> None:
        """Write :attr:`profile` to ``path`` every ``PROFILE_PERIOD`` s (atomically), stamped
        with ``time.monotonic()`` (one clock for every process of the machine)."""
        tmp = path.with_suffix(".tmp")
        while not self._closed:
            snap: dict[str, Any] = dict(self.profile.snapshot(), role=self.role)
            snap["written"] = time.monotonic()
            try:
                tmp.write_text(json.dumps(snap))
                tmp.replace(path)
            except OSError as err:
                self.log.warning("tick profile not written to %s: %s", path, err)
                return
            time.sleep(PROFILE_PERIOD)

    def _next(self) -> tuple[_Lane, Received] | None:
        with self._cv:
            while not self._closed:
                heads = [lane for lane in self._lanes if lane.items]
                if heads:
                    lane = min(heads, key=lambda ln: ln.items[0][0])
                    _, rx = lane.items.popleft()
                    lane.bytes -= len(rx.payload)
                    return lane, rx
                self._cv.wait(0.5)
        return None

    def _work(self) -> None:
        while (item := self._next()) is not None:
            lane, rx = item
            t0 = time.perf_counter()
            # from zenoh's callback to this thread (perf_counter and monotonic share a clock)
            self.profile.add("handoff", max(0.0, time.monotonic() - rx.at))
            try:
                lane.handler(rx)
            except CarpushError as err:
                self.drops.drop(rx.key, str(err))
            except Exception:  # a handler bug must not end the service's reception
                self.log.exception("handler for %s failed", rx.key)
            self.profile.add("handlers", time.perf_counter() - t0)

    def lanes(self) -> dict[str, tuple[int, int, int]]:
        """Per lane: (samples queued, highest queued, dropped as full)."""
        with self._cv:
            return {ln.name: (len(ln.items), ln.high_water, ln.dropped) for ln in self._lanes}

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        for s in self._subs:
            with contextlib.suppress(zenoh.ZError):
                s.undeclare()
        self._subs.clear()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)


class SealedPublisher:
    """A zenoh publisher whose every put carries its link's seal."""

    def __init__(self, link: FleetLink, key: str, publisher: zenoh.Publisher) -> None:
        self.link = link
        self.key = key
        self._pub = publisher

    def put(self, payload: bytes) -> None:
        self.link.put(self._pub, self.key, payload)

    def undeclare(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._pub.undeclare()


class Polled:
    """A subscription whose samples wait in zenoh's ring buffer (see :meth:`FleetLink.channel`)."""

    def __init__(self, link: FleetLink, key: str, capacity: int) -> None:
        self.link = link
        self.key = key
        self.sub = link.session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._verifier = link.verifier()  # a lane may hear the same samples
        self._last = time.monotonic()
        self._lock = threading.Lock()

    def take(self, now: float) -> list[Received]:
        """Every sample that arrived since the last take, verified (strangers are counted and
        left out, unless an open lane would keep them: not here), each dated the last take."""
        with self._lock:
            at, self._last = self._last, now
            out: list[Received] = []
            while True:
                sample = self.sub.try_recv()
                if sample is None:
                    return out
                key = str(sample.key_expr)
                data = bytes(sample.payload.to_bytes())
                if len(data) > MAX_PAYLOAD_BYTES:
                    self.link.drops.drop(key, f"payload of {len(data)} B above the cap")
                    continue
                roles = membership.allowed(self.link.fleet, key)
                verdict = self.link._verify(key, data, sample.attachment, roles, self._verifier)
                if not verdict.ok:
                    self.link.strangers.drop(key, verdict.reason)
                    continue
                out.append(Received(key, data, verdict.role, at, nonce=verdict.nonce))
