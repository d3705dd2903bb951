"""Decoded twins of a fleet's wire messages that Foxglove can show (recordings, live view).

:class:`FoxgloveConverter` turns each msgpack sample of one fleet into messages on channels
with schemas Foxglove understands. Topics are fleet-relative, so one layout file
(``deploy/foxglove/carpush-layout.json``) fits every run:

- ``/car/<i>/state``, ``/car/<i>/cmd``, ``/car/<i>/reference``, ``/car/<i>/status``,
  ``/object/state``, ``/clock``, ``/mission/status``, ``/estop``, ...: the decoded message as
  JSON (encoding ``json``), schema ``carpush.<Type>`` (``jsonschema``, made from the message's
  dataclass fields), so Foxglove's plots work;
- ``/scene``: ``foxglove.SceneUpdate`` (protobuf, schema from foxglove-sdk) with the arena,
  obstacles, object, cars, the planned object path, the planned contacts and their force
  arrows (at the object's measured pose; 1 N = 0.1 m of arrow);
- ``/tf``: ``foxglove.FrameTransforms``, one transform ``world`` -> ``object`` and
  ``world`` -> ``car<i>`` per tick.

Log time (``log_time_ns``): the fleet's sim time, laid end to end over the trials of a run
(``t0_ns`` + offset of the trial + sim time ``t``, with 1 s between trials; a trial starts when
the simulator's clock goes back), so a lockstep run plays at sim speed in Foxglove. The recorder
logs the wire channels on the same timeline (their receipt time is their publish time). No zenoh
here: bytes in, bytes out.
"""

from __future__ import annotations

import json
import logging
import math
import time
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Union

import msgspec
import numpy as np

from carpush_common.config import Scenario
from carpush_common.errors import CarpushError, DecodeError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg

log = logging.getLogger("carpush.foxglove")
SCENE_TOPIC = "/scene"
TF_TOPIC = "/tf"
TRIAL_GAP_S = 1.0  # s of log time between the trials of a run
STATIC_EVERY_S = 1.0  # s of sim time between re-sends of the arena and the planned path
FORCE_SCALE = 0.1  # m of arrow per N
WORLD = "world"


@dataclass(frozen=True)
class Schema:
    name: str
    encoding: str  # "jsonschema" or "protobuf"
    data: bytes


@dataclass(frozen=True)
class Decoded:
    """One message on a decoded channel."""

    topic: str
    schema: Schema | None  # None: schemaless
    encoding: str  # message encoding: "json" or "protobuf"
    data: bytes
    log_time_ns: int


# ------------------------------------------------------------------------------------------------
# JSON schemas from the message types


def _json_type(hint: Any) -> dict[str, Any]:
    origin = typing.get_origin(hint)
    if origin is typing.Annotated:  # msgspec's constraints on a message field
        return _json_type(typing.get_args(hint)[0])
    if origin is typing.Literal:
        return {"enum": list(typing.get_args(hint))}
    if hint is float:
        return {"type": "number"}
    if hint is bool:
        return {"type": "boolean"}
    if hint is int:
        return {"type": "integer"}
    if hint is str:
        return {"type": "string"}
    if hint is bytes:
        return {"type": "string", "contentEncoding": "base16"}
    if origin in (Union, types.UnionType):
        return {"anyOf": [_json_type(a) for a in typing.get_args(hint)]}
    if hint is type(None):
        return {"type": "null"}
    if origin is tuple:
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        items = _json_type(args[0]) if args else {}
        return {"type": "array", "items": items}
    if origin is np.ndarray or hint is np.ndarray:
        # (K,) or (K, n) floats: JSON arrays of numbers or of rows of numbers
        return {
            "type": "array",
            "items": {
                "anyOf": [{"type": "number"}, {"type": "array", "items": {"type": "number"}}]
            },
        }
    return {}


