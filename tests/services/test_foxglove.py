"""Decoded channels Foxglove can show: in recordings (decoded with the schema library), in the
live WebSocket view, and the replay video rebuilt from recorded states."""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, cast

import jsonschema
import numpy as np
import pytest
import zenoh

from carpush_common.config import load_scenario
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.planning.pipeline import make_plan
from services.foxglove_channels import (
    TRIAL_GAP_S,
    Decoded,
    FoxgloveConverter,
    Schema,
    decode_scene,
)
from services.recorder import record_fleet
from services.recording import load_recording
from tests.support import open_hub, open_peer, wait_routed, wait_until

ROOT = Path(__file__).resolve().parents[2]
CASE1 = ROOT / "scenarios" / "case1.toml"
SCENARIO = load_scenario(CASE1)
PLAN = make_plan(SCENARIO)


def trial_messages(fleet: str, steps: int, x0: float = 0.0) -> Iterator[tuple[str, bytes]]:
    """What a sim and coordinator say in a short push, in their order: per tick both cars'
    states and then the object's; after the first tick (the reset's), the accepted mission's
    status with the planned path."""
    path = np.array([[x, 0.0, 0.0] for x in np.linspace(0.0, 4.0, 41)])
    for k in range(steps):
        t, x = 0.05 * k, x0 + 0.015 * k
        for i, y in enumerate((-0.25, 0.25)):
            yield (
                keys.car_state(fleet, i),
                msg.CarState(
                    car=i, tick=k, t=t, pose=(x - 0.5, y, 0.0), speed=0.3, steer=0.0
                ).encode(),
            )
        yield (
            keys.object_state(fleet),
            msg.ObjectState(tick=k, t=t, pose=(x, 0.0, 0.0), twist=(0.3, 0.0, 0.0)).encode(),
        )
        if k == 0:
            yield (
                keys.mission_status(fleet),
                msg.MissionStatus(
                    mission="trial-3",
                    state="pushing",
                    reason="",
                    segment=0,
                    n_segments=1,
                    tick=0,
                    t=0.0,
                    object_pose=(x0, 0.0, 0.0),
                    planned_path=path,
                ).encode(),
            )


def schema_of(d: Decoded) -> Schema:
    """The schema a converted message was recorded with (every one has one)."""
    assert d.schema is not None
    return d.schema


def _frames(reader: object) -> Iterable[Any]:
    """The frames of an imageio reader (it iterates them; its annotations say otherwise)."""
    return cast(Iterable[Any], reader)


def test_scene_and_transforms_decode_with_their_schemas_and_json_fits_its_schema() -> None:
    conv = FoxgloveConverter("fx", SCENARIO, t0_ns=10**18)
    out = [d for key, data in trial_messages("fx", 3) for d in conv.convert(key, data)]
    scenes = [d for d in out if d.topic == "/scene"]
    assert len(scenes) == 3 and schema_of(scenes[0]).name == "foxglove.SceneUpdate"
    first = decode_scene(schema_of(scenes[1]), scenes[1].data)  # after the status with the plan
    ids = {e["id"] for e in first["entities"]}
    assert {"arena", "planned_path", "object", "cars", "forces"} <= ids
    ents = {e["id"]: e for e in first["entities"]}
    assert len(ents["cars"]["cubes"]) == 2
    assert len(ents["planned_path"]["lines"][0]["points"]) == 41
    # one force arrow per planned contact of segment 0, pointing along +x like the push
    contacts = PLAN.segments[0].contacts
    arrows = ents["forces"]["arrows"]
    assert len(arrows) == len(contacts)
    assert all(abs(a["pose"]["orientation"].get("z", 0.0)) < 0.05 for a in arrows)
    tf_msg = next(d for d in out if d.topic == "/tf")
    tf = decode_scene(schema_of(tf_msg), tf_msg.data)
    assert {t["childFrameId"] for t in tf["transforms"]} == {"object", "car0", "car1"}
    # the JSON twins validate against the JSON schema recorded with them
    for d in out:
        if d.encoding == "json":
            jsonschema.validate(json.loads(d.data), json.loads(schema_of(d).data))
    states = [json.loads(d.data) for d in out if d.topic == "/car/1/state"]
    assert [s["tick"] for s in states] == [0, 1, 2] and states[0]["pose"][1] == pytest.approx(0.25)


def test_log_time_is_sim_time_with_trials_laid_end_to_end() -> None:
    t0 = 10**18
    conv = FoxgloveConverter("fx", None, t0_ns=t0)
    times = []
    for trial in range(2):
        for key, data in trial_messages("fx", 5, x0=float(trial)):
            times += [d.log_time_ns for d in conv.convert(key, data) if d.topic == "/object/state"]
    first, second = times[:5], times[5:]
    assert first == [t0 + round(0.05e9 * k) for k in range(5)]
    gap = (second[0] - first[-1]) * 1e-9
    assert gap == pytest.approx(TRIAL_GAP_S)
    assert times == sorted(times)


