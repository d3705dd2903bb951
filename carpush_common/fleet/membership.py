"""Fleet membership at the protocol level: who counts, and how a sample proves it.

The fleet's declared members are its roles: ``sim`` (the simulator, or ``carpush mushr --world``
on a real fleet), ``coordinator``, ``car/<i>`` (controllers) and, on a real fleet, ``driver/<i>``
(onboard adapters) for i < the scenario's car count, and ``operator`` (``carpush run``'s own
session, ``carpush estop``, tools). Anything else is a stranger: its samples, queries and
liveliness tokens are ignored and counted.

Zenoh itself does not say who sent a sample: ``Sample.source_info`` is absent unless the sender
sets it, and then it is whatever the sender wrote; a liveliness token carries only its key. So a
member proves itself with a *seal*, the sample's attachment, made with the fleet's shared secret
(``carpush run`` makes a fresh one per run; a real fleet keeps one in a file)::

    b"CPS1" | role length (1 byte) | role | nonce (8 bytes) | seq (8 bytes, big endian) | mac (16)
    mac = HMAC-SHA256(secret, b"CPS1" | key | 0 | role | nonce | seq | payload)[:16]

The MAC binds the payload to its key expression and the claimed role; ``nonce`` names the
sender's incarnation (random per process start) and ``seq`` counts its seals, so a receiver
rejects a replayed or re-ordered-beyond-the-window sample (:class:`Verifier`). A receiver then
checks that the role is declared and may send on that key (:func:`allowed`, the same plan the
transport-level access control enforces).

What this guarantees without transport security (TLS and access control, docs/security.md): a
process without the secret can neither drive, reset nor command anything, nor keep a dead mission
alive, nor be counted as a member; a recording replayed into a live fleet is ignored. What it
cannot: every member holds the same secret, so a compromised member can pose as any role; the
payloads are readable by anyone on the network; a stranger can still flood (bounded and counted,
docs/safety.md) and engage the emergency stop (always honoured: stopping is the safe side); a
liveliness token cannot be sealed, so a stranger can hold a member's token: the coordinator
therefore also requires each member's sealed heartbeat. Without a secret (a fleet started by
hand without ``--fleet-secret-file``) nothing is verified and only the undeclared roles and
tokens are refused.

Python 3.8 compatible (the onboard adapter uses it). Pure: the caller supplies the secret.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import struct
import threading
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass

from carpush_common.errors import MembershipError
from carpush_common.fleet import keys, topology

SEAL_MAGIC = b"CPS1"
NONCE_BYTES = 8
MAC_BYTES = 16
MIN_SECRET_BYTES = 16
MAX_ROLE_BYTES = 32
REPLAY_WINDOW = 64  # seals of one sender on one key that may arrive out of order
INCARNATIONS = 8  # sender incarnations (process starts) remembered per role
KEYS_PER_SENDER = 64  # keys one sender incarnation sends on, remembered per role
ANY_MEMBER = topology.ANY_MEMBER

SINGLE_ROLES = tuple(r.name for r in topology.ROLES if r.seals and not r.per_car)
INDEXED_ROLES = tuple(r.name.split("/")[0] for r in topology.ROLES if r.seals and r.per_car)


def parse_secret(text: str) -> bytes:
    """The fleet secret from its text form: hexadecimal, at least 16 bytes; MembershipError."""
    t = text.strip()
    try:
        secret = bytes.fromhex(t)
    except ValueError:
        raise MembershipError("the fleet secret must be hexadecimal (e.g. 64 hex digits)") from None
    if len(secret) < MIN_SECRET_BYTES:
        raise MembershipError(
            f"the fleet secret has {len(secret)} bytes, at least {MIN_SECRET_BYTES} are needed"
        )
    return secret


def role_index(role: str) -> tuple[str, int]:
    """("car", 3) for "car/3", ("sim", -1) for "sim"; MembershipError for anything else."""
    if role in SINGLE_ROLES:
        return role, -1
    kind, _, index = role.partition("/")
    if kind in INDEXED_ROLES and index.isdigit() and (index == "0" or not index.startswith("0")):
        return kind, int(index)
    raise MembershipError(f"{role!r} is not a role")


class Members:
    """The declared members of a fleet of ``n_cars`` cars; ``drivers``: a real fleet, whose
    cars have onboard adapters (``driver/<i>``)."""

    def __init__(self, n_cars: int, drivers: bool = False) -> None:
        if n_cars < 0:
            raise MembershipError(f"a fleet has 0 or more cars, got {n_cars}")
        self.n_cars = n_cars
        self.drivers = drivers

    def __contains__(self, role: object) -> bool:
        if not isinstance(role, str):
            return False
        try:
            kind, i = role_index(role)
        except MembershipError:
            return False
        if kind == "driver" and not self.drivers:
            return False
        return i < self.n_cars

    def mission_needs(self) -> tuple[list[str], list[str]]:
        """The members a mission needs, ``(by liveliness token, by heartbeat)``: the simulator,
        every car controller and (a real fleet) every onboard adapter hold tokens; the
        controllers and adapters are also heard (their status and state streams). The
        coordinator refuses a mission while any is missing, and fails it when one goes."""
        heard = [f"car/{i}" for i in range(self.n_cars)]
        if self.drivers:
            heard += [f"driver/{i}" for i in range(self.n_cars)]
        return ["sim", *heard], heard

    def gate_holders(self) -> list[str]:
        """The members with a drive gate, which a mission's heartbeats and its stop's release
        name by incarnation: the simulator, every car controller and (a real fleet) every
        onboard adapter."""
        return self.mission_needs()[0]

    def token_holders(self) -> list[str]:
        """The members that hold a liveliness token (every declared one but ``operator``)."""
        out = ["sim", "coordinator"] + [f"car/{i}" for i in range(self.n_cars)]
        if self.drivers:
            out += [f"driver/{i}" for i in range(self.n_cars)]
        return out


def allowed(fleet: str, key: str, action: str = "put") -> frozenset[str]:
    """The roles that may ``action`` ("put", "query" or "reply") on data key ``key`` of
    ``fleet``; {ANY_MEMBER} for the e-stop; empty for a key no role sends on. Read off the
    fleet's table (:data:`carpush_common.fleet.topology.FLOWS`): a put flow's senders, a query
    flow's askers (query) and answerers (reply)."""
    if action not in ("put", "query", "reply"):
        raise MembershipError(f"action must be put, query or reply, got {action!r}")
    root = keys.fleet_root(fleet) + "/"
    if not key.startswith(root):
        return frozenset()
    out: set[str] = set()
    for flow, car in topology.match(key[len(root) :]):
        if flow.query != (action != "put"):
            continue
        names = flow.receivers if action == "query" else flow.senders
        out.update(topology.expand(name, car) for name in names)
    return frozenset(out)


