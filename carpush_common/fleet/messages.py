"""Every message the fleet exchanges, with its msgpack encoding and validating decoding.

One frozen :class:`msgspec.Struct` per message, each field declared once with its constraints
(ranges, lengths, patterns, allowed values) in its annotation. ``encode()`` gives the wire bytes:
a msgpack map holding ``"v"`` (:data:`SCHEMA_VERSION`), ``"type"`` (the message's tag) and the
fields. ``decode(data)`` is the inverse and checks everything a peer could get wrong: payload
size, msgpack syntax, the version and tag, unknown or missing fields, types, array shapes,
finiteness and ranges (a float range also rejects NaN and infinities). Any failure raises
:class:`~carpush_common.errors.DecodeError` whose message names the field. Constructing a
message checks nothing (as before): a receiver's ``decode`` is where a peer's mistakes are caught.

Frames and units follow docs/architecture.md: SI units, world poses ``(x, y, theta)`` in m and rad,
a car's pose is its rear-axle middle, the object's pose is its centre. Times called ``t`` are
simulation time in seconds since the simulator's last reset (in real-time mode simulation time
advances with the wall clock); ``tick`` counts the simulator's control periods since that reset.

Large arrays (reference samples, planned paths) travel as raw little-endian float64 bytes with
their row count implied by the byte length, which keeps a 1000-sample reference at about 32 kB.
In Python they are float64 numpy arrays. This module runs on the onboard adapter's Python 3.8
without numpy (its messages are scalar): numpy is imported at the first array message.
"""

from __future__ import annotations

import math
import re
import sys
from typing import TYPE_CHECKING, Any, ClassVar, Dict, Literal, Optional, Tuple, TypeVar

import msgspec
from msgspec import Meta

from carpush_common.errors import DecodeError

if sys.version_info >= (3, 9):
    from typing import Annotated, get_args  # novermin (guarded: 3.8 uses typing_extensions)
else:  # Python 3.8, the onboard adapter on ROS Noetic (deploy/onboard-requirements.txt); its
    # typing.Literal stays: msgspec 0.18 does not take typing_extensions' copy of it
    from typing_extensions import Annotated, get_args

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
MAX_CURVATURE = 1.0e3  # 1/m
MAX_SEGMENTS = 100_000

Pose = Tuple[float, float, float]  # typing.Tuple: a runtime alias, Python 3.8 has no tuple[...]

CarStateName = Literal["idle", "tracking", "holding", "stopped"]
Phase = Literal["position", "push", "reposition", "hold"]
MissionState = Literal[
    "accepted", "planning", "positioning", "pushing", "repositioning", "done", "failed"
]
ClockMode = Literal["lockstep", "realtime"]
CAR_STATES: tuple[str, ...] = get_args(CarStateName)
PHASES: tuple[str, ...] = get_args(Phase)
MISSION_STATES: tuple[str, ...] = get_args(MissionState)
CLOCK_MODES: tuple[str, ...] = get_args(ClockMode)

M = TypeVar("M", bound="Message")


# --------------------------------------------------------------------------------------------
# field types: each range, length and pattern is declared here once and checked by decode


def _between(lo: float, hi: float) -> Meta:
    return Meta(ge=lo, le=hi)


