"""The logic of the onboard adapter between the fleet and one real MuSHR car (no ROS, no zenoh).

:class:`OnboardDriver` sits between the car's fleet command (``CarCommand``, from ``carpush car``)
and the car's command mux. Every ``1 / OnboardParams.output_rate`` s the adapter asks it for the
drive command to publish (:meth:`OnboardDriver.output`):

- the last accepted fleet command, clamped to the :class:`~carpush_common.config.CarModel` limits
  as the car's drive runs it (:func:`carpush_common.kinematics.clamp_command`, the one actuation
  model the simulator and the MPPI use too: speed and steering limits, and a nonzero |speed|
  below ``min_speed`` raised to it like the current VESC driver);
- zero speed (steering held) once that command is older than ``command_timeout``
  (``kinematics.STALE_COMMAND_TIMEOUT``, 0.2 s, like the mux), or before any command arrived;
- zero speed (steering held) without a live mission lease: the coordinator's heartbeat
  (:meth:`~OnboardDriver.heartbeat`) at most ``SafetyParams.lease_timeout`` (0.2 s) old. A lease
  that lapsed (or whose coordinator's liveliness token went away) is over for good: nothing
  resumes until a new mission's lease, and a command from before that lease is never driven
  (docs/safety.md);
- zeros, flagged for the mux's *safety* input, from an emergency stop until the coordinator's
  release for a new mission (:meth:`~OnboardDriver.release_estop`) or a restart; a command from
  before the release is never driven again.

It also turns the car's measured pose into the fleet's :class:`~carpush_common.fleet.messages.CarState`.
The MuSHR pose topics (particle filter, motion capture) give ``base_link``; the fleet's car pose is
the rear-axle middle, ``rear_axle_offset`` (-0.158 m) along the heading from it. Non-finite or
out-of-range inputs (commands, poses, speeds) are rejected and counted, never driven.

:class:`ObjectTracker` does the same for the pushed object's pose from motion capture
(``ObjectState``, twist from successive poses).

Times ``now`` are ``time.monotonic()`` seconds supplied by the caller, so the logic is testable
without waiting. Thread-safe: the adapter calls it from transport, ROS and timer threads.
Python 3.8 compatible (the adapter runs on the car's ROS 1 Noetic Python).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, get_args

from carpush_common.config import CarModel
from carpush_common.errors import DecodeError, ScenarioError
from carpush_common.fleet import messages as msg
from carpush_common.fleet.safety import DriveGate, HeartbeatVerdict, Lapse, SafetyParams
from carpush_common.kinematics import STALE_COMMAND_TIMEOUT
from carpush_common.kinematics import clamp_command as clamp_command  # the adapter's, re-exported
from carpush_common.params import ParamSet, param
from carpush_common.se2 import Pose, twist_between, wrap_angle


@dataclass(frozen=True)
class OnboardParams(ParamSet):
    """Parameters of the onboard adapter between the fleet and one real MuSHR car
    (``carpush_common.onboard.driver``, ``carpush mushr``).

    ``command_timeout``: s after which the last fleet command is stale and the car gets zero speed
    (0.2 s, like the MuSHR command mux's input timeout). ``output_rate``: Hz at which drive
    commands go to the car; at least 20 (the mux drops an input it has not heard from for 0.2 s,
    so 10 Hz is its floor). ``rear_axle_offset``: m along the heading from the pose topic's frame
    (MuSHR ``base_link``) to the rear-axle middle the fleet uses (-0.158 on racecar-uw-nano).
    ``pose_timeout``: s after which the last pose is stale: the car is held at zero speed (its
    motion capture paused or froze while car and adapter stay alive). Its state still goes to the
    fleet, stamped with the pose's age (``CarState.pose_t``), so that the fleet holds for a stale
    pose (``carpush_common.fleet.pose_watch``) rather than taking the adapter for lost.
    """

    command_timeout: float = param(STALE_COMMAND_TIMEOUT, ge=0.01, le=5.0)
    output_rate: float = param(50.0, ge=20.0, le=1000.0)
    rear_axle_offset: float = param(-0.158, ge=-1.0, le=1.0)
    pose_timeout: float = param(0.25, ge=0.01, le=60.0)


DriveReason = Literal["command", "idle", "stale", "pose_stale", "no_mission", "estop"]
DRIVE_REASONS: tuple[DriveReason, ...] = get_args(DriveReason)


@dataclass(frozen=True)
class DriveOutput:
    """One drive command for the car. ``speed`` m/s (rear axle, signed), ``steer`` rad (positive
    turns left). ``reason``: "command" (a fresh fleet command), "idle" (none received yet, or none
    since a release or the lease started), "stale" (older than the timeout), "pose_stale" (the
    car's last pose is older than ``pose_timeout``: it drives blind), "no_mission" (no
    live mission lease) or "estop" (latched emergency stop).
    ``safety``: publish it on the mux's safety input (outranks teleop and navigation)."""

    speed: float
    steer: float
    reason: DriveReason

    @property
    def safety(self) -> bool:
        return self.reason == "estop"


@dataclass(frozen=True)
class OnboardCounters:
    """What the driver has seen since it was made (counts)."""

    commands: int = 0  # accepted fleet commands
    rejected_commands: int = 0  # non-finite fleet commands
    poses: int = 0  # accepted pose measurements
    rejected_poses: int = 0  # non-finite, out-of-range or degenerate poses
    rejected_speeds: int = 0  # non-finite speed measurements
    outputs: int = 0  # drive commands handed out
    stale_outputs: int = 0  # ... of which zero speed because the command was stale
    pose_stale_outputs: int = 0  # ... of which zero speed because the car's pose was stale
    no_mission_outputs: int = 0  # ... of which zero speed for want of a live mission lease
    estop_outputs: int = 0  # ... of which zeros because of the emergency stop
    estops: int = 0  # emergency stops engaged
    lapses: int = 0  # mission leases that lapsed here
    stale_stops: int = 0  # e-stops and releases about a lease already over here (ignored)


def yaw_of_quaternion(qx: float, qy: float, qz: float, qw: float) -> float:
    """Heading (rad, about world z, in [-pi, pi)) of a unit quaternion ``(x, y, z, w)``
    (ROS order). The quaternion is normalised first; raises DecodeError when it is non-finite or
    has (near) zero norm."""
    q = (qx, qy, qz, qw)
    if not all(math.isfinite(v) for v in q):
        raise DecodeError(f"orientation {q} is not finite")
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if n < 1e-6:
        raise DecodeError(f"orientation {q} has zero norm")
    qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
    return wrap_angle(math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)))


