"""Recordings survive a crash: SIGKILL `carpush record` (and, slow, `carpush run`) mid-recording;
everything up to the last second before the kill is readable, `carpush replay --info` reads the
file, and `carpush recover` completes it. Real processes, real zenoh on 127.0.0.1."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from services import transport
from services.recording import load_recording
from tests.support import carpush

ROOT = Path(__file__).resolve().parents[2]
CASE1 = ROOT / "scenarios" / "case1.toml"


def _wire_times(path: Path, topic: str) -> list[int]:
    try:
        rec = load_recording(path)
    except Exception:  # not even a header yet
        return []
    return [m.log_time_ns for m in rec.messages if m.topic == topic and m.encoding == "msgpack"]


def _check_recoverable(path: Path, topic: str, killed_ns: int) -> None:
    rec = load_recording(path)
    assert rec.truncated
    times = [m.log_time_ns for m in rec.messages if m.topic == topic and m.encoding == "msgpack"]
    assert times, "nothing readable"
    lost = (killed_ns - max(times)) * 1e-9
    assert lost < 1.0, f"the last {lost:.2f} s before the kill were lost"
    info = carpush("replay", str(path), "--info")
    assert info.returncode == 0, info.stderr
    assert "truncated" in info.stdout and topic in info.stdout
    fixed = path.with_name("fixed.mcap")
    rec_proc = carpush("recover", str(path), "--out", str(fixed))
    assert rec_proc.returncode == 0, rec_proc.stderr
    with fixed.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # complete: summary and footer
        n = sum(1 for _ in reader.iter_messages())
    assert n == len(rec.messages)
    again = load_recording(fixed)
    assert not again.truncated and again.schemas.get("/scene") == rec.schemas.get("/scene")


@pytest.mark.slow
def test_sigkill_of_carpush_record_keeps_all_but_the_last_second(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    path = tmp_path / "rec.mcap"
    fleet = f"crash{os.getpid()}"
    topic = keys.object_state(fleet)
    with zenoh.open(transport.build_config(listen=[endpoint])) as session:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.cli",
                "record",
                "--fleet",
                fleet,
                "--connect",
                endpoint,
                "--scenario",
                str(CASE1),
                "--out",
                str(path),
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        try:
            pub = session.declare_publisher(topic)
            tick = 0
            seen_at: float | None = None
            deadline = time.monotonic() + 60
            # publish 100 Hz until the recording has held our states for 2 s
            while seen_at is None or time.monotonic() < seen_at + 2.0:
                state = msg.ObjectState(
                    tick=tick, t=0.01 * tick, pose=(0.001 * tick, 0.0, 0.0), twist=(0.1, 0, 0)
                )
                pub.put(state.encode())
                tick += 1
                time.sleep(0.01)
                if seen_at is None and tick % 20 == 0 and _wire_times(path, topic):
                    seen_at = time.monotonic()
                assert time.monotonic() < deadline, "the recording never held a state"
            killed_ns = time.time_ns()
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
    _check_recoverable(path, topic, killed_ns)
    # the decoded channels were flushed too
    rec = load_recording(path)
    assert any(m.topic == "/scene" for m in rec.messages)


@pytest.mark.slow
def test_sigkill_of_carpush_run_keeps_its_recording(tmp_path: Path) -> None:
    """An observer beside the launcher notes when it saw each object state; after the kill the
    file holds every state the observer saw more than a second before it."""
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "run", str(CASE1), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
        start_new_session=True,
    )
    assert proc.stdout is not None
    seen: list[tuple[int, int]] = []  # (receipt time ns, tick) of each object state
    try:
        fleet = hub = creds = None
        deadline = time.monotonic() + 120
        for line in proc.stdout:
            # the run's hint: `carpush record --fleet F --connect HUB --credentials FILE ...`
            m = re.search(r"--fleet (run\d+j0) --connect (\S+) --credentials (\S+)", line)
            if m:
                fleet, hub, creds = m.group(1), m.group(2), Path(m.group(3))
                break
            assert time.monotonic() < deadline, "no fleet name"
        assert fleet is not None and hub is not None and creds is not None
        cfg = transport.build_config("peer", [hub], [], None, creds)
        with zenoh.open(cfg) as observer:
            observer.declare_subscriber(
                keys.object_state(fleet),
                lambda s: seen.append(
                    (time.time_ns(), msg.ObjectState.decode(s.payload.to_bytes()).tick)
                ),
            )
            for line in proc.stdout:
                if "pushing" in line:
                    break
                assert time.monotonic() < deadline, "no push started"
            # mid-push, until the observer has seen two seconds of states
            while not seen or (seen[-1][0] - seen[0][0]) < 2e9:
                assert time.monotonic() < deadline + 60, "no states"
                time.sleep(0.05)
            killed_ns = time.time_ns()
            proc.kill()  # the launcher, which records, only: its services see it go and stop
            proc.wait(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    path = out / "run.mcap"
    rec = load_recording(path)
    assert rec.truncated
    recorded = {
        msg.ObjectState.decode(m.data).tick
        for m in rec.messages
        if m.topic == keys.object_state(fleet) and m.encoding == "msgpack"
    }
    due = {tick for t, tick in seen if t < killed_ns - 1_000_000_000}
    assert due, "the observer saw nothing a second before the kill"
    assert due <= recorded, f"lost {len(due - recorded)} of {len(due)} states seen before"
    info = carpush("replay", str(path), "--info")
    assert info.returncode == 0 and "truncated" in info.stdout, info.stderr
    fixed = tmp_path / "fixed.mcap"
    assert carpush("recover", str(path), "--out", str(fixed)).returncode == 0
    assert not load_recording(fixed).truncated


def test_a_file_cut_anywhere_reads_up_to_its_last_flushed_chunk(tmp_path: Path) -> None:
    """In process: the writer's flushed bytes, cut at any point (what a kill leaves), read back
    as the messages of every whole chunk before the cut, in order."""
    from services.recording import FLUSH_EVERY_S, McapRecorder

    path = tmp_path / "live.mcap"
    rec = McapRecorder(path, {"fleet": "cut"})
    sizes: list[tuple[int, int]] = []  # (file size, messages put before it) after each flush
    for k in range(3):
        for i in range(50):
            rec.put("carpush/cut/clock", "msgpack", bytes([k, i]), log_time_ns=(k * 50 + i) + 1)
        deadline = time.monotonic() + 20 * FLUSH_EVERY_S
        while rec.counts["messages"] < (k + 1) * 50:
            assert time.monotonic() < deadline, "not written"
            time.sleep(0.005)
        flushes = rec.counts["flushes"]
        while rec.counts["flushes"] < flushes + 1:  # the writer flushes on its own, twice a second
            assert time.monotonic() < deadline, "no flush"
            time.sleep(0.005)
        sizes.append((path.stat().st_size, (k + 1) * 50))
    data = path.read_bytes()
    rec.close()
    for size, n in sizes:
        for cut in (size, size + 7):
            part = tmp_path / f"cut{cut}.mcap"
            part.write_bytes(data[:cut])
            got = load_recording(part)
            assert got.truncated
            assert [m.data for m in got.messages] == [bytes([j // 50, j % 50]) for j in range(n)]


def test_a_failing_decoded_channel_never_stops_the_wire_recording(tmp_path: Path) -> None:
    from services.foxglove_channels import Decoded, FoxgloveConverter
    from services.recording import McapRecorder

    class Broken(FoxgloveConverter):
        def convert(self, key: str, data: bytes) -> list[Decoded]:
            raise RuntimeError("a bug in the Foxglove conversion")

    path = tmp_path / "wire.mcap"
    converter = Broken("b", None, 0)
    rec = McapRecorder(path, {"fleet": "b"}, foxglove=converter)
    state = msg.ObjectState(tick=1, t=0.05, pose=(0.0, 0.0, 0.0), twist=(0.0, 0.0, 0.0))
    for _ in range(5):
        rec.put(keys.object_state("b"), "msgpack", state.encode())
    rec.put(keys.object_state("b"), "msgpack", b"\xc1 not msgpack")
    rec.close()
    assert converter.counts == {"undecodable": 0, "convert_errors": 6}
    got = load_recording(path)
    assert [m.topic for m in got.messages] == [keys.object_state("b")] * 6