CarId = Annotated[int, _between(0, MAX_CARS - 1)]
Count = Annotated[int, _between(0, MAX_TICK)]  # ticks, counters
RefId = Annotated[int, _between(-1, MAX_TICK)]  # -1: none
Lease = Annotated[int, _between(1, MAX_TICK)]
Seed = Annotated[int, _between(0, (1 << 32) - 1)]
SegmentIndex = Annotated[int, _between(-1, MAX_SEGMENTS)]  # -1: none
Time = Annotated[float, _between(0.0, MAX_TIME)]  # s
Coord = Annotated[float, _between(-MAX_COORD, MAX_COORD)]  # m
Angle = Annotated[float, _between(-MAX_ANGLE, MAX_ANGLE)]  # rad
Speed = Annotated[float, _between(-MAX_SPEED, MAX_SPEED)]  # m/s
Steer = Annotated[float, _between(-MAX_STEER, MAX_STEER)]  # rad
Rate = Annotated[float, _between(-100.0, 100.0)]  # a twist component, m/s or rad/s
Millis = Annotated[float, _between(0.0, 1e7)]  # ms
# Field types are aliases: msgspec evaluates a Struct's annotations at run time, where Python 3.8
# knows neither tuple[...] nor X | None
WirePose = Tuple[Coord, Coord, Angle]
Twist = Tuple[Rate, Rate, Rate]
MaybePose = Optional[WirePose]
MaybeBool = Optional[bool]
MaybeTime = Optional[Time]
# free text: printable (checked after decoding, str.isprintable), at most MAX_TEXT characters
Text = Annotated[str, Meta(max_length=MAX_TEXT)]
Source = Annotated[str, Meta(max_length=64)]
Ident = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_.\-]{1,64}$")]
RefIds = Annotated[Tuple[RefId, ...], Meta(max_length=MAX_CARS)]
# a member's incarnation: the random nonce of its seals (membership.NONCE_BYTES), by role
RoleName = Annotated[str, Meta(pattern=r"^[a-z]{1,16}(/[0-9]{1,3})?$")]
Nonce = Annotated[bytes, Meta(min_length=8, max_length=8)]
Epochs = Annotated[Tuple[Tuple[RoleName, Nonce], ...], Meta(max_length=2 * MAX_CARS + 1)]
WallTime = Annotated[float, _between(0.0, 1.0e11)]  # s since the Unix epoch (0: not given)


class _Rows:
    """How an array field travels and what it may hold: float64 bytes on the wire, in Python a
    float64 numpy array of ``cols`` columns ((rows,) when 1) and at most ``max_rows`` rows, every
    entry finite, ``abs(column j) <= bounds[j]`` and ``column j >= lower[j]`` where given;
    ``whole_first``: the first column holds whole numbers (car ids)."""

    def __init__(
        self,
        what: str,
        bounds: tuple[float, ...],
        max_rows: int = MAX_SAMPLES,
        lower: tuple[float, ...] | None = None,
        whole_first: bool = False,
    ) -> None:
        self.what = what
        self.cols = len(bounds)
        self.bounds = bounds
        self.max_rows = max_rows
        self.lower = lower
        self.whole_first = whole_first

    def from_wire(self, raw: bytes) -> FloatArray:
        """Wire bytes -> the checked array; raises ValueError saying what is wrong."""
        import numpy  # here, not at the top: the onboard adapter decodes without numpy

        row = 8 * self.cols
        if len(raw) % row:
            raise ValueError(f"{len(raw)} bytes is not a whole number of rows")
        rows = len(raw) // row
        if rows > self.max_rows:
            raise ValueError(f"{rows} rows, at most {self.max_rows} allowed")
        table = numpy.frombuffer(raw, dtype="<f8").astype(numpy.float64).reshape(rows, self.cols)
        if rows:
            # one pass finds both: NaN fails every comparison, and every bound is finite
            if not (numpy.abs(table).max(axis=0) <= self.bounds).all():
                if not numpy.isfinite(table).all():
                    raise ValueError("contains non-finite numbers")
                raise ValueError(f"{self.what} outside the bounds {self.bounds}")
            if self.lower is not None and not (table.min(axis=0) >= self.lower).all():
                raise ValueError(f"{self.what} below the lower bounds {self.lower}")
            if self.whole_first and not (table[:, 0] == numpy.round(table[:, 0])).all():
                raise ValueError(f"{self.what}: not whole numbers")
        return table.reshape(-1) if self.cols == 1 else table

    def shaped(self, value: Any) -> FloatArray:
        """``value`` (an array, a list or wire bytes) as this field's array."""
        if isinstance(value, bytes):
            return self.from_wire(value)
        a = np.asarray(value, dtype=float)
        return a.reshape(-1) if self.cols == 1 else a.reshape(-1, self.cols)


def _array(rows: _Rows) -> Any:
    # bytes for msgspec; rows checks them in __post_init__ (msgspec ignores that annotation)
    return Annotated[bytes, rows]


_POSE_BOUNDS = (MAX_COORD, MAX_COORD, MAX_ANGLE)
if TYPE_CHECKING:
    Times = FloatArray
    Speeds = FloatArray
    Curvatures = FloatArray
    Poses = FloatArray
    CarPoses = FloatArray
    Formation = FloatArray
