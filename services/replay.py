"""Replay a recording into a fleet, or show it: ``carpush replay``.

:func:`replay` republishes the recorded wire bytes with their recorded spacing (optionally into
another fleet, :func:`retarget`); ``--plot`` draws the driven paths, ``--video``/``--viewer``
pose the recorded states in MuJoCo (``services.replay_view``).
"""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

import zenoh

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from services.recording import (
    RecordedMessage,
    recorded_trials,
    scenario_of,
)


def retarget(topic: str, old_fleet: str, new_fleet: str) -> str:
    """``topic`` moved from fleet ``old_fleet`` to ``new_fleet`` (data keys only)."""
    old_root = keys.fleet_root(old_fleet)
    if new_fleet == old_fleet or not (topic == old_root or topic.startswith(old_root + "/")):
        return topic
    return keys.fleet_root(new_fleet) + topic[len(old_root) :]


def replay(
    session: zenoh.Session,
    messages: list[RecordedMessage],
    old_fleet: str,
    new_fleet: str,
    rate: float,
    stop: threading.Event | None = None,
) -> int:
    """Republish the recorded msgpack messages in the order they were received, with their
    spacing divided by ``rate`` (``rate <= 0``: as fast as possible). Returns how many were
    published."""
    data = sorted((m for m in messages if m.encoding == "msgpack"), key=lambda m: m.said_ns)
    if not data:
        return 0
    publishers: dict[str, zenoh.Publisher] = {}
    t0_rec, t0_wall = data[0].said_ns, time.monotonic()
    sent = 0
    try:
        for m in data:
            if stop is not None and stop.is_set():
                break
            if rate > 0:
                due = t0_wall + (m.said_ns - t0_rec) * 1e-9 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            topic = retarget(m.topic, old_fleet, new_fleet)
            if topic not in publishers:
                publishers[topic] = session.declare_publisher(topic)
            publishers[topic].put(m.data)
            sent += 1
    finally:
        for pub in publishers.values():
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()
    return sent


def save_replay_figure(
    path: Path, metadata: dict[str, dict[str, str]], messages: list[RecordedMessage]
) -> None:
    """Driven object and car paths of each recorded trial (its own colour), the planned path,
    over the recorded scenario's arena."""
    from services.report import draw_figure

    trials = recorded_trials(messages)
    if not any(t.object_path for t in trials):
        raise CarpushError("the recording holds no object states to plot")
    meta = metadata.get("carpush", {})
    scenario = scenario_of(meta)
    name = meta.get("scenario") or (scenario.name if scenario is not None else "recorded run")
    draw_figure(scenario, trials, path, title=f"{name} (recording, fleet {meta.get('fleet', '?')})")