def json_schema(cls: type[msg.Message]) -> dict[str, Any]:
    """A JSON schema (draft 2020-12) of ``cls``'s decoded JSON (its fields, plus ``type``),
    with each field's description taken from the class docstring."""
    props: dict[str, Any] = {"type": {"const": cls.__name__}}
    arrays = msg.array_field_names(cls)  # bytes on the wire, numpy arrays once decoded
    names = list(msg.field_names(cls))
    for f in msgspec.structs.fields(cls):
        props[f.name] = _json_type(np.ndarray if f.name in arrays else f.type)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"carpush.{cls.__name__}",
        "description": (cls.__doc__ or "").strip(),
        "type": "object",
        "properties": props,
        "required": ["type", *names],
    }


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, bytes):  # nonces and incarnations: hex text in JSON
        return v.hex()
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


def message_dict(m: msg.Message) -> dict[str, Any]:
    body = {name: _plain(getattr(m, name)) for name in msg.field_names(type(m))}
    body["type"] = type(m).__name__
    return body


def message_json(data: bytes) -> bytes:
    """The decoded wire message as JSON bytes (arrays as nested lists); raises DecodeError."""
    return json.dumps(message_dict(msg.decode_any(data))).encode()


_JSON_SCHEMAS: dict[type[msg.Message], Schema] = {}


def json_schema_of(cls: type[msg.Message]) -> Schema:
    if cls not in _JSON_SCHEMAS:
        _JSON_SCHEMAS[cls] = Schema(
            f"carpush.{cls.__name__}", "jsonschema", json.dumps(json_schema(cls)).encode()
        )
    return _JSON_SCHEMAS[cls]


def _foxglove_schema(cls: Any) -> Schema:
    s = cls.get_schema()
    return Schema(s.name, s.encoding, bytes(s.data))


# ------------------------------------------------------------------------------------------------
# the converter


class SimTimeline:
    """Maps sim time to log time: trials laid end to end, ``TRIAL_GAP_S`` apart."""

    def __init__(self, t0_ns: int) -> None:
        self.t0_ns = t0_ns
        self.offset = 0.0
        self.last_t = 0.0

    def sim_time(self, t: float) -> None:
        """The sim time of a new state or clock tick; a step back starts the next trial."""
        if t < self.last_t - 1e-6:
            self.offset += self.last_t + TRIAL_GAP_S
        self.last_t = t

    def ns(self, t: float | None = None) -> int:
        return self.t0_ns + round((self.offset + (self.last_t if t is None else t)) * 1e9)


def _quat(theta: float) -> Any:
    from foxglove.messages import Quaternion

    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _pose3(x: float, y: float, z: float, theta: float) -> Any:
    from foxglove.messages import Pose, Vector3

    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_quat(theta))


def _colour(r: float, g: float, b: float, a: float = 1.0) -> Any:
    from foxglove.messages import Color

    return Color(r=r, g=g, b=b, a=a)


def _stamp(ns: int) -> Any:
    from foxglove.messages import Timestamp

    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