else:
    Times = _array(_Rows("time", (MAX_TIME,), lower=(0.0,)))
    Speeds = _array(_Rows("|speed|", (MAX_SPEED,)))
    Curvatures = _array(_Rows("|curvature|", (MAX_CURVATURE,)))
    Poses = _array(_Rows("pose", _POSE_BOUNDS))
    CarPoses = _array(_Rows("pose", _POSE_BOUNDS, max_rows=MAX_CARS))
    Formation = _array(
        _Rows(
            "car id or offset",
            (MAX_CARS - 1, *_POSE_BOUNDS),
            max_rows=MAX_CARS,
            lower=(0.0, -math.inf, -math.inf, -math.inf),
            whole_first=True,
        )
    )


def clean_text(text: str, max_len: int = MAX_TEXT) -> str:
    """``text`` made fit for a free-text field: control characters become spaces, cut to
    ``max_len`` characters (senders use this; decoders reject what does not fit)."""
    return "".join(c if c.isprintable() else " " for c in text)[:max_len]


def _snake(name: str) -> str:
    """The wire tag of message class ``name``: CarState -> car_state."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def _enc_hook(value: Any) -> Any:
    if type(value).__module__ == "numpy":
        if getattr(value, "ndim", 0):  # an array field
            return np.ascontiguousarray(value, dtype="<f8").tobytes()
        return value.item()  # a numpy scalar where a number goes
    raise NotImplementedError(f"cannot encode {type(value).__name__}")


# --------------------------------------------------------------------------------------------
# the base class


class Message(
    msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="type", tag=_snake
):
    """Base of every message: ``TAG`` names it on the wire (``type``); subclasses are frozen
    msgspec Structs whose annotations declare each field's constraints."""

    TAG: ClassVar[str]

    def encode(self) -> bytes:
        """The msgpack wire bytes of this message."""
        body = {"v": SCHEMA_VERSION, "type": self.TAG, **msgspec.structs.asdict(self)}
        data = _ENCODER.encode(body)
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
        for name in _WIRE_REQUIRED[cls]:
            if name not in m:
                raise DecodeError(f"{cls.TAG}: missing field {name!r}")
        try:
            out = msgspec.convert(m, cls)
        except msgspec.ValidationError as err:
            raise DecodeError(_explain(cls.TAG, str(err), m)) from None
        for name in _TEXT_FIELDS[cls]:
            if not getattr(out, name).isprintable():
                raise DecodeError(f"{cls.TAG}.{name}: contains control characters")
        out._check()
        return out

    def _check(self) -> None:
        """Checks across fields after decoding (none by default); raises DecodeError."""

    def _post_arrays(self) -> None:
        """Array fields as float64 arrays of their declared shape: from the wire's bytes (checked)
        when decoding, from arrays or lists when constructed."""
        for name, rows in _ARRAY_FIELDS[type(self)]:
            try:
                value = rows.shaped(getattr(self, name))
            except ValueError as err:
                raise ValueError(f"{name}: {err}") from None
            msgspec.structs.force_setattr(self, name, value)

    def _equal(self, other: object) -> bool:
        """Field-wise equality that compares array fields by value."""
        if type(other) is not type(self):
            return NotImplemented
        for name in self.__struct_fields__:
            a, b = getattr(self, name), getattr(other, name)
            if hasattr(a, "shape") or hasattr(b, "shape"):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
