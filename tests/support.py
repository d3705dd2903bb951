"""Helpers shared by the tests (one of each; tests/conftest.py holds the fixtures built on them).

- :func:`wait_until`: poll a condition with a deadline (never a fixed sleep);
- :func:`hub_endpoint`, :func:`open_hub`, :func:`open_peer`: real zenoh sessions on 127.0.0.1
  (multicast off: ``services.transport.build_config``);
- :func:`start_service`, :func:`stop_process`: a service as a subprocess, logging to a file.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import zenoh

from services import transport

ROOT = Path(__file__).resolve().parents[1]


def wait_until(
    predicate: Callable[[], object],
    timeout: float = 10.0,
    what: str | Callable[[], object] = "",
    step: float = 0.01,
) -> float:
    """Poll ``predicate`` every ``step`` s until it is truthy; the ``time.monotonic()`` it was.

    Raises AssertionError after ``timeout`` s, naming ``what``: the condition in words, or a
    callable giving them at that moment (a log's content). The predicate is tried once more at
    the deadline, so a slow machine never fails a condition that came true while it slept."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return time.monotonic()
        if time.monotonic() > deadline:
            if predicate():
                return time.monotonic()
            said = what() if callable(what) else what
            raise AssertionError(f"timed out after {timeout} s waiting for {said or predicate}")
        time.sleep(step)


def hub_endpoint() -> str:
    """``tcp/127.0.0.1:PORT`` on a currently free port."""
    return f"tcp/127.0.0.1:{transport.free_tcp_port()}"


def open_hub(endpoint: str | None = None) -> tuple[zenoh.Session, str]:
    """A zenoh peer session listening on ``endpoint`` (a free port when None), and the endpoint."""
    endpoint = endpoint or hub_endpoint()
    return zenoh.open(transport.build_config(listen=[endpoint])), endpoint


def open_peer(endpoint: str) -> zenoh.Session:
    """A zenoh peer session connected to ``endpoint``."""
    return zenoh.open(transport.build_config(connect=[endpoint]))


# outside every fleet's keys (keys.fleet_all): a probe never shows in a recording or a count
PROBE_KEY = "carpush-test/route-probe"


def wait_routed(receiver: zenoh.Session, sender: zenoh.Session, timeout: float = 10.0) -> None:
    """Wait until a put of ``sender`` reaches a subscriber that ``receiver`` declares now: then
    ``sender`` knows every subscription ``receiver`` declared before (zenoh sends declarations
    in order on a link), so nothing it publishes next is lost for want of a route. The probes
    use :data:`PROBE_KEY`, which no fleet subscription matches."""
    heard = threading.Event()
    sub = receiver.declare_subscriber(PROBE_KEY, lambda _sample: heard.set())
    try:
        wait_until(
            lambda: (sender.put(PROBE_KEY, b"probe"), heard.is_set())[1],
            timeout,
            "a route between the sessions",
            step=0.02,
        )
    finally:
        sub.undeclare()


def start_service(
    argv: Sequence[str],
    log_path: Path,
    env: dict[str, str] | None = None,
    stdin: int | None = subprocess.DEVNULL,
) -> subprocess.Popen[bytes]:
    """``python -m services.cli ARGV...`` (``carpush ARGV...``) in a process group of its own,
    with stdout and stderr (unbuffered) in ``log_path``."""
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    with open(log_path, "wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "services.cli", *argv],
            cwd=ROOT,
            env=full_env,
            stdin=stdin,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def wait_log(path: Path, text: str, proc: subprocess.Popen[bytes], timeout: float) -> str:
    """Wait until ``text`` is in the log ``path`` of the live ``proc``; the log so far."""
    found: list[str] = []

    def written() -> bool:
        content = path.read_text(errors="replace") if path.exists() else ""
        found[:] = [content]
        if text in content:
            return True
        assert proc.poll() is None, f"exited {proc.returncode} before {text!r}:\n{content}"
        return False

    try:
        wait_until(written, timeout, f"{text!r} in {path}", step=0.05)
    except AssertionError as err:
        raise AssertionError(f"{err}:\n{found[0] if found else ''}") from None
    return found[0]


def stop_process(proc: subprocess.Popen[bytes], timeout: float = 15.0) -> int:
    """SIGINT to ``proc``'s process group (a service's clean stop), SIGKILL after ``timeout``
    s; the exit status."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
    return proc.wait(10)