def _record(path: Path, fleet: str, trials: int, steps: int = 20) -> None:
    hub, endpoint = open_hub()
    peer = open_peer(endpoint)
    try:
        meta = {"scenario": "case1", "scenario_toml": CASE1.read_text()}
        with record_fleet(hub, fleet, path, meta) as rec:
            wait_routed(hub, peer)  # the recorder's subscription is known to the peer
            pubs: dict[str, zenoh.Publisher] = {}
            n = 0
            for trial in range(trials):
                for key, data in trial_messages(fleet, steps, x0=0.3 * trial):
                    pubs.setdefault(key, peer.declare_publisher(key)).put(data)
                    n += 1
            # every sample written with its decodings (a sample gives several decoded messages)
            wait_until(lambda: rec.counts["samples"] >= n)
    finally:
        peer.close()
        hub.close()


def test_a_recording_carries_a_scene_channel_that_decodes(tmp_path: Path) -> None:
    path = tmp_path / "fox.mcap"
    _record(path, "foxrec", trials=1)
    rec = load_recording(path)
    assert not rec.truncated
    scenes = [m for m in rec.messages if m.topic == "/scene"]
    assert len(scenes) == 20
    schema = rec.schemas["/scene"]
    assert schema is not None and schema.encoding == "protobuf"
    last = decode_scene(schema, scenes[-1].data)
    obj = next(e for e in last["entities"] if e["id"] == "object")
    assert obj["cubes"][0]["pose"]["position"]["x"] == pytest.approx(0.015 * 19)
    # the wire bytes are there too, on their own channels
    assert sum(m.topic == keys.object_state("foxrec") for m in rec.messages) == 20


def test_an_independent_mcap_reader_sees_one_timeline(tmp_path: Path) -> None:
    """pybag's own MCAP parser (not the mcap package ours uses) reads every channel, and the
    wire channels log on the decoded channels' sim timeline, their receipt as publish time."""
    from pybag.mcap.record_reader import McapRecordReaderFactory

    path = tmp_path / "fox.mcap"
    _record(path, "onetime", trials=2)
    ours = load_recording(path)
    reader = McapRecordReaderFactory.from_file(path)
    try:
        channels = {c.id: c for c in reader.get_channels().values()}
        theirs = list(reader.get_messages(list(channels), None, None, in_log_time_order=True))
    finally:
        reader.close()
    count: dict[str, int] = {}
    for m in theirs:
        count[channels[m.channel_id].topic] = count.get(channels[m.channel_id].topic, 0) + 1
    mine: dict[str, int] = {}
    for rm in ours.messages:
        mine[rm.topic] = mine.get(rm.topic, 0) + 1
    assert count == mine and len(theirs) == len(ours.messages)
    wire = keys.object_state("onetime")
    by_topic = lambda topic: [m for m in theirs if channels[m.channel_id].topic == topic]  # noqa: E731
    wire_times = [m.log_time for m in by_topic(wire)]
    decoded_times = [m.log_time for m in by_topic("/object/state")]
    assert wire_times == decoded_times  # one timeline: each state logged at its sim time
    t0 = decoded_times[0]
    assert (decoded_times[-1] - t0) * 1e-9 > TRIAL_GAP_S  # two trials laid end to end
    assert all(m.publish_time > 0 for m in by_topic(wire))  # the receipt is kept
    assert [m.received_ns for m in ours.messages if m.topic == wire] == [
        m.publish_time for m in by_topic(wire)
    ]