_ENVELOPE = msgspec.msgpack.Decoder(Dict[str, Any])
_EXPECTED = {
    "int": "an integer",
    "float": "a number",
    "str": "a string",
    "bool": "true or false",
    "array": "a list",
    "object": "a map",
}
_MSGSPEC_ERROR = re.compile(r"^(?P<what>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)


def _value_at(m: Any, path: str) -> Any:
    """The value at a msgspec error path (``.pose[1]``) in the decoded map ``m``, else None."""
    for name, index in re.findall(r"\.(\w+)|\[(\d+)\]", path):
        try:
            m = m[name] if name else m[int(index)]
        except (KeyError, IndexError, TypeError):
            return None
    return m


def _explain(tag: str, error: str, m: dict[str, Any]) -> str:
    """msgspec's validation error about map ``m`` as ``tag.field: what is wrong``."""
    match = _MSGSPEC_ERROR.match(error)
    what, path = (match["what"], match["path"] or "") if match else (error, "")
    unknown = re.match(r"Object contains unknown field `(.*)`", what)
    if unknown:
        return f"{tag}: unknown field {unknown[1]!r}"
    missing = re.match(r"Object missing required field `(.*)`", what)
    if missing:
        return f"{tag}: missing field {missing[1]!r}"
    inner = re.match(r"(\w+): (.*)$", what, re.S)
    if not path and inner and inner[1] in m:  # an array field's check (__post_init__)
        path, what = f".{inner[1]}", inner[2]
    bound = re.match(r"Expected `(int|float)` (>=|<=) (\S+)$", what)
    choice = re.match(r"Invalid enum value (.*)$", what)
    if choice and path[1:] in _CHOICES.get(tag, {}):
        what = f"{choice[1]} not one of {', '.join(_CHOICES[tag][path[1:]])}"
    elif bound:
        value = _value_at(m, path)
        if isinstance(value, float) and not math.isfinite(value):
            what = f"not finite ({value})"
        else:
            what = f"{value!r} outside the allowed range (must be {bound[2]} {bound[3]})"
    else:
        what = re.sub(r"Expected `(\w+)`", lambda e: "expected " + _EXPECTED.get(e[1], e[1]), what)
        what = re.sub(r"got `(\w+)`", r"got \1", what)
    return f"{tag}{'.' if path[:1] not in ('', '[') else ''}{path.lstrip('.')}: {what}"


def _unpack(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"payload must be bytes, got {type(data).__name__}")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(data)} B exceeds the {MAX_PAYLOAD_BYTES} B cap")
    try:
        m: dict[str, Any] = _ENVELOPE.decode(data)
    except msgspec.ValidationError as err:
        text = str(err)
        if "at `key`" in text:  # msgpack also allows binary or integer keys
            raise DecodeError(f"a field name is not a string ({text})") from None
        raise DecodeError(f"expected a msgpack map ({text})") from None
    except msgspec.DecodeError as err:
        raise DecodeError(f"not valid msgpack: {err}") from None
    version = m.pop("v", None)
    if type(version) is not int or version != SCHEMA_VERSION:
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


def replace(message: M, **changes: Any) -> M:
    """A copy of ``message`` with ``changes`` (``dataclasses.replace`` for messages)."""
    return msgspec.structs.replace(message, **changes)


def field_names(cls: type[Message]) -> tuple[str, ...]:
    """The field names of message type ``cls``, in wire order after ``v`` and ``type``."""
    return cls.__struct_fields__


def array_field_names(cls: type[Message]) -> tuple[str, ...]:
    """The fields of ``cls`` that hold numpy arrays (float64 bytes on the wire)."""
    return tuple(name for name, _ in _ARRAY_FIELDS[cls])


# --------------------------------------------------------------------------------------------
# the messages


class CarState(Message, frozen=True):
    """One car's measured state at a simulator tick (sim -> all).

    ``pose``: rear-axle world pose (m, m, rad). ``speed``: signed rear-axle speed along the heading
    (m/s). ``steer``: front steering angle (rad, positive turns left). ``pose_t``: the fleet time
    (s) at which ``pose`` was measured (its stamp; ``t - pose_t`` is its age, which grows while
    the pose stream is paused or frozen); None (older senders): taken as ``t``. ``lease_floor``:
    the highest mission lease the sender (a simulator or onboard adapter) has seen, so that a new
    coordinator starts its leases above it whatever its clock says. ``wall``: the sender's wall
    clock (s since the Unix epoch) when it sent this, only to report clock differences.
    """

    car: CarId
    tick: Count
    t: Time
    pose: WirePose
    speed: Speed
    steer: Steer
    pose_t: MaybeTime = None
    lease_floor: Count = 0
    wall: WallTime = 0.0


class CarCommand(Message, frozen=True):
    """A car's drive command for one tick (car -> sim or the onboard driver).

    ``speed``: signed rear-axle speed set-point (m/s). ``steer``: steering angle (rad).
    ``tick``: the state tick it answers. ``compute_s``: wall time the controller took (s).
    """

    car: CarId
    tick: Count
    speed: Speed
    steer: Steer
    compute_s: Annotated[float, _between(0.0, 3600.0)] = 0.0