def planar_pose(
    position: Sequence[float], orientation: Sequence[float], offset: float = 0.0
) -> Pose:
    """World pose ``(x, y, theta)`` (m, m, rad) of the point ``offset`` m along the heading from
    a 3-D pose given as ``position (x, y, z)`` and ``orientation (x, y, z, w)`` (a ROS
    ``geometry_msgs/Pose``); z is ignored. Raises DecodeError for non-finite values, a zero
    quaternion or |x|, |y| beyond the fleet's coordinate bound."""
    if len(position) != 3 or len(orientation) != 4:
        raise DecodeError("a pose needs a position (x, y, z) and an orientation (x, y, z, w)")
    x, y = float(position[0]), float(position[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise DecodeError(f"position ({x}, {y}) is not finite")
    th = yaw_of_quaternion(*(float(v) for v in orientation))
    x, y = x + offset * math.cos(th), y + offset * math.sin(th)
    if not (abs(x) <= msg.MAX_COORD and abs(y) <= msg.MAX_COORD):
        raise DecodeError(f"position ({x:.1f}, {y:.1f}) beyond +/-{msg.MAX_COORD} m")
    return (x, y, th)


class OnboardDriver:
    """Watchdog, mission lease, emergency-stop latch, limits and state conversion for one car (see
    the module docstring). ``car``: the car's limits; ``params``: timeouts, rate and the rear-axle
    offset; ``safety``: the lease's periods."""

    def __init__(
        self,
        car: CarModel,
        params: OnboardParams | None = None,
        safety: SafetyParams | None = None,
    ) -> None:
        self.car = car
        self.params = params if params is not None else OnboardParams()
        self._lock = threading.Lock()
        self._cmd: tuple[float, float] | None = None  # clamped (speed, steer)
        self._cmd_at = -math.inf
        self._gate = DriveGate(safety)
        self._lapses: list[Lapse] = []  # lapses not yet taken by the adapter (to tell the fleet)
        self._steer = 0.0  # last steering handed out (rad): the servo's set-point
        self._speed_out = 0.0
        self._pose: Pose | None = None
        self._pose_at = -math.inf
        self._speed: float | None = None
        self._speed_at = -math.inf
        self._c = {name: 0 for name in OnboardCounters.__dataclass_fields__}

    @property
    def period(self) -> float:
        """Seconds between two drive outputs (1 / output_rate)."""
        return 1.0 / self.params.output_rate

    @property
    def counters(self) -> OnboardCounters:
        with self._lock:
            return OnboardCounters(**self._c)

    @property
    def estopped(self) -> bool:
        with self._lock:
            return self._gate.stop is not None

    @property
    def estop_reason(self) -> str:
        with self._lock:
            stop = self._gate.stop
            return stop.reason if stop is not None else ""

    @property
    def mission(self) -> str:
        """The mission whose lease is live here ("" none)."""
        with self._lock:
            return self._gate.lease.mission

    # inputs

    def command(self, speed: float, steer: float, now: float) -> bool:
        """A fleet command (m/s, rad) received at ``now``; False (and counted) if not finite."""
        if not (math.isfinite(speed) and math.isfinite(steer)):
            with self._lock:
                self._c["rejected_commands"] += 1
            return False
        clamped = clamp_command(speed, steer, self.car)
        with self._lock:
            self._cmd = clamped
            self._cmd_at = now
            self._c["commands"] += 1
        return True

    def engage_estop(self, reason: str = "", lease: int = 0, now: float = 0.0) -> bool:
        """Latch the emergency stop: zeros on the safety input until :meth:`release_estop`.
        ``lease``: the lease it is about (0: the whole fleet); False (ignored, counted) when
        that lease is already over here."""
        with self._lock:
            verdict = self._gate.engage("fleet", reason, lease, now)
            if verdict == "stale":
                self._c["stale_stops"] += 1
                return False
            if verdict == "engaged":
                self._c["estops"] += 1
            self._cmd = None
            return True

    def bind(self, role: str, epoch: bytes | None) -> None:
        """Take only heartbeats and releases naming this incarnation (``DriveGate.bind``)."""
        with self._lock:
            self._gate.bind(role, epoch)

    @property
    def lease_floor(self) -> int:
        """The highest mission lease seen here (reported in the car's state)."""
        with self._lock:
            return self._gate.lease.highest

    def release_estop(
        self, lease: int, now: float = 0.0, epochs: Sequence[tuple[str, bytes]] | None = None
    ) -> bool:
        """The coordinator's release for the new lease ``lease`` naming the incarnations
        ``epochs``; the car stays at zero until a command newer than the release (and a live
        lease). False (counted) when stale or foreign."""
        with self._lock:
            if not self._gate.release(lease, now, epochs):
                self._c["stale_stops"] += 1
                return False
            self._cmd = None
            return True

    def heartbeat(
        self,
        mission: str,
        lease: int,
        live: bool,
        now: float,
        epochs: Sequence[tuple[str, bytes]] | None = None,
    ) -> HeartbeatVerdict:
        """The coordinator's mission heartbeat received at ``now``: "started", "renewed",
        "ended", "stale" (a lease already over here; the adapter re-asserts its lapse) or
        "foreign" (naming another incarnation of this adapter: ignored)."""
        with self._lock:
            verdict = self._gate.heartbeat(mission, lease, live, now, epochs)
            if verdict in ("started", "ended"):
                self._cmd = None  # a command from before the lease is never driven
            return verdict

    def coordinator_lost(self, now: float) -> None:
        """The coordinator's liveliness token went away: the lease lapses at once and the
        emergency stop latches (zeros on the safety input until a new mission's release)."""
        with self._lock:
            was = self._gate.stop is not None
            lapse = self._gate.coordinator_lost("coordinator lost", now)
            if not was:
                self._c["estops"] += 1
            if lapse is not None:
                self._c["lapses"] += 1
                self._lapses.append(lapse)
            self._cmd = None

    def take_lapses(self) -> list[Lapse]:
        """Leases that lapsed since the last call (the adapter tells the fleet about each)."""
        with self._lock:
            out, self._lapses = self._lapses, []
            return out

    def pose(self, position: Sequence[float], orientation: Sequence[float], now: float) -> bool:
        """A ``base_link`` pose measurement (ROS Pose fields) at ``now``; False if rejected."""
        try:
            p = planar_pose(position, orientation, self.params.rear_axle_offset)
        except DecodeError:
            with self._lock:
                self._c["rejected_poses"] += 1
            return False
        with self._lock:
            self._pose = p
            self._pose_at = now
            self._c["poses"] += 1
        return True

    def measured_speed(self, speed: float, now: float) -> bool:
        """A measured forward speed (m/s, e.g. the VESC odometry) at ``now``; False if rejected."""
        if not math.isfinite(speed) or abs(speed) > msg.MAX_SPEED:
            with self._lock:
                self._c["rejected_speeds"] += 1
            return False
        with self._lock:
            self._speed = speed
            self._speed_at = now
        return True

    # outputs

    def output(self, now: float) -> DriveOutput:
        """The drive command to publish at ``now`` (call every :attr:`period` s). It also checks
        the mission lease: a lapse found here is kept for :meth:`take_lapses`."""
        with self._lock:
            self._c["outputs"] += 1
            lapse = self._gate.check(now)
            if lapse is not None:
                self._c["lapses"] += 1
                self._lapses.append(lapse)
                self._cmd = None
            if self._gate.stop is not None:
                self._c["estop_outputs"] += 1
                out = DriveOutput(0.0, 0.0, "estop")
            elif not self._gate.lease.live:
                self._c["no_mission_outputs"] += 1
                out = DriveOutput(0.0, self._steer, "no_mission")
            elif self._cmd is None:
                out = DriveOutput(0.0, self._steer, "idle")
            elif now - self._cmd_at > self.params.command_timeout:
                self._c["stale_outputs"] += 1
                out = DriveOutput(0.0, self._steer, "stale")
            elif self._pose is not None and now - self._pose_at > self.params.pose_timeout:
                self._c["pose_stale_outputs"] += 1
                out = DriveOutput(0.0, self._steer, "pose_stale")
            else:
                out = DriveOutput(self._cmd[0], self._cmd[1], "command")
            self._steer = out.steer
            self._speed_out = out.speed
            return out

    def measured(self, now: float) -> tuple[tuple[float, float], float] | None:
        """The car's last measured position (m, m, rear axle) and speed (m/s, measured, else
        the speed last handed out), None without a pose younger than ``pose_timeout``."""
        with self._lock:
            if self._pose is None or now - self._pose_at > self.params.pose_timeout:
                return None
            fresh = self._speed is not None and now - self._speed_at <= self.params.pose_timeout
            speed = self._speed if fresh and self._speed is not None else self._speed_out
            return (self._pose[0], self._pose[1]), speed

    def state(self, car: int, tick: int, t: float, now: float) -> msg.CarState | None:
        """The car's state for the fleet at clock ``tick`` / time ``t`` (s), None before its
        first pose. ``pose_t``: ``t`` less the pose's age (a stale pose keeps its stamp: the
        fleet judges it). ``speed``: the measured speed if one is younger than
        ``pose_timeout``, else the speed last handed out (the VESC tracks it closely);
        ``steer``: the steering last handed out (there is no steering sensor)."""
        with self._lock:
            if self._pose is None:
                return None
            fresh = self._speed is not None and now - self._speed_at <= self.params.pose_timeout
            speed = self._speed if fresh and self._speed is not None else self._speed_out
            return msg.CarState(
                car=car,
                tick=tick,
                t=t,
                pose=self._pose,
                speed=speed,
                steer=min(max(self._steer, -msg.MAX_STEER), msg.MAX_STEER),
                pose_t=max(0.0, t - max(0.0, now - self._pose_at)),
                lease_floor=self._gate.lease.highest,
            )


class ObjectTracker:
    """The pushed object's state from motion-capture poses of its centre.

    ``offset``: m along the object's heading from the tracked frame to its centre (0 when the
    marker set's origin is the centre). ``pose_timeout``: s after which the last pose is too old.
    ``twist_window``: s of pose history the body twist is taken over (finite difference); a
    pose after a gap longer than ``pose_timeout`` starts the history afresh (zero twist).
    """

    def __init__(
        self, offset: float = 0.0, pose_timeout: float = 0.5, twist_window: float = 0.1
    ) -> None:
        if not (math.isfinite(pose_timeout) and pose_timeout > 0.0):
            raise ScenarioError("pose_timeout", f"must be > 0 s, got {pose_timeout}")
        if not (math.isfinite(twist_window) and twist_window > 0.0):
            raise ScenarioError("twist_window", f"must be > 0 s, got {twist_window}")
        if not math.isfinite(offset):
            raise ScenarioError("offset", f"must be a finite distance (m), got {offset}")
        self.offset = offset
        self.pose_timeout = pose_timeout
        self.twist_window = twist_window
        self._lock = threading.Lock()
        self._history: list[tuple[float, Pose]] = []
        self.rejected = 0

    def pose(self, position: Sequence[float], orientation: Sequence[float], now: float) -> bool:
        """A pose measurement at ``now`` (monotonic s); False (and counted) if rejected."""
        try:
            p = planar_pose(position, orientation, self.offset)
        except DecodeError:
            with self._lock:
                self.rejected += 1
            return False
        with self._lock:
            if self._history and now - self._history[-1][0] > self.pose_timeout:
                self._history.clear()
            self._history.append((now, p))
            while len(self._history) > 2 and now - self._history[1][0] >= self.twist_window:
                self._history.pop(0)
        return True

    def state(self, tick: int, t: float, now: float) -> msg.ObjectState | None:
        """The object's state at clock ``tick`` / time ``t``, None before its first pose. A pose
        older than ``pose_timeout`` is still reported, with its stamp ``pose_t`` (``t`` less its
        age) and zero twist: the fleet judges its age (``carpush_common.fleet.pose_watch``)."""
        with self._lock:
            if not self._history:
                return None
            t1, p1 = self._history[-1]
            t0, p0 = self._history[0]
        age = max(0.0, now - t1)
        fresh = age <= self.pose_timeout and t1 - t0 > 1e-4
        twist = twist_between(p0, p1, t1 - t0) if fresh else (0.0, 0.0, 0.0)
        bounded = tuple(min(max(v, -100.0), 100.0) for v in twist)
        return msg.ObjectState(
            tick=tick,
            t=t,
            pose=p1,
            twist=(bounded[0], bounded[1], bounded[2]),
            pose_t=max(0.0, t - age),
        )
