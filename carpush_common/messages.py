"""Every message the fleet exchanges, with its msgpack encoding and validating decoding.

One frozen dataclass per message. ``encode()`` gives the wire bytes: a msgpack map holding
``"v"`` (:data:`SCHEMA_VERSION`), ``"type"`` (the message's tag) and the fields. ``decode(data)``
is the inverse and checks everything a peer could get wrong: payload size, msgpack syntax, the
version and tag, unknown or missing fields, types, array shapes, finiteness and ranges. Any
failure raises :class:`~carpush_common.errors.DecodeError` whose message names the field.

Frames and units follow docs/architecture.md: SI units, world poses ``(x, y, theta)`` in m and rad,
a car's pose is its rear-axle middle, the object's pose is its centre. Times called ``t`` are
simulation time in seconds since the simulator's last reset (in real-time mode simulation time
advances with the wall clock); ``tick`` counts the simulator's control periods since that reset.

Large arrays (reference samples, planned paths) travel as raw little-endian float64 bytes with
their row count implied by the byte length, which keeps a 1000-sample reference at about 32 kB.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, ClassVar, Tuple, TypeVar

import msgpack

from carpush_common.errors import DecodeError

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    FloatArray = NDArray[np.float64]
else:

    class _Numpy:
        """numpy, imported at its first use. The messages the onboard adapter exchanges (commands,
        states, clock, e-stop) are scalar and decode on a car's ROS Python without numpy; only the
        array messages (references, plans, resets) need it."""

        def __getattr__(self, name: str) -> Any:
            import numpy

            return getattr(numpy, name)

    np = _Numpy()

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 1 << 20  # refuse anything bigger before parsing it
MAX_CARS = 64  # car ids are 0 .. MAX_CARS - 1
MAX_SAMPLES = 20_000  # rows in a reference or a planned path
MAX_TICK = 1 << 53  # ticks stay exact in float64 arithmetic
MAX_COORD = 1.0e4  # m, bound on |x| and |y| of any pose
MAX_ANGLE = 4.0 * math.pi  # rad, bound on |theta| (senders wrap, this only rejects garbage)
MAX_SPEED = 20.0  # m/s, physical bound on any speed; car limits are checked by the consumers
MAX_STEER = 1.6  # rad
MAX_TIME = 1.0e7  # s
MAX_TEXT = 512  # characters in a free-text field (reasons, sources)
_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")

Pose = Tuple[float, float, float]  # typing.Tuple: a runtime alias, Python 3.8 has no tuple[...]

CAR_STATES = ("idle", "tracking", "holding", "stopped")
PHASES = ("position", "push", "reposition", "hold")
MISSION_STATES = (
    "accepted",
    "planning",
    "positioning",
    "pushing",
    "repositioning",
    "done",
    "failed",
)
CLOCK_MODES = ("lockstep", "realtime")

M = TypeVar("M", bound="Message")


# --------------------------------------------------------------------------------------------
# field validation: each helper takes the message tag and field name for its error message


def _where(tag: str, name: str) -> str:
    return f"{tag}.{name}"


def _int(tag: str, name: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise DecodeError(f"{_where(tag, name)}: expected an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise DecodeError(f"{_where(tag, name)}: {v} outside [{lo}, {hi}]")
    return v


def _float(tag: str, name: str, v: Any, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DecodeError(f"{_where(tag, name)}: expected a number, got {type(v).__name__}")
    x = float(v)
    if not math.isfinite(x):
        raise DecodeError(f"{_where(tag, name)}: not finite ({x})")
    if not lo <= x <= hi:
        raise DecodeError(f"{_where(tag, name)}: {x} outside [{lo}, {hi}]")
    return x


def _bool(tag: str, name: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise DecodeError(f"{_where(tag, name)}: expected true or false, got {type(v).__name__}")
    return v


def _text(tag: str, name: str, v: Any, max_len: int = MAX_TEXT) -> str:
    if not isinstance(v, str):
        raise DecodeError(f"{_where(tag, name)}: expected a string, got {type(v).__name__}")
    if len(v) > max_len:
        raise DecodeError(f"{_where(tag, name)}: {len(v)} characters, at most {max_len} allowed")
    if not v.isprintable():
        raise DecodeError(f"{_where(tag, name)}: contains control characters")
    return v


def clean_text(text: str, max_len: int = MAX_TEXT) -> str:
    """``text`` made fit for a free-text field: control characters become spaces, cut to
    ``max_len`` characters (senders use this; decoders reject what does not fit)."""
    return "".join(c if c.isprintable() else " " for c in text)[:max_len]


def _ident(tag: str, name: str, v: Any) -> str:
    s = _text(tag, name, v, 64)
    if not _ID_RE.match(s):
        raise DecodeError(f"{_where(tag, name)}: {s!r} is not 1-64 of [A-Za-z0-9_.-]")
    return s


def _choice(tag: str, name: str, v: Any, allowed: Sequence[str]) -> str:
    s = _text(tag, name, v, 64)
    if s not in allowed:
        raise DecodeError(f"{_where(tag, name)}: {s!r} not one of {', '.join(allowed)}")
    return s


def _pose(tag: str, name: str, v: Any) -> Pose:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise DecodeError(f"{_where(tag, name)}: expected [x, y, theta]")
    return (
        _float(tag, f"{name}[0]", v[0], -MAX_COORD, MAX_COORD),
        _float(tag, f"{name}[1]", v[1], -MAX_COORD, MAX_COORD),
        _float(tag, f"{name}[2]", v[2], -MAX_ANGLE, MAX_ANGLE),
    )


def _vec(tag: str, name: str, v: Any, n: int, bound: float) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise DecodeError(f"{_where(tag, name)}: expected a list of {n} numbers")
    return tuple(_float(tag, f"{name}[{i}]", x, -bound, bound) for i, x in enumerate(v))


def _array(tag: str, name: str, v: Any, cols: int, max_rows: int = MAX_SAMPLES) -> FloatArray:
    """Raw float64 bytes -> (rows, cols) array (or (rows,) when cols == 1), all finite."""
    if not isinstance(v, bytes):
        raise DecodeError(f"{_where(tag, name)}: expected float64 bytes, got {type(v).__name__}")
    row = 8 * cols
    if len(v) % row:
        raise DecodeError(f"{_where(tag, name)}: {len(v)} bytes is not a whole number of rows")
    rows = len(v) // row
    if rows > max_rows:
        raise DecodeError(f"{_where(tag, name)}: {rows} rows, at most {max_rows} allowed")
    a = np.frombuffer(v, dtype="<f8").astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise DecodeError(f"{_where(tag, name)}: contains non-finite numbers")
    return a if cols == 1 else a.reshape(rows, cols)


def _pack_array(a: Any, cols: int) -> bytes:
    arr = np.ascontiguousarray(np.asarray(a, dtype="<f8"))
    if cols == 1:
        arr = arr.reshape(-1)
    elif arr.size == 0:
        arr = arr.reshape(0, cols)
    return arr.tobytes()


def _check_poses(tag: str, name: str, a: FloatArray) -> None:
    if a.size and (np.abs(a[:, :2]).max() > MAX_COORD or np.abs(a[:, 2]).max() > MAX_ANGLE):
        raise DecodeError(f"{_where(tag, name)}: pose outside the coordinate or angle bounds")


# --------------------------------------------------------------------------------------------
# the base class


class Message:
    """Base of every message: ``TAG`` names it on the wire; subclasses are frozen dataclasses."""

    TAG: ClassVar[str]

    def _to_wire(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}  # type: ignore[arg-type]

    @classmethod
    def _from_wire(cls: type[M], m: Mapping[str, Any]) -> M:
        raise NotImplementedError

    def encode(self) -> bytes:
        """The msgpack wire bytes of this message."""
        body = {"v": SCHEMA_VERSION, "type": self.TAG, **self._to_wire()}
        data: bytes = msgpack.packb(body, use_bin_type=True)
        if len(data) > MAX_PAYLOAD_BYTES:
            raise DecodeError(
                f"{self.TAG}: encoded size {len(data)} B exceeds the {MAX_PAYLOAD_BYTES} B cap"
            )
        return data

    @classmethod
    def decode(cls: type[M], data: bytes | bytearray | memoryview) -> M:
        """Parse and validate wire bytes of this message type; raises DecodeError."""
        m = _unpack(data)
        tag = m.get("type")
        if tag != cls.TAG:
            raise DecodeError(f"expected a {cls.TAG} message, got type {tag!r}")
        return cls._validated(m)

    @classmethod
    def _validated(cls: type[M], m: dict[str, Any]) -> M:
        names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        body = {k: v for k, v in m.items() if k not in ("v", "type")}
        unknown = sorted(set(body) - names)
        if unknown:
            raise DecodeError(f"{cls.TAG}: unknown field {unknown[0]!r}")
        missing = sorted(names - set(body))
        if missing:
            raise DecodeError(f"{cls.TAG}: missing field {missing[0]!r}")
        return cls._from_wire(body)


def _unpack(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"payload must be bytes, got {type(data).__name__}")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(data)} B exceeds the {MAX_PAYLOAD_BYTES} B cap")
    try:
        m = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True)
    except (
        ValueError,
        TypeError,
        msgpack.ExtraData,
        msgpack.FormatError,
        msgpack.StackError,
    ) as err:
        raise DecodeError(f"not valid msgpack: {type(err).__name__}: {err}") from None
    if not isinstance(m, dict):
        raise DecodeError(f"expected a msgpack map, got {type(m).__name__}")
    # msgpack also allows binary keys; a mix of the two would not even sort for the error message
    bad_key = next((k for k in m if not isinstance(k, str)), None)
    if bad_key is not None:
        raise DecodeError(f"field name {bad_key!r} is not a string")
    version = m.get("v")
    if version != SCHEMA_VERSION:
        raise DecodeError(f"schema version {version!r}, this build speaks {SCHEMA_VERSION}")
    return m


def decode_any(data: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any known message type (dispatch on its ``type`` tag)."""
    m = _unpack(data)
    tag = m.get("type")
    cls = MESSAGE_TYPES.get(tag) if isinstance(tag, str) else None
    if cls is None:
        raise DecodeError(f"unknown message type {tag!r}")
    return cls._validated(m)