class ObjectState(Message, frozen=True):
    """The pushed object's measured state (sim -> all).

    ``pose``: world pose of its centre (m, m, rad). ``twist``: body-frame velocity
    ``(vx, vy, omega)`` in m/s, m/s, rad/s. ``pose_t``: when ``pose`` was measured (s, as in
    :class:`CarState`); None: taken as ``t``.
    """

    tick: Count
    t: Time
    pose: WirePose
    twist: Twist
    pose_t: MaybeTime = None


class SegmentReference(Message, frozen=True):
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

    car: CarId
    mission: Ident
    ref_id: Annotated[int, _between(0, MAX_TICK)]
    phase: Phase
    segment: SegmentIndex
    times: Times
    poses: Poses
    speeds: Speeds
    curvatures: Curvatures
    formation: Formation = msgspec.field(default_factory=lambda: np.zeros((0, 4)))

    def __post_init__(self) -> None:
        self._post_arrays()

    def __eq__(self, other: object) -> bool:
        return self._equal(other)

    def _check(self) -> None:
        g = self.TAG
        k = len(self.times)
        if k < 1:
            raise DecodeError(f"{g}.times: needs at least one sample")
        if len(self.poses) != k or len(self.speeds) != k or len(self.curvatures) != k:
            raise DecodeError(
                f"{g}: times has {k} rows but poses {len(self.poses)}, speeds "
                f"{len(self.speeds)} and curvatures {len(self.curvatures)}"
            )
        if np.any(np.diff(self.times) <= 0.0):
            raise DecodeError(f"{g}.times: not strictly increasing")

    def formation_offsets(self) -> dict[int, Pose]:
        """``formation`` as ``{other_car: (x, y, theta)}``."""
        return {int(r[0]): (float(r[1]), float(r[2]), float(r[3])) for r in self.formation}


class CarStatus(Message, frozen=True):
    """A car service's health and progress (car -> operators, tests and recordings; sent
    after a command, at most about twice a second).

    ``state``: one of :data:`CAR_STATES`. ``ref_id``: the reference it tracks (-1 none).
    ``tracking_error_m``: distance (m) from its reference pose at the last tick.
    ``decode_errors``: malformed samples dropped so far. ``strangers``: samples from outside the
    fleet's declared members ignored so far (docs/safety.md, membership).

    Published every ``SafetyParams.member_period`` (0.05 s) from the controller's main loop: it is
    also the car's heartbeat, by which the coordinator tells a hung controller from a live one.
    ``lease_floor`` and ``wall``: as in :class:`CarState` (the controller's).
    """

    car: CarId
    state: CarStateName
    ref_id: RefId
    tick: Count
    tracking_error_m: Annotated[float, _between(0.0, 1e5)]
    decode_errors: Count
    commands: Count
    strangers: Count = 0
    lease_floor: Count = 0
    wall: WallTime = 0.0


class MissionRequest(Message, frozen=True):
    """Start a mission (query to the coordinator).

    ``goal``: the object's goal pose (m, m, rad); None uses the scenario's goal. ``feedback``:
    replan from the measured object pose when it drifts; None uses the coordinator's default.
    ``seed``: the trial's seed, for the record only (the sim's reset draws the trial noise; each
    car seeds its controller from the mission id and its own id). ``epoch``: the coordinator
    waits until it sees the simulator's clock at this reset count or later (after a reset).
    """

    mission: Ident
    goal: MaybePose = None
    feedback: MaybeBool = None
    seed: Seed = 0
    epoch: Count = 0


