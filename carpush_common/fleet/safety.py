"""The fleet's safety rules as pure state machines (docs/safety.md states the invariants).

Nothing here does I/O or reads a clock: every ``now`` is ``time.monotonic()`` seconds given by the
caller, so each rule is tested without a network or a wait. The services are thin shells: they
feed these objects what arrives and publish what they return.

- :class:`SafetyParams`: every period and timeout, with the margins they imply.
- :class:`MissionLease`: one receiver's view of the coordinator's mission heartbeat. A mission's
  lease starts with its first heartbeat, is renewed by each one, ends cleanly with a heartbeat that
  says so, and *lapses* when none came for ``lease_timeout`` s. A lease that ended or lapsed is
  over for good here: its later heartbeats are stale (nothing resumes; a new mission gets a new
  lease id, and ids only grow).
- :class:`DriveGate`: the lease plus the latched emergency stop: may this simulator, onboard
  adapter or controller drive now? The latch is released only by the coordinator's release for a
  new lease.
- :class:`MissionBeacon`: the coordinator's side: which heartbeats, e-stop re-assertions and
  status re-publications are due now.
- :class:`MemberMonitor`: the coordinator's view of the declared members' own heartbeats and
  liveliness tokens: who is lost, and why.

A checker that is itself starved (its process did not run for ``stall_threshold`` s) waits
``stall_grace`` s before judging anyone, so that what arrived meanwhile is delivered first.

Python 3.8 compatible (the onboard adapter runs on ROS 1 Noetic's Python): no newer syntax or
standard-library calls. Not thread-safe: callers hold their own lock.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from typing import Literal, get_args

from carpush_common.errors import ScenarioError

GateState = Literal["drive", "estop", "no_mission"]
GATE_STATES: tuple[GateState, ...] = get_args(GateState)
LossKind = Literal["token", "silent"]
LOSS_KINDS: tuple[LossKind, ...] = get_args(LossKind)


@dataclass(frozen=True)
class SafetyParams:
    """Periods and timeouts of the safety rules (s of ``time.monotonic()``).

    ``heartbeat_period``: the coordinator's mission heartbeat (20 Hz). ``lease_timeout``: without
    a heartbeat for this long a receiver's lease lapses (it zeroes its commands at its next
    check, within 0.02 s in an adapter, the simulator and a controller: within 0.3 s of the
    last heartbeat; the simulator's physics sees it at its next 0.05 s step). ``member_period``: each car
    controller's own heartbeat (its status). ``lost_after``: a member unheard for this long is
    lost; ``lost_after_lockstep`` in lockstep, where nothing moves until every live car answered
    its tick or the sim's 1 s command timeout passed, so that a stall cannot move anything first.
    ``lease_timeout_lockstep``: the lease's timeout in lockstep, where the simulator steps only on
    the coordinator's tick acknowledgement, so a hung coordinator moves nothing anyway (at most
    the one step it acknowledged) and a loaded machine's stall must not end a trial. ``estop_repeat``: an engaged e-stop is re-asserted this often. ``status_repeat``: a
    finished mission's status is re-published this often. ``end_beats``: heartbeats that end a
    lease cleanly. ``stall_threshold`` / ``stall_grace``: see the module docstring.
    ``loss_window``: after a first lost member (every car stops at once) the coordinator waits
    this long for more before it names the failure (all at once: the link).
    """

    heartbeat_period: float = 0.05
    lease_timeout: float = 0.25
    member_period: float = 0.05
    lost_after: float = 0.25
    lost_after_lockstep: float = 0.8
    lease_timeout_lockstep: float = 0.8
    estop_repeat: float = 0.2
    status_repeat: float = 0.5
    end_beats: int = 3
    stall_threshold: float = 0.1
    stall_grace: float = 0.1
    loss_window: float = 0.1

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ScenarioError(f"safety.{f.name}", f"must be a finite number > 0, got {v!r}")
        if self.lease_timeout < 2.0 * self.heartbeat_period:
            raise ScenarioError(
                "safety.lease_timeout",
                f"{self.lease_timeout} s is under two heartbeat periods ({self.heartbeat_period} s)",
            )
        if self.lost_after < 2.0 * self.member_period:
            raise ScenarioError(
                "safety.lost_after",
                f"{self.lost_after} s is under two member periods ({self.member_period} s)",
            )
        if self.lease_timeout_lockstep < self.lease_timeout:
            raise ScenarioError(
                "safety.lease_timeout_lockstep",
                f"{self.lease_timeout_lockstep} s is under lease_timeout ({self.lease_timeout} s)",
            )
        if self.lost_after_lockstep < self.lost_after:
            raise ScenarioError(
                "safety.lost_after_lockstep",
                f"{self.lost_after_lockstep} s is under lost_after ({self.lost_after} s)",
            )

    @classmethod
    def parse(cls, text: str) -> SafetyParams:
        """Params from ``"name=value,name=value"`` (the rest at their defaults); "" gives the
        defaults. Raises ScenarioError naming a bad entry."""
        known = {f.name: f.type for f in fields(cls)}
        values: dict[str, float | int] = {}
        for part in (p.strip() for p in text.split(",")):
            if not part:
                continue
            name, sep, value = part.partition("=")
            name = name.strip()
            if not sep or name not in known:
                raise ScenarioError(
                    "safety", f"{part!r}: expected name=value with a name of {', '.join(known)}"
                )
            try:
                values[name] = int(value) if name == "end_beats" else float(value)
            except ValueError:
                raise ScenarioError(f"safety.{name}", f"not a number: {value!r}") from None
        return cls(**values)  # type: ignore[arg-type]

    @property
    def coordinator_stall_margin(self) -> float:
        """The longest the coordinator may stall without any lease lapsing (s)."""
        return self.lease_timeout - self.heartbeat_period

    @property
    def member_stall_margin(self) -> float:
        """The longest a car controller may stall without being declared lost (s)."""
        return self.lost_after - self.member_period


class _StallGuard:
    """Tells when its own checker was starved, and holds judgment for ``grace`` s after."""

    def __init__(self, threshold: float, grace: float) -> None:
        self.threshold = threshold
        self.grace = grace
        self._last: float | None = None
        self._until = -math.inf
        self.stalls = 0

    def may_judge(self, now: float) -> bool:
        if self._last is not None and now - self._last > self.threshold:
            self._until = now + self.grace
            self.stalls += 1
        self._last = now
        return now >= self._until


@dataclass(frozen=True)
class Lapse:
    """A lease that ended without its mission saying so: ``silent_s`` since its last heartbeat
    (0 when ``cause`` is not the timeout). ``cause``: "timeout" or "coordinator_lost"."""

    mission: str
    lease: int
    silent_s: float
    cause: str = "timeout"

    def describe(self) -> str:
        if self.cause == "timeout":
            return (
                f"mission {self.mission} lease lapsed: no heartbeat for {self.silent_s:.2f} s "
                "(coordinator hung or the link lost)"
            )
        return f"mission {self.mission} lease lapsed: the coordinator's liveliness token went away"


HeartbeatVerdict = Literal["started", "renewed", "ended", "stale", "foreign"]
HEARTBEAT_VERDICTS: tuple[HeartbeatVerdict, ...] = get_args(HeartbeatVerdict)


class MissionLease:
    """One receiver's mission lease (see the module docstring).

    ``floor``: every lease id up to it is over here (ended, lapsed, or passed by a newer one);
    a heartbeat or e-stop about such a lease is stale.
    """

    def __init__(self, params: SafetyParams | None = None) -> None:
        self.params = params if params is not None else SafetyParams()
        self.mission = ""
        self.lease = 0
        self.floor = 0
        self._last = -math.inf
        self.lockstep = False  # which timeout applies: lease_timeout_lockstep in lockstep
        self._stall = _StallGuard(self.params.stall_threshold, self.params.stall_grace)
        self.lapses = 0
        self.stale = 0
        self.longest_gap = 0.0  # s, the longest between two heartbeats of the current lease

    @property
    def live(self) -> bool:
        return self.lease != 0

    @property
    def highest(self) -> int:
        """The highest lease id seen here (0: none): a coordinator starts its leases above the
        members' (``lease_floor`` in their status), so that ids grow whatever its clock says."""
        return max(self.floor, self.lease)

    def is_stale(self, lease: int) -> bool:
        """True when ``lease`` (> 0) is over here."""
        return 0 < lease <= self.floor and lease != self.lease

    def heartbeat(self, mission: str, lease: int, live: bool, now: float) -> HeartbeatVerdict:
        """A heartbeat received at ``now``: one of :data:`HEARTBEAT_VERDICTS`. "stale": the lease
        is over here (the caller re-asserts its e-stop about it, so the coordinator learns)."""
        if lease <= 0 or self.is_stale(lease) or (self.lease and lease < self.lease):
            self.stale += 1
            return "stale"
        if lease != self.lease:
            if self.lease:
                self.floor = max(self.floor, self.lease)  # a newer mission passes the old one
            if not live:
                self.floor = max(self.floor, lease)
                return "ended"
            self.mission, self.lease, self._last = mission, lease, now
            self.longest_gap = 0.0
            return "started"
        if not live:
            self._end()
            return "ended"
        self.longest_gap = max(self.longest_gap, now - self._last)
        self._last = max(self._last, now)
        return "renewed"

    @property
    def timeout(self) -> float:
        """The silence (s) after which the live lease lapses, for the current clock mode."""
        p = self.params
        return p.lease_timeout_lockstep if self.lockstep else p.lease_timeout

    def check(self, now: float) -> Lapse | None:
        """The lapse, if the live lease went silent for longer than :attr:`timeout`."""
        judge = self._stall.may_judge(now)
        if not self.lease or not judge:
            return None
        silent = now - self._last
        if silent <= self.timeout:
            return None
        lapse = Lapse(self.mission, self.lease, silent)
        self._end()
        self.lapses += 1
        return lapse

    def lapse_now(self, cause: str = "coordinator_lost") -> Lapse | None:
        """End the live lease at once (the coordinator's liveliness token went away)."""
        if not self.lease:
            return None
        lapse = Lapse(self.mission, self.lease, 0.0, cause)
        self._end()
        self.lapses += 1
        return lapse

    def pass_to(self, lease: int) -> None:
        """Every lease below ``lease`` is over (the coordinator released the stop for it)."""
        self.floor = max(self.floor, lease - 1)
        if self.lease and self.lease < lease:
            self._end()

    def _end(self) -> None:
        self.floor = max(self.floor, self.lease)
        self.mission, self.lease, self._last = "", 0, -math.inf


