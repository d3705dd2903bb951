"""A real ROS 1 graph for the tests: a ``rosmaster`` on a free port and processes run with the
ROS Python (``.venv-ros1`` from deploy/ros1-debian.sh: Debian's /usr/bin/python3 with rospy, the
message packages, a genpy-generated ackermann_msgs, zenoh and msgpack). The tests themselves run in
carpush's .venv, which has no ROS: they look at the graph through the master's XML-RPC API
(standard library) and at the traffic through ``rosbag record`` and the stand-in's logs.

Without ROS every test that asks for :func:`rosmaster` is skipped with the reason.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import xmlrpc.client
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import pytest

from services import transport
from tests.support import wait_until

ROOT = Path(__file__).resolve().parents[1]
ROS1_PYTHON = Path(os.environ.get("CARPUSH_ROS1_PYTHON", ROOT / ".venv-ros1" / "bin" / "python"))
ROSMASTER = shutil.which("rosmaster")
# MuSHR's own car software, built by deploy/ros1-mushr.sh (its default workspace)
MUSHR_WS = Path(os.environ.get("CARPUSH_MUSHR_WS", Path.home() / ".cache" / "carpush" / "mushr-ws"))


def ros1_missing() -> str | None:
    """Why the ROS 1 tests cannot run here, or None when they can."""
    if ROSMASTER is None:
        return "ROS 1 is not installed (no rosmaster): run `bash deploy/ros1-debian.sh` as root"
    if not ROS1_PYTHON.exists():
        return f"no ROS Python at {ROS1_PYTHON}: run `bash deploy/ros1-debian.sh`"
    return None


def mushr_missing() -> str | None:
    """Why MuSHR's real chain cannot run here, or None when it can."""
    missing = ros1_missing()
    if missing:
        return missing
    if not (MUSHR_WS / "devel" / "setup.bash").exists() or shutil.which("roslaunch") is None:
        return f"MuSHR's chain is not built at {MUSHR_WS}: run `bash deploy/ros1-mushr.sh` as root"
    return None


def mushr_env(base: dict[str, str]) -> dict[str, str]:
    """``base`` with MuSHR's workspace sourced (``devel/setup.bash``) and Debian's Python first
    on PATH (MuSHR's scripts run ``#!/usr/bin/env python``)."""
    clean = {k: v for k, v in base.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    clean["PATH"] = "/usr/bin:/bin:" + base.get("PATH", "")
    r = subprocess.run(
        ["bash", "-c", f"source {MUSHR_WS}/devel/setup.bash && env -0"],
        env=clean,
        capture_output=True,
        check=True,
        timeout=30,
    )
    pairs = (kv.split("=", 1) for kv in r.stdout.decode().split("\0") if "=" in kv)
    return dict(pairs)


@dataclass
class RosGraph:
    """One rosmaster and the processes started beside it (see :meth:`spawn`)."""

    uri: str
    env: dict[str, str]
    logs: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    _files: list[IO[bytes]] = field(default_factory=list)

    def state(self) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
        """``(publishers, subscribers)``: topic -> node names, from the master."""
        # XML-RPC replies are untyped data: (code, status message, value)
        reply: Any = xmlrpc.client.ServerProxy(self.uri).getSystemState("/t")
        code, status, (pubs, subs, _) = reply
        if code != 1:
            raise RuntimeError(f"rosmaster: {status}")
        return ({t: list(n) for t, n in pubs}, {t: list(n) for t, n in subs})

    def topic_types(self) -> dict[str, str]:
        reply: Any = xmlrpc.client.ServerProxy(self.uri).getTopicTypes("/t")
        code, status, types = reply
        if code != 1:
            raise RuntimeError(f"rosmaster: {status}")
        return {t: ty for t, ty in types}

    def spawn(
        self, name: str, args: Sequence[str], python: bool = True, env: dict[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        """Start ``args`` (``python -m ...`` arguments with the ROS Python when ``python``, else a
        command line) in the graph; output goes to ``logs/<name>.log``."""
        f = open(self.logs / f"{name}.log", "wb")  # noqa: SIM115 (closed by close())
        self._files.append(f)
        cmd = [str(ROS1_PYTHON), *args] if python else list(args)
        p = subprocess.Popen(
            cmd,
            cwd=ROOT,
            env={**self.env, **(env or {})},
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def wait_log(self, name: str, text: str, timeout: float = 20.0) -> str:
        """Wait until ``text`` is in ``name``'s log; the log (AssertionError with it after
        ``timeout`` s)."""
        wait_until(
            lambda: text in self.log(name), timeout, lambda: f"{text!r}: {self.log(name)}", 0.05
        )
        return self.log(name)

    def stop(self, name: str, sig: int = signal.SIGINT, timeout: float = 10.0) -> int | None:
        p = self.procs[name]
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, sig)
            try:
                p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5.0)
        return p.returncode

    def close(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)
        for f in self._files:
            f.close()


@contextlib.contextmanager
def ros_graph(tmp: Path, extra_env: dict[str, Any] | None = None) -> Iterator[RosGraph]:
    """A rosmaster on a free port on 127.0.0.1, torn down with everything spawned beside it."""
    missing = ros1_missing()
    if missing:
        pytest.skip(missing)
    port = transport.free_tcp_port()
    uri = f"http://127.0.0.1:{port}/"
    logs = tmp / "ros-logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = dict(
        os.environ,
        ROS_MASTER_URI=uri,
        ROS_HOSTNAME="127.0.0.1",
        ROS_HOME=str(tmp / "ros-home"),
        ROS_LOG_DIR=str(tmp / "ros-home" / "log"),
        PYTHONPATH=str(ROOT),
        PYTHONUNBUFFERED="1",
        OMP_NUM_THREADS="1",
        **(extra_env or {}),
    )
    env.pop("VIRTUAL_ENV", None)
    graph = RosGraph(uri, env, logs)
    master = graph.spawn("rosmaster", [str(ROSMASTER), "--core", "-p", str(port)], python=False)

    def up() -> bool:
        try:
            graph.state()
            return True
        except (OSError, xmlrpc.client.Error):
            return master.poll() is None and False

    try:
        wait_until(up, 20.0, lambda: f"rosmaster: {graph.log('rosmaster')}", 0.05)
        yield graph
    finally:
        graph.close()