@pytest.mark.e2e  # seconds on 2 cores: recording and rendering a video (docs/testing.md)
def test_replay_video_rebuilds_the_recorded_states(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import imageio.v2 as imageio

    from services.cli.replay import main as replay_main

    path = tmp_path / "two.mcap"
    _record(path, "foxvid", trials=2, steps=8)
    video = tmp_path / "replay.mp4"
    assert replay_main([str(path), "--video", str(video)]) == 0
    # a comprehension, not list(): list() asks the reader for its length, which is inf
    frames = [f for f in _frames(imageio.get_reader(video))]
    assert len(frames) == 16  # every recorded object state of both trials, nothing simulated
    assert frames[0].std() > 5  # a picture, not a blank frame
    assert not np.array_equal(frames[0], frames[7])  # the object moved
    assert replay_main([str(path), "--video", str(tmp_path / "one.mp4"), "--trial", "1"]) == 0
    assert sum(1 for _ in _frames(imageio.get_reader(tmp_path / "one.mp4"))) == 8
    # the viewer needs a display: without one, a clear error rather than a crash
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert replay_main([str(path), "--viewer"]) == 1
    err = capsys.readouterr().err
    assert "no display" in err and "--video out.mp4" in err and "SimRenderer" not in err


def test_live_view_serves_the_scene_over_websocket() -> None:
    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    from services.foxglove_view import serve_fleet

    hub, endpoint = open_hub()
    peer = open_peer(endpoint)
    try:
        with (
            serve_fleet(hub, "foxlive", 0, SCENARIO) as view,
            connect(
                f"ws://127.0.0.1:{view.port}", subprotocols=[Subprotocol("foxglove.sdk.v1")]
            ) as ws,
        ):
            pubs: dict[str, zenoh.Publisher] = {}
            channels: dict[str, dict[str, object]] = {}
            binary: list[bytes] = []
            deadline = time.monotonic() + 20
            subscribed_at = -1.0
            subscriptions = 0
            while not binary:
                assert time.monotonic() < deadline, f"no scene message ({sorted(channels)})"
                for key, data in trial_messages("foxlive", 2):
                    pubs.setdefault(key, peer.declare_publisher(key)).put(data)
                if "/scene" in channels and time.monotonic() > subscribed_at + 1.0:
                    # again after a second: a subscription racing the advertisement is lost
                    subscriptions += 1
                    sub = {"id": subscriptions, "channelId": channels["/scene"]["id"]}
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
                    subscribed_at = time.monotonic()
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    for c in json.loads(frame).get("channels", []):
                        channels[c["topic"]] = c
                elif frame[0] == 1:  # message data
                    binary.append(frame)
            assert channels["/scene"]["schemaName"] == "foxglove.SceneUpdate"
            assert channels["/object/state"]["schemaName"] == "carpush.ObjectState"
    finally:
        peer.close()
        hub.close()


# The Foxglove app's layout file ("Export layout" / "Import layout"), as far as carpush uses it.
LAYOUT_FILE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["configById", "layout", "globalVariables", "userNodes", "playbackConfig"],
    "properties": {
        "configById": {
            "type": "object",
            "propertyNames": {"pattern": "^(3D|Plot|StateTransitions|RawMessages)![A-Za-z0-9]+$"},
            "additionalProperties": {"type": "object"},
        },
        "layout": {"$ref": "#/$defs/tree"},
        "globalVariables": {"type": "object"},
        "userNodes": {"type": "object"},
        "playbackConfig": {
            "type": "object",
            "required": ["speed"],
            "properties": {"speed": {"type": "number"}},
        },
    },
    "$defs": {
        "tree": {
            "oneOf": [
                {"type": "string"},
                {
                    "type": "object",
                    "required": ["first", "second", "direction"],
                    "properties": {
                        "first": {"$ref": "#/$defs/tree"},
                        "second": {"$ref": "#/$defs/tree"},
                        "direction": {"enum": ["row", "column"]},
                        "splitPercentage": {"type": "number", "minimum": 0, "maximum": 100},
                    },
                },
            ]
        }
    },
}


def _topic_types(cars: int) -> dict[str, type[msg.Message]]:
    """Every decoded channel of a fleet of ``cars`` cars and its message type, read off the
    fleet's table (one channel per put key, ``/<key>``)."""
    from carpush_common.fleet import topology

    types: dict[str, type[msg.Message]] = {}
    for flow in topology.FLOWS:
        if flow.query:
            continue
        for i in range(cars) if flow.per_car else (0,):
            types[f"/{flow.key.replace(topology.CAR, str(i))}"] = getattr(msg, flow.message)
    return types


@pytest.mark.parametrize("cars", [1, 2, 4])
def test_the_layout_is_in_the_apps_format_and_plots_every_car(cars: int) -> None:
    from services.foxglove_channels import json_schema
    from services.foxglove_layout import layout, panel_ids

    lay = layout(cars)
    jsonschema.validate(lay, LAYOUT_FILE_SCHEMA)
    assert sorted(panel_ids(lay["layout"])) == sorted(lay["configById"])  # no orphan, no gap
    values = [p["value"] for cfg in lay["configById"].values() for p in cfg.get("paths", [])] + [
        cfg["topicPath"] for cfg in lay["configById"].values() if "topicPath" in cfg
    ]
    types = _topic_types(cars)
    for value in values:
        topic, _, field = value.partition(".")
        assert topic in types, value
        if field:
            name = field.split("[", 1)[0]
            assert name in json_schema(types[topic])["properties"], value
    for i in range(cars):  # every car's speed, command and tracking error is plotted
        for path in (
            f"/car/{i}/state.speed",
            f"/car/{i}/cmd.speed",
            f"/car/{i}/status.tracking_error_m",
        ):
            assert path in values, path


def test_the_shipped_layout_is_current() -> None:
    from services.foxglove_layout import layout

    shipped = ROOT / "deploy" / "foxglove" / "carpush-layout.json"
    assert json.loads(shipped.read_text()) == layout(4), "run deploy/foxglove/make_layout.py"


def test_every_message_type_becomes_json_that_its_schema_accepts() -> None:
    """Each example message (tests/fleet/test_messages.py: every type, nonces and arrays included)
    decodes to JSON for Foxglove, and that JSON validates against the type's JSON schema."""
    from services.foxglove_channels import json_schema, message_json
    from tests.fleet.test_messages import _examples

    for m in _examples():
        doc = json.loads(message_json(m.encode()))
        jsonschema.validate(doc, json_schema(type(m)))
        assert doc["type"] == type(m).__name__
    claim = json.loads(
        message_json(msg.LeaderClaim(epoch=b"\x07" * 8, leading=True, lease=4).encode())
    )
    assert claim["epoch"] == "07" * 8  # bytes as hex text