@dataclass(frozen=True)
class StopRecord:
    """An engaged emergency stop: who engaged it, why, about which lease (0: the whole fleet)."""

    source: str
    reason: str
    lease: int
    since: float


EngageVerdict = Literal["engaged", "again", "stale"]
ENGAGE_VERDICTS: tuple[EngageVerdict, ...] = get_args(EngageVerdict)


class DriveGate:
    """The mission lease and the e-stop latch of one simulator, adapter or controller.

    It may drive only with a live lease and the latch released. A release comes from the
    coordinator only (the shell checks the sender), for the new mission's lease; it also passes
    every older lease, and releases once: a release of the lease released already changes
    nothing (a copy replayed after a later stop does not undo it). An engage about a lease that
    is over here is stale and ignored.

    Bound to its member's incarnation (:meth:`bind`: the role and the random nonce of its seals),
    it takes only heartbeats and releases that name that incarnation ("foreign" otherwise,
    counted): whatever was captured from the wire before this process started names another
    one, so no replay drives or releases it. Unbound (a fleet without a secret), it checks none.
    """

    def __init__(self, params: SafetyParams | None = None) -> None:
        self.lease = MissionLease(params)
        self.stop: StopRecord | None = None
        self.released_lease = 0
        self.engages = 0
        self.role = ""
        self.epoch: bytes | None = None
        self.foreign = 0  # heartbeats and releases that named another incarnation (or none)

    def bind(self, role: str, epoch: bytes | None) -> None:
        """Take only heartbeats and releases naming ``role``'s incarnation ``epoch`` (None: any)."""
        self.role, self.epoch = role, epoch

    def _mine(self, epochs: Sequence[tuple[str, bytes]] | None) -> bool:
        if self.epoch is None:
            return True
        for role, nonce in epochs or ():
            if role == self.role:
                return nonce == self.epoch
        return False

    @property
    def params(self) -> SafetyParams:
        return self.lease.params

    @property
    def state(self) -> GateState:
        """One of :data:`GATE_STATES`."""
        if self.stop is not None:
            return "estop"
        return "drive" if self.lease.live else "no_mission"

    @property
    def may_drive(self) -> bool:
        return self.state == "drive"

    def heartbeat(
        self,
        mission: str,
        lease: int,
        live: bool,
        now: float,
        epochs: Sequence[tuple[str, bytes]] | None = None,
    ) -> HeartbeatVerdict:
        """A mission heartbeat naming the incarnations ``epochs``: "foreign" (ignored) when
        bound and they do not name this one, else the lease's verdict."""
        if not self._mine(epochs):
            self.foreign += 1
            return "foreign"
        return self.lease.heartbeat(mission, lease, live, now)

    def set_lockstep(self, lockstep: bool) -> None:
        """The fleet's clock mode: in lockstep the lease lapses after ``lease_timeout_lockstep``."""
        self.lease.lockstep = lockstep

    def check(self, now: float) -> Lapse | None:
        return self.lease.check(now)

    def coordinator_lost(self, source: str, now: float) -> Lapse | None:
        """The coordinator's token went away: the lease lapses now and the latch engages (as
        ``source``), until the next mission's release."""
        lapse = self.lease.lapse_now()
        self.engage(source, "coordinator lost", 0, now)
        return lapse

    def engage(self, source: str, reason: str, lease: int, now: float) -> EngageVerdict:
        """An e-stop: one of :data:`ENGAGE_VERDICTS` ("again": it was engaged already)."""
        if self.lease.is_stale(lease):
            return "stale"
        if self.stop is not None:
            return "again"
        self.stop = StopRecord(source, reason, lease, now)
        self.engages += 1
        return "engaged"

    def release(
        self, lease: int, now: float, epochs: Sequence[tuple[str, bytes]] | None = None
    ) -> bool:
        """The coordinator's release for new lease ``lease`` naming the incarnations ``epochs``;
        False if stale (already over, or released already) or foreign (bound, not naming
        this incarnation)."""
        if not self._mine(epochs):
            self.foreign += 1
            return False
        if lease <= 0 or self.lease.is_stale(lease) or lease <= self.released_lease:
            return False
        self.lease.pass_to(lease)
        self.stop = None
        self.released_lease = max(self.released_lease, lease)
        return True