class MissionStatus(Message, frozen=True):
    """The mission's progress (coordinator -> all; also the reply to a MissionRequest).

    ``state``: one of :data:`MISSION_STATES`; ``reason`` says why it failed (or why a request was
    refused), empty otherwise. ``segment`` / ``n_segments``: plan progress (-1 / 0 before a plan).
    ``object_pose``: last measured object pose (m, m, rad). ``planned_path``: (K, 3) object poses
    of the current plan, sent when the plan is new or replanned, else empty.
    ``decode_errors``: malformed samples the coordinator dropped so far. ``replans``: feedback
    replans so far. ``strangers``: samples, tokens and queries from outside the fleet's declared
    members the coordinator ignored so far.

    A finished mission's status is re-published every ``SafetyParams.status_repeat`` s until the
    next mission starts, and the latest is the reply to a query on ``mission/status``.
    """

    mission: Ident
    state: MissionState
    reason: Text
    segment: SegmentIndex
    n_segments: Annotated[int, _between(0, MAX_SEGMENTS)]
    tick: Count
    t: Time
    object_pose: WirePose
    planned_path: Poses = msgspec.field(default_factory=lambda: np.zeros((0, 3)))
    decode_errors: Count = 0
    replans: Count = 0
    strangers: Count = 0

    def __post_init__(self) -> None:
        self._post_arrays()

    def __eq__(self, other: object) -> bool:
        return self._equal(other)

    @property
    def finished(self) -> bool:
        return self.state in ("done", "failed")


class ClockTick(Message, frozen=True):
    """The simulator finished publishing the states of ``tick`` at time ``t`` (sim -> all).

    ``period``: control period (s). ``mode``: "lockstep" or "realtime". ``epoch``: how many
    resets the sim has served (0 before the first), so that a state can be told apart from a
    previous trial's.
    """

    tick: Count
    t: Time
    period: Annotated[float, _between(1e-4, 10.0)]
    mode: ClockMode
    epoch: Count = 0


class TickAck(Message, frozen=True):
    """The coordinator has handled ``tick`` (coordinator -> sim and cars, lockstep only).

    ``ref_ids[i]``: the reference of ``mission`` car ``i`` must use for this tick (-1: none,
    hold still). Cars answer a tick only after this, so that every reference decided at a tick
    applies at that tick, whatever the network's delivery order.
    """

    tick: Count
    ref_ids: RefIds
    mission: Ident = "none"


class EmergencyStop(Message, frozen=True):
    """Stop every car now, latched until released (docs/safety.md).

    On ``estop`` (anyone, ``engaged`` true) it engages the latch of every simulator, adapter and
    controller; on ``estop/release`` (the coordinator only, ``engaged`` false, as it starts a new
    mission) it releases them. ``source``: the service that sent it; ``reason``: why; ``t``: sim
    time (s) it was decided. ``lease``: the mission lease it is about (an engage: the lease that
    failed or lapsed, 0 for the whole fleet whatever runs; a release: the new mission's lease).
    An engage about a lease that has already ended where it arrives is stale and ignored.
    ``epochs``: a release's members, each with the incarnation (seal nonce) the coordinator heard
    from it: a member releases only a release that names its own incarnation, so that none
    captured from the wire releases a member started since (docs/safety.md, freshness).
    """

    source: Source
    reason: Text
    t: Time
    engaged: bool = True
    lease: Count = 0
    epochs: Epochs = ()

    def epoch_of(self, role: str) -> bytes | None:
        """The incarnation this message names for ``role`` (None: not named)."""
        return _epoch_of(self.epochs, role)


class MissionHeartbeat(Message, frozen=True):
    """The coordinator's mission lease (coordinator -> all, every ``SafetyParams.heartbeat_period``
    s, 20 Hz, while ``mission`` runs).

    ``lease``: the id the coordinator gave this run of the mission (ids only grow, so an old
    lease is never mistaken for a new one; > 0). ``seq``: heartbeats of this lease so far.
    ``live``: false in the few heartbeats that end the lease cleanly when the mission finishes.
    A car, adapter or simulator drives only while it holds a live lease: without a heartbeat
    for ``SafetyParams.lease_timeout`` s the lease lapses there, for good.
    ``epochs``: the mission's members, each with the incarnation (seal nonce) the coordinator
    heard from it as the mission started: a member takes only a heartbeat that names its own
    incarnation, so that none captured from the wire drives a member started since.
    """

    mission: Ident
    lease: Lease
    seq: Count
    live: bool = True
    epochs: Epochs = ()

    def epoch_of(self, role: str) -> bytes | None:
        """The incarnation this heartbeat names for ``role`` (None: not named)."""
        return _epoch_of(self.epochs, role)


