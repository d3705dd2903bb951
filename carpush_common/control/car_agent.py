"""One car controller's policy as a pure object: which reference it tracks, when it holds, when
it stops. ``services/car_service.py`` is its zenoh shell; times ``now`` are ``time.monotonic()``
seconds, ``t`` simulation time, both given by the caller.

The car drives only while it holds the live mission's lease and its e-stop latch is released
(:class:`carpush_common.fleet.safety.DriveGate`). References belong to one mission: a reference of any
mission but the live one is refused, and the lease's end or lapse drops every reference
(:class:`ReferenceStore`, bounded). Its states (``messages.CAR_STATES``):

- ``stopped``: the e-stop is latched, or the last lease lapsed (until a new mission's lease);
- ``idle``: no live mission, or no reference of it to track yet;
- ``holding``: before its reference starts or after it ended (plus ``hold_after``), or while a
  pose it drives by is stale (``carpush_common.fleet.pose_watch``): zero speed. After a stale hold of
  more than ``PoseWatchParams.resume_hold`` s it drives again only on a newer reference (the
  coordinator re-sends it shifted by the hold: the old one ran on in time meanwhile);
- ``tracking``: the MPPI controller's command.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol, get_args

import numpy as np

from carpush_common.control.drive_adapt import DriveAdapter
from carpush_common.control.reference import TimedReference
from carpush_common.errors import ControlError
from carpush_common.fleet.messages import CarStateName, SegmentReference
from carpush_common.fleet.pose_watch import PoseWatchParams
from carpush_common.fleet.safety import (
    DriveGate,
    EngageVerdict,
    HeartbeatVerdict,
    Lapse,
    SafetyParams,
)
from carpush_common.mission.references import sample_reference

StoreVerdict = Literal["stored", "not_live", "too_old", "known"]
STORE_VERDICTS: tuple[StoreVerdict, ...] = get_args(StoreVerdict)


class ReferenceStore:
    """The references of one mission by ``ref_id``: at most ``capacity``, the highest ids (a
    sender whose ids go down cannot grow it). Memory: ``capacity`` times the largest payload
    (``messages.MAX_PAYLOAD_BYTES``)."""

    def __init__(self, capacity: int = 16) -> None:
        if capacity < 1:
            raise ControlError(f"a reference store holds at least one reference, got {capacity}")
        self.capacity = capacity
        self.mission = ""
        self._refs: dict[int, SegmentReference] = {}
        self.refused = 0

    def add(self, ref: SegmentReference, live_mission: str) -> StoreVerdict:
        """Keep ``ref`` if it belongs to ``live_mission``: one of :data:`STORE_VERDICTS`."""
        if not live_mission or ref.mission != live_mission:
            self.refused += 1
            return "not_live"
        if ref.mission != self.mission:
            self._refs.clear()
            self.mission = ref.mission
        if ref.ref_id in self._refs:
            self._refs[ref.ref_id] = ref
            return "known"
        if len(self._refs) >= self.capacity:
            lowest = min(self._refs)
            if ref.ref_id < lowest:
                self.refused += 1
                return "too_old"
            del self._refs[lowest]
        self._refs[ref.ref_id] = ref
        return "stored"

    def get(self, ref_id: int, mission: str) -> SegmentReference | None:
        return self._refs.get(ref_id) if mission == self.mission else None

    def latest(self) -> SegmentReference | None:
        """The reference with the highest id (the newest of the mission)."""
        return self._refs[max(self._refs)] if self._refs else None

    def clear(self) -> None:
        self._refs.clear()
        self.mission = ""

    def __len__(self) -> int:
        return len(self._refs)


class Controller(Protocol):
    """What the agent needs of a controller (``carpush_common.control.CarController``)."""

    def set_reference(
        self,
        reference: TimedReference,
        formation: Mapping[int, Sequence[float]] | None = None,
        noise_scale: float = 1.0,
    ) -> None: ...

    def command(
        self,
        state: Sequence[float],
        t: float,
        other_car_poses: Mapping[int, Sequence[float]] | None = None,
    ) -> tuple[float, float]: ...


@dataclass(frozen=True)
class CarDecision:
    """The command for one tick: ``speed`` m/s, ``steer`` rad, the car's ``state`` (one of
    ``messages.CAR_STATES``), the reference tracked (``ref_id``, -1 none) and the distance
    ``tracking_error`` (m) from that reference's pose now."""

    speed: float
    steer: float
    state: CarStateName
    ref_id: int = -1
    tracking_error: float = 0.0