# --------------------------------------------------------------------------------------------
# the coordinator's side


@dataclass(frozen=True)
class Beat:
    """A mission heartbeat to send: lease ``lease`` of ``mission``, number ``seq``, naming the
    members' incarnations ``epochs`` ((role, nonce) pairs)."""

    mission: str
    lease: int
    seq: int
    live: bool
    epochs: tuple[tuple[str, bytes], ...] = ()


DueKind = Literal["beat", "release", "estop", "status"]


@dataclass(frozen=True)
class Due:
    """What the coordinator must publish now: ``beat`` (a heartbeat), ``release`` (the stop's
    release for the new lease ``lease``, repeated a few times), ``estop`` (re-assert the fleet's
    stop, ``reason`` / ``lease``) or ``status`` (re-publish the last mission status)."""

    kind: DueKind
    beat: Beat | None = None
    reason: str = ""
    lease: int = 0


class MissionBeacon:
    """The coordinator's heartbeats, e-stop re-assertions and status re-publications.

    ``first_lease``: lease ids start above it; each mission's lease is also above the highest
    its members report (``above`` of :meth:`start`), so that ids grow from coordinator to
    coordinator without any clock.
    """

    def __init__(self, first_lease: int, params: SafetyParams | None = None) -> None:
        self.params = params if params is not None else SafetyParams()
        self._next_lease = max(1, int(first_lease) + 1)
        self.mission = ""
        self.lease = 0  # the live lease, 0 none
        self.last_lease = 0
        self._seq = 0
        self._next_beat = -math.inf
        self._end_left = 0
        self._end_mission = ""
        self._end_lease = 0
        self._end_seq = 0
        self.stop: StopRecord | None = None
        self._stop_at = -math.inf
        self.finished = False
        self._status_at = -math.inf
        self._release_left = 0
        self.epochs: tuple[tuple[str, bytes], ...] = ()
        self._end_epochs: tuple[tuple[str, bytes], ...] = ()

    def start(
        self,
        mission: str,
        now: float,
        above: int = 0,
        epochs: Iterable[tuple[str, bytes]] = (),
    ) -> tuple[int, Beat]:
        """A mission starts: its new lease id (above ``above``, the highest lease its members
        have seen, and every earlier one here) and the first heartbeat (send it at once, before
        the mission's first reference or tick ack), naming the members' incarnations
        ``epochs``. Clears the fleet's stop."""
        lease = max(self._next_lease, int(above) + 1)
        self._next_lease = lease + 1
        self.epochs = tuple(epochs)
        self.mission, self.lease, self.last_lease = mission, lease, lease
        self._seq = 0
        self._end_left = 0
        self._release_left = self.params.end_beats - 1  # the caller sends the first at once
        self.stop = None
        self.finished = False
        return lease, self._beat(now)

    def finish(self, now: float) -> None:
        """The mission finished: heartbeats stop after ``end_beats`` that end the lease; its
        status is re-published every ``status_repeat`` s from now until the next start."""
        if self.lease:
            self._end_mission, self._end_lease = self.mission, self.lease
            self._end_seq = self._seq
            self._end_epochs = self.epochs
            self._end_left = self.params.end_beats
        self.mission, self.lease = "", 0
        self._release_left = 0
        self.finished = True
        self._status_at = now

    def engage(self, source: str, reason: str, now: float) -> None:
        """The fleet is stopped (the mission failed, or someone else's e-stop): re-asserted from
        now until the next mission starts, about the live lease (or the last one)."""
        if self.stop is None:
            self.stop = StopRecord(source, reason, self.lease or self.last_lease, now)
            self._stop_at = -math.inf

    def _beat(self, now: float) -> Beat:
        beat = Beat(self.mission, self.lease, self._seq, True, self.epochs)
        self._seq += 1
        self._schedule(now)
        return beat

    def _schedule(self, now: float) -> None:
        # on a fixed grid (a late poll does not push every later beat back), restarted after a
        # stall rather than sending the missed beats in a burst
        nxt = self._next_beat + self.params.heartbeat_period
        self._next_beat = nxt if nxt > now else now + self.params.heartbeat_period

    def due(self, now: float) -> list[Due]:
        """Everything to publish at ``now`` (call every few ms; a late call sends one of each)."""
        out: list[Due] = []
        p = self.params
        if self.lease and now >= self._next_beat:
            out.append(Due("beat", self._beat(now)))
            if self._release_left:
                self._release_left -= 1
                out.append(Due("release", lease=self.lease))
        elif self._end_left and now >= self._next_beat:
            self._end_left -= 1
            end = Beat(self._end_mission, self._end_lease, self._end_seq, False, self._end_epochs)
            out.append(Due("beat", end))
            self._end_seq += 1
            self._schedule(now)
        if self.stop is not None and now - self._stop_at >= p.estop_repeat:
            self._stop_at = now
            out.append(Due("estop", reason=self.stop.reason, lease=self.stop.lease))
        if self.finished and now - self._status_at >= p.status_repeat:
            self._status_at = now
            out.append(Due("status"))
        return out