def _epoch_of(epochs: tuple[tuple[str, bytes], ...], role: str) -> bytes | None:
    for name, nonce in epochs:
        if name == role:
            return nonce
    return None


class LeaderClaim(Message, frozen=True):
    """A coordinator's claim on its fleet (coordinator -> coordinators, every
    ``LeaderParams.period`` s; carpush_common.fleet.freshness.Leadership).

    ``epoch``: the claimant's incarnation (the nonce of its seals). ``leading``: it leads the
    fleet (else it stands by). ``lease``: the last mission lease it gave (0: none), for the log.
    """

    epoch: Nonce
    leading: bool
    lease: Count = 0


class ResetRequest(Message, frozen=True):
    """Reset the simulated world for a trial (query to the sim).

    ``seed``: trial seed; it draws the sim's configured trial noise (initial poses, friction).
    ``car_poses``: (N, 3) rear-axle start poses (m, m, rad), or empty for the sim's default.
    """

    seed: Seed
    car_poses: CarPoses = msgspec.field(default_factory=lambda: np.zeros((0, 3)))

    def __post_init__(self) -> None:
        self._post_arrays()

    def __eq__(self, other: object) -> bool:
        return self._equal(other)


class SimStats(Message, frozen=True):
    """The simulator's timing since its last reset (reply to a query on ``sim/stats``).

    ``steps``: control periods stepped; ``sim_s`` / ``wall_s``: simulated and wall time (s) spent
    stepping since the first step; ``on_time``: car commands that answered their tick before the
    next step; ``missed``: live cars' ticks stepped without that tick's command (lockstep: after
    the timeout; real time: at the deadline); ``stale_steps``: car-steps driven at zero speed by
    the watchdog; ``latency_*_ms``: state publication to command arrival (ms); ``overruns``: real-time
    periods that started late by more than one period; ``mu_ground``: the trial's object-floor
    friction after noise; ``decode_errors``: malformed samples dropped since the sim started;
    ``strangers``: samples and queries from outside the fleet's declared members ignored since then.
    """

    mode: ClockMode
    steps: Count
    sim_s: Time
    wall_s: Time
    on_time: Count
    missed: Count
    stale_steps: Count
    latency_p50_ms: Millis
    latency_p99_ms: Millis
    latency_max_ms: Millis
    overruns: Count
    mu_ground: Annotated[float, _between(0.0, 100.0)]
    decode_errors: Count = 0
    strangers: Count = 0


class Ack(Message, frozen=True):
    """A query's reply when there is nothing more to say: ``ok`` and, if not, ``reason``."""

    ok: bool
    reason: Text = ""


MESSAGE_TYPES: dict[str, type[Message]] = {}
# per type, resolved once from the annotations: the fields a decoder must see (those whose
# default is built, like an empty array: a sender that leaves them out is broken, whereas a
# scalar default may be absent from an older sender or recording), the free-text fields, and the
# array fields with their marker type
_WIRE_REQUIRED: dict[type[Message], tuple[str, ...]] = {}
_TEXT_FIELDS: dict[type[Message], tuple[str, ...]] = {}
_ARRAY_FIELDS: dict[type[Message], tuple[tuple[str, _Rows], ...]] = {}
_CHOICES: dict[str, dict[str, tuple[str, ...]]] = {}  # tag -> field -> allowed values
for _cls in (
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
    MissionHeartbeat,
    LeaderClaim,
    ResetRequest,
    SimStats,
    Ack,
):
    _cls.TAG = str(_cls.__struct_config__.tag)
    MESSAGE_TYPES[_cls.TAG] = _cls
    _fields = msgspec.structs.fields(_cls)
    _WIRE_REQUIRED[_cls] = tuple(
        f.name for f in _fields if f.default_factory is not msgspec.NODEFAULT
    )
    _TEXT_FIELDS[_cls] = tuple(f.name for f in _fields if f.type in (Text, Source, Ident))
    _CHOICES[_cls.TAG] = {
        f.name: get_args(f.type) for f in _fields if getattr(f.type, "__origin__", None) is Literal
    }
    _ARRAY_FIELDS[_cls] = tuple(
        (f.name, spec) for f in _fields for spec in get_args(f.type) if isinstance(spec, _Rows)
    )