class FoxgloveConverter:
    """Decoded channels for fleet ``fleet``; ``scenario`` (optional) adds the arena, obstacles,
    true object and car sizes and the planned contacts to the scene.

    Not thread-safe: feed it from one thread (the recorder's writer or the live view's)."""

    def __init__(self, fleet: str, scenario: Scenario | None, t0_ns: int) -> None:
        self.fleet = fleet
        self.root = keys.fleet_root(fleet)
        self.scenario = scenario
        self.timeline = SimTimeline(t0_ns)
        self.counts = {"undecodable": 0, "convert_errors": 0}
        self._cars: dict[int, msg.CarState] = {}
        self._planned = np.zeros((0, 3))
        self._segment = -1
        self._contacts: list[Any] | None = None  # plan segments' contacts, made on first use
        self._static_sent_at: float | None = None
        from foxglove.messages import FrameTransforms, SceneUpdate

        self._scene_schema = _foxglove_schema(SceneUpdate)
        self._tf_schema = _foxglove_schema(FrameTransforms)

    def convert_counted(self, key: str, data: bytes) -> list[Decoded]:
        """:meth:`convert` that never raises: a malformed sample counts in
        ``counts["undecodable"]``, any other failure (a bug) in ``counts["convert_errors"]``,
        logged with its traceback the first time, so that the recording or view goes on."""
        try:
            return self.convert(key, data)
        except DecodeError:
            self.counts["undecodable"] += 1
        except Exception:
            self.counts["convert_errors"] += 1
            if self.counts["convert_errors"] == 1:
                log.exception("cannot decode %s for Foxglove; later errors are counted", key)
        return []

    def topic(self, key: str) -> str | None:
        """The decoded channel of wire key ``key`` ("/car/0/state"); None if not this fleet's."""
        if not key.startswith(self.root + "/"):
            return None
        return key[len(self.root) :]

    def convert(self, key: str, data: bytes) -> list[Decoded]:
        """The decoded messages for one wire sample; raises DecodeError for a malformed one."""
        topic = self.topic(key)
        if topic is None:
            return []
        m = msg.decode_any(data)
        out: list[Decoded] = []
        if isinstance(m, msg.ObjectState | msg.CarState | msg.ClockTick):
            self.timeline.sim_time(m.t)  # the simulator's own clock: a step back is a reset
        if isinstance(m, msg.CarState):
            self._cars[m.car] = m
        elif isinstance(m, msg.MissionStatus):
            if len(m.planned_path):
                self._planned = np.asarray(m.planned_path)
                self._static_sent_at = None  # new plan: re-send the static scene now
            self._segment = m.segment
        t = getattr(m, "t", None)
        log_ns = self.timeline.ns(float(t) if isinstance(t, float | int) else None)
        out.append(
            Decoded(
                topic,
                json_schema_of(type(m)),
                "json",
                json.dumps(message_dict(m)).encode(),
                log_ns,
            )
        )
        if isinstance(m, msg.ObjectState):
            out += self._scene(m, log_ns)
        return out

    # -------------------------------------------------------------------------------------------

    def _plan_contacts(self) -> list[Any]:
        if self._contacts is None:
            self._contacts = []
            if self.scenario is not None:
                from carpush_common.planning.pipeline import make_plan

                try:
                    plan = make_plan(self.scenario)
                    self._contacts = [seg.contacts for seg in plan.segments]
                except CarpushError:
                    pass
        return self._contacts

    def _scene(self, obj: msg.ObjectState, log_ns: int) -> list[Decoded]:
        """The scene (the static entities every STATIC_EVERY_S s of sim time, the object, the
        cars, the planned contact forces) and the frame transforms at ``obj``'s time."""
        from foxglove.messages import FrameTransforms, SceneUpdate

        stamp = _stamp(log_ns)
        entities = []
        if (
            self._static_sent_at is None
            or obj.t - self._static_sent_at >= STATIC_EVERY_S
            or (obj.t < self._static_sent_at)
        ):
            self._static_sent_at = obj.t
            entities += self._static_entities(stamp)
        entities.append(self._object_entity(obj, stamp))
        entities.append(self._cars_entity(stamp))
        entities.append(self._forces_entity(obj, stamp))
        scene = SceneUpdate(entities=entities)
        return [
            Decoded(SCENE_TOPIC, self._scene_schema, "protobuf", scene.encode(), log_ns),
            Decoded(
                TF_TOPIC,
                self._tf_schema,
                "protobuf",
                FrameTransforms(transforms=self._transforms(obj, stamp)).encode(),
                log_ns,
            ),
        ]

    def _object_entity(self, obj: msg.ObjectState, stamp: Any) -> Any:
        """The object's box at its measured pose (world frame, resting on the floor)."""
        from foxglove.messages import CubePrimitive, SceneEntity, Vector3

        sc = self.scenario
        size = sc.object.size if sc is not None else (0.1, 0.8, 0.1)
        x, y, th = obj.pose
        return SceneEntity(
            timestamp=stamp,
            frame_id=WORLD,
            id="object",
            cubes=[
                CubePrimitive(
                    pose=_pose3(x, y, size[2] / 2, th),
                    size=Vector3(x=size[0], y=size[1], z=size[2]),
                    color=_colour(0.85, 0.55, 0.2),
                )
            ],
        )

    def _cars_entity(self, stamp: Any) -> Any:
        """Each car's chassis box (bumper included), placed from its rear-axle pose."""
        from foxglove.messages import CubePrimitive, SceneEntity, Vector3

        sc = self.scenario
        car_cubes = []
        car = sc.robots.car if sc is not None else None
        length = (car.chassis_rear + car.bumper_front) if car is not None else 0.44
        width = car.chassis_width if car is not None else 0.265
        back = car.chassis_rear if car is not None else 0.078
        for i, cs in sorted(self._cars.items()):
            cx, cy, cth = cs.pose
            mid = length / 2 - back  # the box's centre ahead of the rear axle
            car_cubes.append(
                CubePrimitive(
                    pose=_pose3(cx + mid * math.cos(cth), cy + mid * math.sin(cth), 0.06, cth),
                    size=Vector3(x=length, y=width, z=0.12),
                    color=_colour(*_CAR_RGB[i % len(_CAR_RGB)]),
                )
            )
        return SceneEntity(timestamp=stamp, frame_id=WORLD, id="cars", cubes=car_cubes)

    def _forces_entity(self, obj: msg.ObjectState, stamp: Any) -> Any:
        """The current segment's planned contact forces as arrows ending at their contact
        points (FORCE_SCALE m per N), on the object at its measured pose."""
        from foxglove.messages import ArrowPrimitive, SceneEntity

        x, y, th = obj.pose
        arrows = []
        contacts = self._plan_contacts()
        if 0 <= self._segment < len(contacts):
            c, s = math.cos(th), math.sin(th)
            for contact in contacts[self._segment]:
                px, py = contact.point
                nx, ny = contact.normal
                fx = nx * contact.f_normal - ny * contact.f_tangent
                fy = ny * contact.f_normal + nx * contact.f_tangent
                f = math.hypot(fx, fy)
                if f <= 1e-9:
                    continue
                wx, wy = x + c * px - s * py, y + s * px + c * py
                heading = th + math.atan2(fy, fx)
                length_m = FORCE_SCALE * f
                tail = (wx - length_m * math.cos(heading), wy - length_m * math.sin(heading))
                arrows.append(
                    ArrowPrimitive(
                        pose=_pose3(tail[0], tail[1], 0.1, heading),
                        shaft_length=0.8 * length_m,
                        shaft_diameter=0.015,
                        head_length=0.2 * length_m,
                        head_diameter=0.04,
                        color=_colour(0.85, 0.1, 0.1),
                    )
                )
        return SceneEntity(timestamp=stamp, frame_id=WORLD, id="forces", arrows=arrows)

    def _transforms(self, obj: msg.ObjectState, stamp: Any) -> list[Any]:
        """The object's and each car's frame in the world frame."""
        from foxglove.messages import FrameTransform, Vector3

        x, y, th = obj.pose
        transforms = [
            FrameTransform(
                timestamp=stamp,
                parent_frame_id=WORLD,
                child_frame_id="object",
                translation=Vector3(x=x, y=y, z=0.0),
                rotation=_quat(th),
            )
        ]
        for i, cs in sorted(self._cars.items()):
            transforms.append(
                FrameTransform(
                    timestamp=stamp,
                    parent_frame_id=WORLD,
                    child_frame_id=f"car{i}",
                    translation=Vector3(x=cs.pose[0], y=cs.pose[1], z=0.0),
                    rotation=_quat(cs.pose[2]),
                )
            )
        return transforms

    def _static_entities(self, stamp: Any) -> list[Any]:
        from foxglove.messages import (
            CubePrimitive,
            CylinderPrimitive,
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            SceneEntity,
            Vector3,
        )

        entities = []
        sc = self.scenario
        if sc is not None:
            xmin, ymin, xmax, ymax = sc.bounds
            border = [(xmin, ymin), (xmax, ymin), (xmax, ymax), (xmin, ymax), (xmin, ymin)]
            cubes, cylinders = [], []
            for o in sc.obstacles:
                if o.kind == "circle":
                    cylinders.append(
                        CylinderPrimitive(
                            pose=_pose3(o.center[0], o.center[1], 0.15, 0.0),
                            size=Vector3(x=2 * o.radius, y=2 * o.radius, z=0.3),
                            bottom_scale=1.0,
                            top_scale=1.0,
                            color=_colour(0.5, 0.5, 0.5),
                        )
                    )
                else:
                    cubes.append(
                        CubePrimitive(
                            pose=_pose3(o.center[0], o.center[1], 0.15, o.yaw),
                            size=Vector3(x=o.size[0], y=o.size[1], z=0.3),
                            color=_colour(0.5, 0.5, 0.5),
                        )
                    )
            gx, gy, gth = sc.object.goal
            size = sc.object.size
            entities.append(
                SceneEntity(
                    timestamp=stamp,
                    frame_id=WORLD,
                    id="arena",
                    lines=[
                        LinePrimitive(
                            type=LinePrimitiveLineType.LineStrip,
                            thickness=0.02,
                            points=[Point3(x=px, y=py, z=0.0) for px, py in border],
                            color=_colour(0.1, 0.1, 0.1),
                        )
                    ],
                    cubes=[
                        *cubes,
                        CubePrimitive(
                            pose=_pose3(gx, gy, 0.005, gth),
                            size=Vector3(x=size[0], y=size[1], z=0.01),
                            color=_colour(0.2, 0.7, 0.2, 0.6),
                        ),
                    ],
                    cylinders=cylinders,
                )
            )
        if len(self._planned) >= 2:
            entities.append(
                SceneEntity(
                    timestamp=stamp,
                    frame_id=WORLD,
                    id="planned_path",
                    lines=[
                        LinePrimitive(
                            type=LinePrimitiveLineType.LineStrip,
                            thickness=0.015,
                            points=[
                                Point3(x=float(p[0]), y=float(p[1]), z=0.01) for p in self._planned
                            ],
                            color=_colour(0.0, 0.0, 0.0, 0.8),
                        )
                    ],
                )
            )
        return entities