@dataclass(frozen=True)
class Loss:
    """A member the monitor lost: by its liveliness token ("token") or silence ("silent",
    ``silent_s`` since it was last heard)."""

    member: str
    kind: LossKind
    silent_s: float = 0.0

    def describe(self) -> str:
        if self.kind == "token":
            return f"{self.member} liveliness token disappeared"
        return f"{self.member} silent for {self.silent_s:.2f} s (hung, starved or cut off)"


class MemberMonitor:
    """The coordinator's view of the fleet's declared ``members`` ("car/0", "driver/1", ...).

    ``heard`` records a member's heartbeat (a car's status, an adapter's state, a real-time
    clock tick); ``token`` its liveliness. While a mission runs, :meth:`watch` names the members
    that must stay alive: one whose token goes away, or (among those judged by heartbeat) one
    silent for more than ``lost_after`` s, is lost. Anything about a name that is not a declared
    member is refused (False: the caller counts it as a stranger).
    """

    def __init__(self, members: Iterable[str], params: SafetyParams | None = None) -> None:
        self.params = params if params is not None else SafetyParams()
        self.members: set[str] = set(members)
        self._heard: dict[str, float] = {}
        self._tokens: set[str] = set()
        self._gone: list[str] = []  # watched members whose token went away, not yet reported
        self._watched: dict[str, float] = {}  # member -> when watching it began
        self._by_heartbeat: set[str] = set()
        self._hb_members: set[str] = set()
        self.watched_count = 0
        self._lost_after = self.params.lost_after
        self.longest_silence: dict[str, float] = {}  # per member judged by heartbeat, this watch
        self._stall = _StallGuard(self.params.stall_threshold, self.params.stall_grace)

    def heard(self, member: str, now: float) -> bool:
        if member not in self.members:
            return False
        last = self._heard.get(member, -math.inf)
        if member in self._by_heartbeat:
            since = max(last, self._watched[member])
            self.longest_silence[member] = max(self.longest_silence.get(member, 0.0), now - since)
        self._heard[member] = max(last, now)
        return True

    def token(self, member: str, alive: bool, now: float) -> bool:
        if member not in self.members:
            return False
        if alive:
            self._tokens.add(member)
        else:
            self._tokens.discard(member)
            if member in self._watched and member not in self._gone:
                self._gone.append(member)
        return True

    def alive_tokens(self) -> set[str]:
        return set(self._tokens)

    def silent_for(self, member: str, now: float) -> float:
        """Seconds since ``member`` was last heard (inf: never)."""
        return now - self._heard.get(member, -math.inf)

    def missing(
        self, required: Iterable[str], now: float, heartbeats: Iterable[str] = ()
    ) -> list[str]:
        """Of ``required``, those without a token, and of ``heartbeats`` those not heard within
        ``lost_after`` s: a mission is refused while any is missing. Sorted."""
        out = {m for m in required if m not in self._tokens}
        out |= {m for m in heartbeats if self.silent_for(m, now) > self.params.lost_after}
        return sorted(out)

    def refusal(self, required: Iterable[str], now: float, heartbeats: Iterable[str] = ()) -> str:
        """Why a mission cannot start at ``now`` for :meth:`missing` members ("" when it can):
        the services without a token, then those with one but silent for ``lost_after`` s."""
        missing = self.missing(required, now, heartbeats)
        gone = [m for m in missing if m not in self._tokens]
        silent = [m for m in missing if m in self._tokens]
        parts = []
        if gone:
            parts.append(f"missing services: {', '.join(gone)}")
        if silent:
            parts.append(
                f"no heartbeat within {self.params.lost_after} s from: {', '.join(silent)}"
            )
        return "; ".join(parts)

    def watch(
        self,
        required: Iterable[str],
        heartbeats: Iterable[str],
        now: float,
        lost_after: float | None = None,
    ) -> None:
        """Start judging ``required`` by their tokens and, those also in ``heartbeats``, by
        silence (from ``now`` at the earliest) longer than ``lost_after`` (default the params').
        Replaces any earlier watch."""
        self._lost_after = self.params.lost_after if lost_after is None else lost_after
        self._watched = {m: now for m in required}
        self._by_heartbeat = set(heartbeats) & set(self._watched)
        self._hb_members = set(self._by_heartbeat)
        self.longest_silence = {}
        self.watched_count = len(self._watched)
        self._gone = [m for m in self._watched if m not in self._tokens]

    def unwatch(self) -> None:
        self._watched = {}
        self._by_heartbeat = set()
        self._hb_members = set()
        self._gone = []
        self.watched_count = 0

    @property
    def watching(self) -> bool:
        return self.watched_count > 0

    def check(self, now: float) -> list[Loss]:
        """Watched members lost since the last check. Each is reported once and no longer
        watched (the caller fails the mission on the first report)."""
        judge = self._stall.may_judge(now)
        losses = [Loss(m, "token") for m in self._gone]
        self._gone = []
        if judge:
            for m in sorted(self._by_heartbeat):
                silent = now - max(self._heard.get(m, -math.inf), self._watched[m])
                if silent > self._lost_after:
                    losses.append(Loss(m, "silent", silent))
        for loss in losses:
            self._by_heartbeat.discard(loss.member)
            self._watched.pop(loss.member, None)
        return losses

    def reason(self, losses: list[Loss], now: float) -> str:
        """The mission's failure reason for ``losses`` (one :meth:`check`'s).

        "link_lost: ..." when the members went at once, so that the router restarted or the
        network split: every watched token went (``losses`` and the tokens already gone), or
        every member judged by heartbeat (at least two) is lost or already missing beats (two
        member periods). Otherwise "<first member>_lost: ..." (e.g. "car_1_lost: car/1 silent
        for 0.27 s ...").
        """
        if not losses:
            return ""
        text = "; ".join(loss.describe() for loss in losses)
        lost = {loss.member for loss in losses}
        no_token = {m for m in self._watched if m not in self._tokens}
        tokens_gone = {loss.member for loss in losses if loss.kind == "token"} | no_token
        quiet = {
            m
            for m in self._hb_members
            if m in lost or self.silent_for(m, now) > 2 * self.params.member_period
        }
        if (self.watched_count > 1 and len(tokens_gone) >= self.watched_count) or (
            len(self._hb_members) > 1 and len(quiet) >= len(self._hb_members)
        ):
            return f"link_lost: every member went at once (router restart or partition?): {text}"
        return f"{losses[0].member.replace('/', '_')}_lost: {text}"