# --------------------------------------------------------------------------------------------
# the messages


@dataclass(frozen=True)
class CarState(Message):
    """One car's measured state at a simulator tick (sim -> all).

    ``pose``: rear-axle world pose (m, m, rad). ``speed``: signed rear-axle speed along the heading
    (m/s). ``steer``: front steering angle (rad, positive turns left).
    """

    TAG: ClassVar[str] = "car_state"
    car: int
    tick: int
    t: float
    pose: Pose
    speed: float
    steer: float

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> CarState:
        g = cls.TAG
        return cls(
            car=_int(g, "car", m["car"], 0, MAX_CARS - 1),
            tick=_int(g, "tick", m["tick"], 0, MAX_TICK),
            t=_float(g, "t", m["t"], 0.0, MAX_TIME),
            pose=_pose(g, "pose", m["pose"]),
            speed=_float(g, "speed", m["speed"], -MAX_SPEED, MAX_SPEED),
            steer=_float(g, "steer", m["steer"], -MAX_STEER, MAX_STEER),
        )


@dataclass(frozen=True)
class CarCommand(Message):
    """A car's drive command for one tick (car -> sim or the onboard driver).

    ``speed``: signed rear-axle speed set-point (m/s). ``steer``: steering angle (rad).
    ``tick``: the state tick it answers. ``compute_s``: wall time the controller took (s).
    """

    TAG: ClassVar[str] = "car_command"
    car: int
    tick: int
    speed: float
    steer: float
    compute_s: float = 0.0

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> CarCommand:
        g = cls.TAG
        return cls(
            car=_int(g, "car", m["car"], 0, MAX_CARS - 1),
            tick=_int(g, "tick", m["tick"], 0, MAX_TICK),
            speed=_float(g, "speed", m["speed"], -MAX_SPEED, MAX_SPEED),
            steer=_float(g, "steer", m["steer"], -MAX_STEER, MAX_STEER),
            compute_s=_float(g, "compute_s", m["compute_s"], 0.0, 3600.0),
        )