_CAR_RGB = ((0.12, 0.47, 0.71), (0.17, 0.63, 0.17), (0.58, 0.40, 0.74), (1.0, 0.5, 0.05))


def decode_scene(schema: Schema, data: bytes) -> Mapping[str, Any]:
    """A SceneUpdate (or any protobuf message of a recorded schema) as a dict, decoded with
    protobuf from the schema's own FileDescriptorSet (for tests and tools)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    try:
        return json_format.MessageToDict(cls.FromString(data))
    except Exception as err:  # protobuf's DecodeError and friends
        raise DecodeError(f"{schema.name}: {err}") from None


NOTHING_ARRIVED_WARNING_S = 5.0  # s without a single sample before the watch tools warn


def watch_fleet_traffic(
    stop: Any, duration: float, received: Callable[[], int], tool: str, fleet: str
) -> None:
    """Wait until ``stop`` (a ``threading.Event``) is set or ``duration`` s passed (0: no
    limit), warning once on the log when ``received()`` is still 0 after
    :data:`NOTHING_ARRIVED_WARNING_S`: a wrong fleet name or missing credentials are silent."""
    start = time.monotonic()
    warned = False
    while not stop.is_set():
        elapsed = time.monotonic() - start
        if not warned and elapsed >= NOTHING_ARRIVED_WARNING_S and received() == 0:
            warned = True
            log.warning(
                "%s: nothing from fleet %r in %.0f s: is the fleet running, is --fleet its name "
                "(carpush run prints it), and are --credentials or --config those of the fleet?",
                tool,
                fleet,
                NOTHING_ARRIVED_WARNING_S,
            )
        if duration > 0 and elapsed >= duration:
            return
        stop.wait(min(0.1, duration - elapsed) if duration > 0 else 0.1)