class LapseNotice:
    """When a receiver tells the fleet (with an e-stop about the lease) that its lease lapsed:
    at once, then again every ``estop_repeat`` s while that lease's heartbeats still arrive (a
    partition healed: the coordinator, still running the mission, must hear of it)."""

    def __init__(self, params: SafetyParams | None = None) -> None:
        self.params = params if params is not None else SafetyParams()
        self._lapse: Lapse | None = None
        self._sent = -math.inf

    def lapsed(self, lapse: Lapse, now: float) -> Lapse:
        self._lapse, self._sent = lapse, now
        return lapse

    def stale_heartbeat(self, lease: int, now: float) -> Lapse | None:
        """The lapse to report again for a heartbeat of ``lease`` found stale, if due."""
        lapse = self._lapse
        if lapse is None or lapse.lease != lease or now - self._sent < self.params.estop_repeat:
            return None
        self._sent = now
        return lapse


class StopReport:
    """How a stop went, for the log: from the moment commands went to zero (``stopped``) until
    every car was at rest (all speeds under ``at_rest`` m/s), the seconds it took and the largest
    distance (m) a car drove meanwhile (rear-axle path length). Feed it every step."""

    def __init__(self, at_rest: float = 0.02) -> None:
        self.at_rest = at_rest
        self._since: float | None = None
        self._last: list[tuple[float, float]] = []
        self._driven: list[float] = []

    def stopped(self, now: float, positions: Sequence[tuple[float, float]]) -> None:
        """Commands went to zero at ``now`` with the cars at ``positions`` (m, m)."""
        if self._since is None:
            self._since = now
            self._last = [(float(x), float(y)) for x, y in positions]
            self._driven = [0.0] * len(self._last)

    def step(
        self, now: float, positions: Sequence[tuple[float, float]], speeds: Sequence[float]
    ) -> tuple[float, float] | None:
        """(seconds to rest, metres driven) once every car is at rest, else None."""
        if self._since is None:
            return None
        for i, (x, y) in enumerate(positions):
            px, py = self._last[i]
            self._driven[i] += math.hypot(float(x) - px, float(y) - py)
            self._last[i] = (float(x), float(y))
        if any(abs(float(v)) >= self.at_rest for v in speeds):
            return None
        report = (now - self._since, max(self._driven, default=0.0))
        self._since = None
        return report