@dataclass(frozen=True)
class ObjectState(Message):
    """The pushed object's measured state (sim -> all).

    ``pose``: world pose of its centre (m, m, rad). ``twist``: body-frame velocity
    ``(vx, vy, omega)`` in m/s, m/s, rad/s.
    """

    TAG: ClassVar[str] = "object_state"
    tick: int
    t: float
    pose: Pose
    twist: tuple[float, float, float]

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> ObjectState:
        g = cls.TAG
        tw = _vec(g, "twist", m["twist"], 3, 100.0)
        return cls(
            tick=_int(g, "tick", m["tick"], 0, MAX_TICK),
            t=_float(g, "t", m["t"], 0.0, MAX_TIME),
            pose=_pose(g, "pose", m["pose"]),
            twist=(tw[0], tw[1], tw[2]),
        )


@dataclass(frozen=True, eq=False)
class SegmentReference(Message):
    """A car's timed reference for one phase of the mission (coordinator -> car).

    Sample ``i`` asks for rear-axle world pose ``poses[i]`` (m, m, rad) and signed speed
    ``speeds[i]`` (m/s) at simulation time ``times[i]`` (s, strictly increasing). Before
    ``times[0]`` and after ``times[-1]`` the car holds the first or last pose at zero speed.
    ``curvatures`` (K,): path curvature dtheta/ds (1/m, positive left) at each sample.
    ``ref_id`` grows with every new reference of a mission; ``segment`` is the plan segment index
    (-1 when the phase has none); ``phase`` is one of :data:`PHASES`.
    ``formation`` (M, 4): rows ``(other_car, x, y, theta)``, the desired pose of this car in that
    car's rear-axle frame while pushing (m, m, rad); empty when the phase keeps no formation.
    Arrays: ``times`` (K,), ``poses`` (K, 3), ``speeds`` (K,), 1 <= K <= MAX_SAMPLES.
    """

    TAG: ClassVar[str] = "segment_reference"
    car: int
    mission: str
    ref_id: int
    phase: str
    segment: int
    times: FloatArray
    poses: FloatArray
    speeds: FloatArray
    curvatures: FloatArray
    formation: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))

    def __post_init__(self) -> None:
        object.__setattr__(self, "times", np.asarray(self.times, dtype=float).reshape(-1))
        object.__setattr__(self, "poses", np.asarray(self.poses, dtype=float).reshape(-1, 3))
        object.__setattr__(self, "speeds", np.asarray(self.speeds, dtype=float).reshape(-1))
        object.__setattr__(self, "curvatures", np.asarray(self.curvatures, dtype=float).reshape(-1))
        object.__setattr__(
            self, "formation", np.asarray(self.formation, dtype=float).reshape(-1, 4)
        )

    def formation_offsets(self) -> dict[int, Pose]:
        """``formation`` as ``{other_car: (x, y, theta)}``."""
        return {int(r[0]): (float(r[1]), float(r[2]), float(r[3])) for r in self.formation}

    def _to_wire(self) -> dict[str, Any]:
        return {
            "car": self.car,
            "mission": self.mission,
            "ref_id": self.ref_id,
            "phase": self.phase,
            "segment": self.segment,
            "times": _pack_array(self.times, 1),
            "poses": _pack_array(self.poses, 3),
            "speeds": _pack_array(self.speeds, 1),
            "curvatures": _pack_array(self.curvatures, 1),
            "formation": _pack_array(self.formation, 4),
        }

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> SegmentReference:
        g = cls.TAG
        times = _array(g, "times", m["times"], 1)
        poses = _array(g, "poses", m["poses"], 3)
        speeds = _array(g, "speeds", m["speeds"], 1)
        curvatures = _array(g, "curvatures", m["curvatures"], 1)
        formation = _array(g, "formation", m["formation"], 4, MAX_CARS)
        k = len(times)
        if k < 1:
            raise DecodeError(f"{g}.times: needs at least one sample")
        if len(poses) != k or len(speeds) != k or len(curvatures) != k:
            raise DecodeError(
                f"{g}: times has {k} rows but poses {len(poses)}, speeds {len(speeds)} "
                f"and curvatures {len(curvatures)}"
            )
        if np.abs(curvatures).max() > 1e3:
            raise DecodeError(f"{g}.curvatures: |curvature| above 1000 1/m")
        if formation.size and (
            np.any(formation[:, 0] != np.round(formation[:, 0]))
            or formation[:, 0].min() < 0
            or formation[:, 0].max() > MAX_CARS - 1
            or np.abs(formation[:, 1:3]).max() > MAX_COORD
            or np.abs(formation[:, 3]).max() > MAX_ANGLE
        ):
            raise DecodeError(f"{g}.formation: car ids or offsets out of range")
        if np.any(np.diff(times) <= 0.0):
            raise DecodeError(f"{g}.times: not strictly increasing")
        if times[0] < 0.0 or times[-1] > MAX_TIME:
            raise DecodeError(f"{g}.times: outside [0, {MAX_TIME}]")
        _check_poses(g, "poses", poses)
        if np.abs(speeds).max() > MAX_SPEED:
            raise DecodeError(f"{g}.speeds: |speed| above {MAX_SPEED} m/s")
        return cls(
            car=_int(g, "car", m["car"], 0, MAX_CARS - 1),
            mission=_ident(g, "mission", m["mission"]),
            ref_id=_int(g, "ref_id", m["ref_id"], 0, MAX_TICK),
            phase=_choice(g, "phase", m["phase"], PHASES),
            segment=_int(g, "segment", m["segment"], -1, 100_000),
            times=times,
            poses=poses,
            speeds=speeds,
            curvatures=curvatures,
            formation=formation,
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SegmentReference):
            return NotImplemented
        return (
            (self.car, self.mission, self.ref_id, self.phase, self.segment)
            == (other.car, other.mission, other.ref_id, other.phase, other.segment)
            and np.array_equal(self.times, other.times)
            and np.array_equal(self.poses, other.poses)
            and np.array_equal(self.speeds, other.speeds)
            and np.array_equal(self.curvatures, other.curvatures)
            and np.array_equal(self.formation, other.formation)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class CarStatus(Message):
    """A car service's health and progress (car -> operators, tests and recordings; sent
    after a command, at most about twice a second).

    ``state``: one of :data:`CAR_STATES`. ``ref_id``: the reference it tracks (-1 none).
    ``tracking_error_m``: distance (m) from its reference pose at the last tick.
    ``decode_errors``: malformed samples dropped so far.
    """

    TAG: ClassVar[str] = "car_status"
    car: int
    state: str
    ref_id: int
    tick: int
    tracking_error_m: float
    decode_errors: int
    commands: int

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> CarStatus:
        g = cls.TAG
        return cls(
            car=_int(g, "car", m["car"], 0, MAX_CARS - 1),
            state=_choice(g, "state", m["state"], CAR_STATES),
            ref_id=_int(g, "ref_id", m["ref_id"], -1, MAX_TICK),
            tick=_int(g, "tick", m["tick"], 0, MAX_TICK),
            tracking_error_m=_float(g, "tracking_error_m", m["tracking_error_m"], 0.0, 1e5),
            decode_errors=_int(g, "decode_errors", m["decode_errors"], 0, MAX_TICK),
            commands=_int(g, "commands", m["commands"], 0, MAX_TICK),
        )


@dataclass(frozen=True)
class MissionRequest(Message):
    """Start a mission (query to the coordinator).

    ``goal``: the object's goal pose (m, m, rad); None uses the scenario's goal. ``feedback``:
    replan from the measured object pose when it drifts; None uses the coordinator's default.
    ``seed``: the trial's seed, for the record only (the sim's reset draws the trial noise; each
    car seeds its controller from the mission id and its own id). ``epoch``: the coordinator
    waits until it sees the simulator's clock at this reset count or later (after a reset).
    """

    TAG: ClassVar[str] = "mission_request"
    mission: str
    goal: Pose | None = None
    feedback: bool | None = None
    seed: int = 0
    epoch: int = 0

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> MissionRequest:
        g = cls.TAG
        return cls(
            mission=_ident(g, "mission", m["mission"]),
            goal=None if m["goal"] is None else _pose(g, "goal", m["goal"]),
            feedback=None if m["feedback"] is None else _bool(g, "feedback", m["feedback"]),
            seed=_int(g, "seed", m["seed"], 0, (1 << 32) - 1),
            epoch=_int(g, "epoch", m["epoch"], 0, MAX_TICK),
        )


@dataclass(frozen=True, eq=False)
class MissionStatus(Message):
    """The mission's progress (coordinator -> all; also the reply to a MissionRequest).

    ``state``: one of :data:`MISSION_STATES`; ``reason`` says why it failed (or why a request was
    refused), empty otherwise. ``segment`` / ``n_segments``: plan progress (-1 / 0 before a plan).
    ``object_pose``: last measured object pose (m, m, rad). ``planned_path``: (K, 3) object poses
    of the current plan, sent when the plan is new or replanned, else empty.
    ``decode_errors``: malformed samples the coordinator dropped so far. ``replans``: feedback
    replans so far.
    """

    TAG: ClassVar[str] = "mission_status"
    mission: str
    state: str
    reason: str
    segment: int
    n_segments: int
    tick: int
    t: float
    object_pose: Pose
    planned_path: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    decode_errors: int = 0
    replans: int = 0

    def __post_init__(self) -> None:
        path = np.asarray(self.planned_path, dtype=float).reshape(-1, 3)
        object.__setattr__(self, "planned_path", path)

    @property
    def finished(self) -> bool:
        return self.state in ("done", "failed")

    def _to_wire(self) -> dict[str, Any]:
        d = super()._to_wire()
        d["planned_path"] = _pack_array(self.planned_path, 3)
        return d

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> MissionStatus:
        g = cls.TAG
        path = _array(g, "planned_path", m["planned_path"], 3)
        _check_poses(g, "planned_path", path)
        return cls(
            mission=_ident(g, "mission", m["mission"]),
            state=_choice(g, "state", m["state"], MISSION_STATES),
            reason=_text(g, "reason", m["reason"]),
            segment=_int(g, "segment", m["segment"], -1, 100_000),
            n_segments=_int(g, "n_segments", m["n_segments"], 0, 100_000),
            tick=_int(g, "tick", m["tick"], 0, MAX_TICK),
            t=_float(g, "t", m["t"], 0.0, MAX_TIME),
            object_pose=_pose(g, "object_pose", m["object_pose"]),
            planned_path=path,
            decode_errors=_int(g, "decode_errors", m["decode_errors"], 0, MAX_TICK),
            replans=_int(g, "replans", m["replans"], 0, MAX_TICK),
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MissionStatus):
            return NotImplemented
        return self._to_wire() == other._to_wire()

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class ClockTick(Message):
    """The simulator finished publishing the states of ``tick`` at time ``t`` (sim -> all).

    ``period``: control period (s). ``mode``: "lockstep" or "realtime". ``epoch``: how many
    resets the sim has served (0 before the first), so that a state can be told apart from a
    previous trial's.
    """

    TAG: ClassVar[str] = "clock_tick"
    tick: int
    t: float
    period: float
    mode: str
    epoch: int = 0

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> ClockTick:
        g = cls.TAG
        return cls(
            tick=_int(g, "tick", m["tick"], 0, MAX_TICK),
            t=_float(g, "t", m["t"], 0.0, MAX_TIME),
            period=_float(g, "period", m["period"], 1e-4, 10.0),
            mode=_choice(g, "mode", m["mode"], CLOCK_MODES),
            epoch=_int(g, "epoch", m["epoch"], 0, MAX_TICK),
        )


@dataclass(frozen=True)
class TickAck(Message):
    """The coordinator has handled ``tick`` (coordinator -> sim and cars, lockstep only).

    ``ref_ids[i]``: the reference of ``mission`` car ``i`` must use for this tick (-1: none,
    hold still). Cars answer a tick only after this, so that every reference decided at a tick
    applies at that tick, whatever the network's delivery order.
    """

    TAG: ClassVar[str] = "tick_ack"
    tick: int
    ref_ids: tuple[int, ...]
    mission: str = "none"

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> TickAck:
        g = cls.TAG
        raw = m["ref_ids"]
        if not isinstance(raw, list) or len(raw) > MAX_CARS:
            raise DecodeError(f"{g}.ref_ids: expected a list of at most {MAX_CARS} integers")
        return cls(
            tick=_int(g, "tick", m["tick"], 0, MAX_TICK),
            ref_ids=tuple(_int(g, f"ref_ids[{i}]", r, -1, MAX_TICK) for i, r in enumerate(raw)),
            mission=_ident(g, "mission", m["mission"]),
        )


@dataclass(frozen=True)
class EmergencyStop(Message):
    """Stop every car now (any service -> all). ``engaged`` False releases a previous stop.

    ``source``: the service that sent it; ``reason``: why; ``t``: sim time (s) it was decided.
    """

    TAG: ClassVar[str] = "emergency_stop"
    source: str
    reason: str
    t: float
    engaged: bool = True

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> EmergencyStop:
        g = cls.TAG
        return cls(
            source=_text(g, "source", m["source"], 64),
            reason=_text(g, "reason", m["reason"]),
            t=_float(g, "t", m["t"], 0.0, MAX_TIME),
            engaged=_bool(g, "engaged", m["engaged"]),
        )


@dataclass(frozen=True, eq=False)
class ResetRequest(Message):
    """Reset the simulated world for a trial (query to the sim).

    ``seed``: trial seed; it draws the sim's configured trial noise (initial poses, friction).
    ``car_poses``: (N, 3) rear-axle start poses (m, m, rad), or empty for the sim's default.
    """

    TAG: ClassVar[str] = "reset_request"
    seed: int
    car_poses: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))

    def __post_init__(self) -> None:
        poses = np.asarray(self.car_poses, dtype=float).reshape(-1, 3)
        object.__setattr__(self, "car_poses", poses)

    def _to_wire(self) -> dict[str, Any]:
        return {"seed": self.seed, "car_poses": _pack_array(self.car_poses, 3)}

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> ResetRequest:
        g = cls.TAG
        poses = _array(g, "car_poses", m["car_poses"], 3, MAX_CARS)
        _check_poses(g, "car_poses", poses)
        return cls(seed=_int(g, "seed", m["seed"], 0, (1 << 32) - 1), car_poses=poses)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ResetRequest):
            return NotImplemented
        return self.seed == other.seed and np.array_equal(self.car_poses, other.car_poses)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class SimStats(Message):
    """The simulator's timing since its last reset (reply to a query on ``sim/stats``).

    ``steps``: control periods stepped; ``sim_s`` / ``wall_s``: simulated and wall time (s) spent
    stepping since the first step; ``on_time``: car commands that answered their tick before the
    next step; ``missed``: live cars' ticks stepped without that tick's command (lockstep: after
    the timeout; real time: at the deadline); ``stale_steps``: car-steps driven at zero speed by
    the watchdog; ``latency_*_ms``: state publication to command arrival (ms); ``overruns``: real-time
    periods that started late by more than one period; ``mu_ground``: the trial's object-floor
    friction after noise; ``decode_errors``: malformed samples dropped since the sim started.
    """

    TAG: ClassVar[str] = "sim_stats"
    mode: str
    steps: int
    sim_s: float
    wall_s: float
    on_time: int
    missed: int
    stale_steps: int
    latency_p50_ms: float
    latency_p99_ms: float
    latency_max_ms: float
    overruns: int
    mu_ground: float
    decode_errors: int = 0

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> SimStats:
        g = cls.TAG
        return cls(
            mode=_choice(g, "mode", m["mode"], CLOCK_MODES),
            steps=_int(g, "steps", m["steps"], 0, MAX_TICK),
            sim_s=_float(g, "sim_s", m["sim_s"], 0.0, MAX_TIME),
            wall_s=_float(g, "wall_s", m["wall_s"], 0.0, MAX_TIME),
            on_time=_int(g, "on_time", m["on_time"], 0, MAX_TICK),
            missed=_int(g, "missed", m["missed"], 0, MAX_TICK),
            stale_steps=_int(g, "stale_steps", m["stale_steps"], 0, MAX_TICK),
            latency_p50_ms=_float(g, "latency_p50_ms", m["latency_p50_ms"], 0.0, 1e7),
            latency_p99_ms=_float(g, "latency_p99_ms", m["latency_p99_ms"], 0.0, 1e7),
            latency_max_ms=_float(g, "latency_max_ms", m["latency_max_ms"], 0.0, 1e7),
            overruns=_int(g, "overruns", m["overruns"], 0, MAX_TICK),
            mu_ground=_float(g, "mu_ground", m["mu_ground"], 0.0, 100.0),
            decode_errors=_int(g, "decode_errors", m["decode_errors"], 0, MAX_TICK),
        )


@dataclass(frozen=True)
class Ack(Message):
    """A query's reply when there is nothing more to say: ``ok`` and, if not, ``reason``."""

    TAG: ClassVar[str] = "ack"
    ok: bool
    reason: str = ""

    @classmethod
    def _from_wire(cls, m: Mapping[str, Any]) -> Ack:
        g = cls.TAG
        return cls(ok=_bool(g, "ok", m["ok"]), reason=_text(g, "reason", m["reason"]))


MESSAGE_TYPES: dict[str, type[Message]] = {
    c.TAG: c
    for c in (
        CarState,
        CarCommand,
        ObjectState,
        SegmentReference,
        CarStatus,
        MissionRequest,
        MissionStatus,
        ClockTick,
        TickAck,
        EmergencyStop,
        ResetRequest,
        SimStats,
        Ack,
    )
}