class CarAgent:
    """Car ``car_id``'s policy. ``make_controller(seed)`` builds a fresh controller (one per
    mission, seeded from the mission id and the car id); ``dt`` the controller's step (s);
    ``hold_after`` s of zero speed after a reference ends before the car reports holding.
    ``make_drive()``, when given, builds the car's learned drive for each mission
    (:class:`~carpush_common.control.drive_adapt.DriveAdapter`: its speed gain and steering offset
    estimated from the measured poses, and the start from rest); the controller then plans in
    the car's actual speed and steering."""

    def __init__(
        self,
        car_id: int,
        make_controller: Callable[[int], Controller],
        dt: float,
        hold_after: float,
        params: SafetyParams | None = None,
        capacity: int = 16,
        push_noise_scale: float = 1.0,
        pose_watch: PoseWatchParams | None = None,
        make_drive: Callable[[], DriveAdapter] | None = None,
    ) -> None:
        self.id = car_id
        self.pose_watch = pose_watch or PoseWatchParams()
        self.stale: tuple[str, ...] = ()  # the stale poses it holds for (() when none)
        self._stale_since: float | None = None
        self._wait_past = -1  # after a long stale hold: drive only on a reference above this
        self._make_drive = make_drive
        self.drive: DriveAdapter | None = None
        self.push_noise_scale = push_noise_scale  # the controller's sampling noise while pushing
        self._make = make_controller
        self.dt = dt
        self.hold_after = hold_after
        self.gate = DriveGate(params)
        self.refs = ReferenceStore(capacity)
        self.lapsed = False
        self._controller: Controller | None = None
        self._mission = ""
        self._active_ref = -1
        self._t_last = -math.inf
        self.state: CarStateName = "idle"

    # inputs ---------------------------------------------------------------------------------

    def heartbeat(
        self,
        mission: str,
        lease: int,
        live: bool,
        now: float,
        epochs: Sequence[tuple[str, bytes]] | None = None,
    ) -> HeartbeatVerdict:
        verdict = self.gate.heartbeat(mission, lease, live, now, epochs)
        if verdict == "started":
            self.lapsed = False
            self._wait_past, self._stale_since = -1, None  # reference ids start afresh
            if self.refs.mission != mission:
                self.refs.clear()
        elif verdict == "ended":
            self.refs.clear()
        return verdict

    def reference(self, ref: SegmentReference) -> StoreVerdict:
        if ref.car != self.id:
            raise ControlError(f"a reference for car {ref.car} given to car {self.id}")
        return self.refs.add(ref, self.gate.lease.mission)

    def engage(self, source: str, reason: str, lease: int, now: float) -> EngageVerdict:
        return self.gate.engage(source, reason, lease, now)

    def release(
        self, lease: int, now: float, epochs: Sequence[tuple[str, bytes]] | None = None
    ) -> bool:
        return self.gate.release(lease, now, epochs)

    def check(self, now: float) -> Lapse | None:
        """The lease's lapse, if it lapsed now: every reference is dropped, the car stops."""
        lapse = self.gate.check(now)
        if lapse is not None:
            self.lapsed = True
            self.refs.clear()
        if not self.gate.lease.live and len(self.refs):
            self.refs.clear()  # ended or passed by a release: no reference outlives its mission
        return lapse

    def fault(self) -> None:
        """The controller failed (ControlError): start afresh at the next tick."""
        self._mission = ""
        self._controller = None

    def has(self, mission: str, ref_id: int) -> bool:
        """Lockstep: is reference ``ref_id`` of ``mission`` here (or none is wanted)?"""
        return ref_id < 0 or self.refs.get(ref_id, mission) is not None

    # the tick -------------------------------------------------------------------------------

    def decide(
        self,
        pose: Sequence[float],
        speed: float,
        steer: float,
        t: float,
        others: Mapping[int, Sequence[float]],
        mission: str | None = None,
        ref_id: int | None = None,
        stale: Sequence[str] = (),
        measured: Sequence[float] | None = None,
    ) -> CarDecision:
        """The command at sim time ``t`` for this car's estimated ``pose`` (rear axle, m, m,
        rad), odometry ``speed`` (m/s) and ``steer`` (rad); ``others`` the other cars' poses by
        id; ``measured`` the pose as measured, unfiltered (the learned drive compares it with
        the odometry; default ``pose``).
        Lockstep names the ``mission`` and ``ref_id`` its tick acknowledgement gave (-1: hold
        still); real time (both None) tracks the live mission's newest reference. ``stale``:
        the poses it drives by that are stale (``pose_watch.stale_poses``): it holds."""
        if self.gate.stop is not None or self.lapsed:
            return self._say(CarDecision(0.0, 0.0, "stopped"))
        live = self.gate.lease.mission if self.gate.lease.live else ""
        if not live:
            return self._say(CarDecision(0.0, 0.0, "idle"))
        if mission is None:
            ref = self.refs.latest()
        elif mission != live or ref_id is None or ref_id < 0:
            ref = None
        else:
            ref = self.refs.get(ref_id, mission)
        if ref is None:
            return self._say(CarDecision(0.0, 0.0, "idle"))
        if self._stale_hold(tuple(stale), t, ref.ref_id):
            target, _ = sample_reference(ref.times, ref.poses, ref.speeds, t)
            error = float(np.hypot(target[0] - pose[0], target[1] - pose[1]))
            return self._say(CarDecision(0.0, 0.0, "holding", ref.ref_id, error))
        if ref.mission != self._mission or self._controller is None or t < self._t_last:
            seed = zlib.crc32(f"{ref.mission}/{self.id}".encode())
            self._controller = self._make(seed)
            self.drive = self._make_drive() if self._make_drive is not None else None
            self._mission = ref.mission
            self._active_ref = -1
        controller = self._controller
        if ref.ref_id != self._active_ref:
            times, poses, speeds, curv = ref.times, ref.poses, ref.speeds, ref.curvatures
            if len(times) == 1:
                times = np.array([times[0], times[0] + 1e-3])
                poses = np.repeat(poses, 2, axis=0)
                speeds = np.zeros(2)
                curv = np.zeros(2)
            controller.set_reference(
                TimedReference(times, poses, speeds, curv),
                ref.formation_offsets(),
                noise_scale=self.push_noise_scale if ref.phase == "push" else 1.0,
            )
            self._active_ref = ref.ref_id
        self._t_last = t
        drive = self.drive
        if drive is not None:
            drive.observe(t, pose if measured is None else measured, speed, steer)
        target, _ = sample_reference(ref.times, ref.poses, ref.speeds, t)
        error = float(np.hypot(target[0] - pose[0], target[1] - pose[1]))
        if t < ref.times[0] - self.dt or t > ref.times[-1] + self.hold_after:
            return self._say(CarDecision(0.0, 0.0, "holding", ref.ref_id, error))
        v_now, s_now = self.actual(speed, steer)
        x = (pose[0], pose[1], pose[2], v_now, s_now)
        v, s = (float(u) for u in controller.command(x, t, others))
        if drive is not None and math.isfinite(v) and math.isfinite(s):
            v, s = drive.command(v, s, speed, t)
        if not (math.isfinite(v) and math.isfinite(s)):
            # the sim would drop the command as malformed and wait out its timeout every tick
            raise ControlError(f"the controller returned a non-finite command ({v}, {s})")
        return self._say(CarDecision(v, s, "tracking", ref.ref_id, error))

    def _stale_hold(self, stale: tuple[str, ...], t: float, ref_id: int) -> bool:
        """Hold for stale poses (and, after a long hold, until a newer reference than
        ``ref_id``, the one it held on)?"""
        self.stale = stale
        if stale:
            if self._stale_since is None:
                self._stale_since = t
            if t - self._stale_since > self.pose_watch.resume_hold:
                self._wait_past = max(self._wait_past, ref_id)
            return True
        self._stale_since = None
        return ref_id <= self._wait_past

    def actual(self, speed: float, steer: float) -> tuple[float, float]:
        """The car's actual (speed m/s, steer rad) for its odometry's, through the learned drive
        (the odometry itself without one)."""
        return (speed, steer) if self.drive is None else self.drive.actual(speed, steer)

    def _say(self, d: CarDecision) -> CarDecision:
        self.state = d.state
        return d
