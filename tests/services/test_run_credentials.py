"""``carpush run``'s per-run credential: real zenoh sessions and real processes on 127.0.0.1.

Peer mode with gossip, as the fleet runs: every link is authenticated in both directions, so a
process without the run's password can reach neither the launcher's endpoint nor any service's
own listener. Each refusal is shown beside the same attempt succeeding without the credential
(the attack the issue reports), so a mechanism that keeps nobody out fails here.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from carpush_common.fleet import keys
from services import flags, transport
from services.run_credentials import run_credentials

ROOT = Path(__file__).resolve().parents[2]
STRANGER = ROOT / "tests" / "zenoh_stranger.py"
CASE1 = ROOT / "scenarios" / "case1.toml"


def service_args(hub: str, listen: str, credentials: Path | None) -> argparse.Namespace:
    """The flags a service of the run gets (flags.add_transport_args)."""
    p = argparse.ArgumentParser()
    flags.add_transport_args(p)
    argv = ["--fleet", "f", "--connect", hub, "--listen", listen]
    if credentials is not None:
        argv += ["--credentials", str(credentials)]
    return p.parse_args(argv)


def stranger_config(endpoints: list[str], **auth: str) -> zenoh.Config:
    cfg = transport.build_config("peer", endpoints)
    # fail zenoh.open unless a link comes up, instead of retrying in the background
    cfg.insert_json5("connect/exit_on_failure", "true")
    cfg.insert_json5("connect/timeout_ms", "500")
    if auth:
        cfg.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return cfg


def run_stranger(fleet: str, seconds: float, endpoints: list[str]) -> dict[str, int]:
    out = subprocess.run(
        [sys.executable, str(STRANGER), fleet, str(seconds), *endpoints],
        capture_output=True,
        text=True,
        timeout=60 + seconds,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    result: dict[str, int] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def test_the_credential_is_fresh_private_and_removed() -> None:
    with run_credentials() as a, run_credentials() as b:
        assert a.credentials.password != b.credentials.password
        assert len(a.credentials.password) == 64  # 256 bits, hex
        folder = a.path.parent
        assert folder.stat().st_mode & 0o777 == 0o700
        dictionary = Path(a.credentials.dictionary_file)
        assert dictionary.parent == folder
        for f in (a.path, dictionary):
            assert f.stat().st_mode & 0o777 == 0o600
        assert dictionary.read_text() == f"{a.credentials.user}:{a.credentials.password}\n"
        assert transport.load_credentials(a.path) == a.credentials
        assert a.args() == ["--credentials", str(a.path)]
        # nothing secret on a command line: only the file's path
        assert a.credentials.password not in " ".join(a.args())
    assert not folder.exists() and not b.path.parent.exists()
    with pytest.raises(RuntimeError), run_credentials() as c:
        raise RuntimeError("the run failed")
    assert not c.path.parent.exists()


def test_an_unusable_runtime_dir_falls_back_to_the_temporary_directory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "missing"))
    with run_credentials() as creds:
        assert creds.path.is_file() and tmp_path not in creds.path.parents
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    with run_credentials() as creds:
        assert creds.path.parent.parent == tmp_path


def test_a_stranger_cannot_link_to_the_launcher_or_a_service() -> None:
    hub = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    own = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    with run_credentials() as creds:
        launcher_cfg = transport.build_config("peer", (), [hub], None, creds.credentials)
        service_cfg = transport.config_from_args(service_args(hub, own, creds.path))
        with zenoh.open(launcher_cfg) as launcher, zenoh.open(service_cfg) as service:
            got: list[bytes] = []
            cond = threading.Condition()

            def on_cmd(sample: zenoh.Sample) -> None:
                with cond:
                    got.append(transport.payload_bytes(sample))
                    cond.notify_all()

            sub = launcher.declare_subscriber(keys.car_cmd("f", 0), on_cmd)
            # the run's own services still talk: the allowed flow
            deadline = time.monotonic() + 10
            with cond:
                while not got:
                    service.put(keys.car_cmd("f", 0), b"from the service")
                    cond.wait(0.1)
                    assert time.monotonic() < deadline, "the service never reached the launcher"
            # no credential, a wrong password, the right user with another password
            attempts = [
                (hub, {}),
                (hub, {"user": creds.credentials.user, "password": "guess"}),
                (hub, {"user": "someone", "password": creds.credentials.password}),
                (own, {}),
            ]
            for target, auth in attempts:
                with pytest.raises(zenoh.ZError):
                    zenoh.open(stranger_config([target], **auth))
            assert len(launcher.info.peers_zid()) == 1  # the service only
            sub.undeclare()


def test_without_the_credential_the_same_stranger_process_gets_in() -> None:
    # the control: the attack the credential stops works on an unauthenticated fleet
    hub = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    stop = threading.Event()
    with zenoh.open(transport.build_config("peer", (), [hub])) as fleet:
        commands: list[bytes] = []
        sub = fleet.declare_subscriber(keys.car_cmd("open", 0), lambda s: commands.append(b"x"))

        def publish() -> None:
            while not stop.wait(0.02):
                fleet.put(keys.clock("open"), b"tick")

        t = threading.Thread(target=publish)
        t.start()
        try:
            with zenoh.open(stranger_config([hub])) as stranger:
                assert stranger.info.peers_zid()
            result = run_stranger("open", 1.5, [hub])
        finally:
            stop.set()
            t.join()
            sub.undeclare()
    assert result["peers"] >= 1 and result["received"] > 0
    assert commands, "the stranger's car commands did not arrive"


def _listening_endpoints(pids: set[int]) -> list[str]:
    """tcp/127.0.0.1:PORT of every socket the processes ``pids`` listen on (from /proc)."""
    inodes = set()
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    out = []
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        f = line.split()
        if f[3] == "0A" and f[9] in inodes:  # LISTEN
            out.append(f"tcp/127.0.0.1:{int(f[1].split(':')[1], 16)}")
    return out


def _pids_with(tag: str) -> set[int]:
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if tag in (d / "cmdline").read_bytes().decode(errors="replace"):
                    out.add(int(d.name))
            except OSError:
                continue
    return out


@pytest.mark.slow
def test_a_stranger_process_cannot_join_a_carpush_run_fleet(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli.run", str(CASE1), "--out", str(out), "--no-noise"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if "pushing" in line:
                break
        else:
            raise AssertionError("no push started:\n" + "".join(lines))
        fleet = f"run{proc.pid}j0"
        pids = _pids_with(fleet) | {proc.pid}
        endpoints = _listening_endpoints(pids)
        assert len(endpoints) >= 5, endpoints  # the launcher's hub and each service's own
        # the credential file is private while the run lasts, and only its path is visible
        cmdlines = [Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0") for pid in pids]
        cmdline = next(c for c in cmdlines if b"--credentials" in c)
        creds = Path(cmdline[cmdline.index(b"--credentials") + 1].decode())
        assert creds.stat().st_mode & 0o777 == 0o600
        assert creds.parent.stat().st_mode & 0o777 == 0o700
        attack = run_stranger(fleet, 3.0, endpoints)
        rest, _ = proc.communicate(timeout=240)
        lines.append(rest)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    assert proc.returncode == 0, "".join(lines)
    assert attack["sent"] > 100
    assert attack == {"peers": 0, "received": 0, "replies": 0, "sent": attack["sent"]}
    (trial,) = json.loads((out / "result.json").read_text())["trials"]
    assert trial["success"] and trial["final_error_m"] < 0.05
    assert not creds.parent.exists()
    # the services never saw a stranger's command: no decode errors, nothing dropped
    assert trial["decode_errors"] == 0
    text = (out / "logs" / "job0" / "sim.log").read_text()
    assert "stranger" not in text


MESH_MEMBER = """
import sys, threading
from pathlib import Path
import zenoh
from carpush_common.fleet import keys
from services import transport
hub, i, n, creds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4])
with zenoh.open(transport.build_config("peer", [hub], [], None, creds)) as s:
    watch = transport.LivelinessWatch(s, "mesh")
    token = s.liveliness().declare_token(keys.alive_car("mesh", i))
    missing = watch.wait_for(transport.car_services(n), 20)
    print("missing", sorted(missing), flush=True)
    # stay until every member has seen the others (the parent closes stdin)
    sys.stdin.read()
    token.undeclare()
    watch.close()
"""


@pytest.mark.slow
def test_authenticated_peers_started_at_once_all_find_each_other() -> None:
    # separate processes dialling each other through gossip at the same moment: with zenoh
    # 1.10.2 and user/password authentication both links could be lost (one run of four
    # in two to four); only the greater zid dials now (transport.GOSSIP_STRATEGY)
    n = 4
    for _ in range(5):
        hub = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
        with run_credentials() as creds:
            cfg = transport.build_config("peer", (), [hub], None, creds.credentials)
            with zenoh.open(cfg):
                procs = [
                    subprocess.Popen(
                        [sys.executable, "-c", MESH_MEMBER, hub, str(i), str(n), str(creds.path)],
                        stdin=subprocess.PIPE,
                        stdout=subprocess.PIPE,
                        text=True,
                        cwd=ROOT,
                    )
                    for i in range(n)
                ]
                lines = []
                for p in procs:
                    assert p.stdout is not None
                    lines.append(p.stdout.readline().strip())
                for p in procs:
                    p.communicate("", timeout=30)
        assert lines == ["missing []"] * n, lines