def _mac(secret: bytes, key: str, role: bytes, nonce: bytes, seq: int, payload: bytes) -> bytes:
    data = b"".join((SEAL_MAGIC, key.encode(), b"\0", role, nonce, struct.pack(">Q", seq), payload))
    return hmac.new(secret, data, hashlib.sha256).digest()[:MAC_BYTES]


class Sealer:
    """Seals what one member sends (thread-safe: one sequence per process incarnation)."""

    def __init__(self, secret: bytes, role: str, nonce: bytes | None = None) -> None:
        if len(secret) < MIN_SECRET_BYTES:
            raise MembershipError(f"the fleet secret needs at least {MIN_SECRET_BYTES} bytes")
        role_index(role)
        self.role = role
        self._role = role.encode()
        self._secret = secret
        self.nonce = nonce if nonce is not None else os.urandom(NONCE_BYTES)
        if len(self.nonce) != NONCE_BYTES:
            raise MembershipError(f"a nonce has {NONCE_BYTES} bytes")
        self._seq = 0
        self._lock = threading.Lock()

    def seal(self, key: str, payload: bytes) -> bytes:
        """The attachment for ``payload`` sent on ``key``."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        mac = _mac(self._secret, key, self._role, self.nonce, seq, payload)
        head = SEAL_MAGIC + bytes([len(self._role)]) + self._role
        return head + self.nonce + struct.pack(">Q", seq) + mac


class _Window:
    """Sliding anti-replay window of one sender incarnation: the highest seq and a bitmap of
    the REPLAY_WINDOW below it."""

    def __init__(self) -> None:
        self.high = 0
        self.bits = 0

    def accept(self, seq: int) -> str:
        if seq > self.high:
            shift = seq - self.high
            self.bits = (
                ((self.bits << shift) | 1) & ((1 << REPLAY_WINDOW) - 1)
                if shift < REPLAY_WINDOW
                else 1
            )
            self.high = seq
            return ""
        back = self.high - seq
        if back >= REPLAY_WINDOW:
            return "too old (replayed?)"
        if self.bits >> back & 1:
            return "replayed"
        self.bits |= 1 << back
        return ""


@dataclass(frozen=True)
class Verdict:
    """What a seal proved: ``role`` (None when unverified: no secret, or refused), ``nonce``
    (the sender's incarnation, empty when unverified) and, when refused, ``reason`` (empty when
    accepted)."""

    role: str | None
    reason: str = ""
    nonce: bytes = b""

    @property
    def ok(self) -> bool:
        return not self.reason


class Verifier:
    """Checks seals against the fleet's secret and its declared ``members``.

    Without a secret every sample is accepted unverified (role None). Not thread-safe: one per
    receiving thread, or the caller holds a lock.
    """

    def __init__(self, secret: bytes | None, members: Members) -> None:
        if secret is not None and len(secret) < MIN_SECRET_BYTES:
            raise MembershipError(f"the fleet secret needs at least {MIN_SECRET_BYTES} bytes")
        self._secret = secret
        self.members = members
        # windows per role, by (incarnation nonce, key): the seal covers the key, so a replay on
        # another key fails its MAC; one window per key keeps the lanes of different keys, which
        # deliver in their own order, from pushing each other's seals out of a shared window
        self._seen: dict[str, OrderedDict[tuple[bytes, str], _Window]] = {}

    @property
    def verifying(self) -> bool:
        return self._secret is not None

    def verify(
        self, key: str, payload: bytes, attachment: bytes | None, roles: Iterable[str]
    ) -> Verdict:
        """The sender of ``payload`` on ``key`` if its seal is good, its role declared and in
        ``roles`` (or ``roles`` holds ANY_MEMBER), and the seal is not a replay."""
        if self._secret is None:
            return Verdict(None)
        if not attachment:
            return Verdict(None, "no seal (not a member of this fleet)")
        a = bytes(attachment)
        n = len(SEAL_MAGIC)
        if len(a) < n + 1 or a[:n] != SEAL_MAGIC:
            return Verdict(None, "not a carpush seal")
        r = a[n]
        body = a[n + 1 :]
        if r == 0 or r > MAX_ROLE_BYTES or len(body) != r + NONCE_BYTES + 8 + MAC_BYTES:
            return Verdict(None, "malformed seal")
        role_b = body[:r]
        nonce = body[r : r + NONCE_BYTES]
        (seq,) = struct.unpack(">Q", body[r + NONCE_BYTES : r + NONCE_BYTES + 8])
        mac = body[r + NONCE_BYTES + 8 :]
        if not hmac.compare_digest(mac, _mac(self._secret, key, role_b, nonce, seq, payload)):
            return Verdict(None, "bad seal (not this fleet's secret, or altered)")
        role = role_b.decode(errors="replace")
        if role not in self.members:
            return Verdict(None, f"role {role!r} is not a declared member")
        wanted = set(roles)
        if ANY_MEMBER not in wanted and role not in wanted:
            return Verdict(None, f"{role} may not send on this key")
        seen = self._seen.setdefault(role, OrderedDict())
        window = seen.get((nonce, key))
        if window is None:
            window = seen[(nonce, key)] = _Window()
            while len(seen) > INCARNATIONS * KEYS_PER_SENDER:
                seen.popitem(last=False)
        else:
            seen.move_to_end((nonce, key))
        why = window.accept(seq)
        if why:
            return Verdict(None, f"{role}: seal {seq} {why}")
        return Verdict(role, nonce=nonce)
