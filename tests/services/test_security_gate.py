"""The real-car services refuse an insecure zenoh configuration (real processes): the
coordinator with ``--world real`` always, ``carpush mushr`` and ``carpush router`` when they
would talk beyond this machine's loopback; ``--insecure`` runs anyway, with a loud warning; a
configuration from ``carpush zenoh-config`` and ``deploy/make-certs.sh`` is accepted."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import zenoh

from services import transport
from services.zenoh_config import write_configs
from tests.support import carpush, start_service, stop_process, wait_log

ROOT = Path(__file__).resolve().parents[2]
CASE1 = ROOT / "scenarios" / "case1.toml"
FLEET = "gate"


@pytest.mark.parametrize(
    "argv",
    [
        [
            "coordinator",
            str(CASE1),
            "--world",
            "real",
            "--mode",
            "client",
            "--connect",
            "tcp/127.0.0.1:1",
        ],
        [
            "mushr",
            "--world",
            "--backend",
            "loopback",
            "--mode",
            "client",
            "--connect",
            "tcp/10.255.255.1:7447",
        ],
        [
            "mushr",
            str(CASE1),
            "--id",
            "0",
            "--backend",
            "loopback",
            "--mode",
            "client",
            "--connect",
            "tcp/base.lab:7447",
        ],
        ["router", "--listen", "tcp/0.0.0.0:0"],
    ],
    ids=["coordinator-world-real", "mushr-world", "mushr-car", "router"],
)
def test_an_insecure_configuration_is_refused_with_what_to_do(argv: list[str]) -> None:
    out = carpush(*argv)
    assert out.returncode == 2, out.stderr
    assert "refuses to start: its zenoh configuration is not secure" in out.stderr
    for hint in ("deploy/make-certs.sh", "carpush zenoh-config", "--insecure", "tls/HOST:PORT"):
        assert hint in out.stderr, hint
    assert "Traceback" not in out.stderr


def _start(argv: list[str], tmp_path: Path, name: str) -> subprocess.Popen[bytes]:
    return start_service(argv, tmp_path / f"{name}.log")


def test_insecure_runs_anyway_with_a_loud_warning(tmp_path: Path) -> None:
    router = _start(
        ["router", "--listen", f"tcp/0.0.0.0:{transport.free_tcp_port()}", "--insecure"],
        tmp_path,
        "router",
    )
    try:
        text = wait_log(tmp_path / "router.log", "listening on", router, 30)
    finally:
        assert stop_process(router) == 0
    assert "INSECURE: carpush router runs without mutual TLS and access control" in text
    assert "!" * 78 in text and "WARNING" in text
    # on this machine's loopback only, an insecure router or adapter is not refused
    router = _start(
        ["router", "--listen", f"tcp/127.0.0.1:{transport.free_tcp_port()}"], tmp_path, "local"
    )
    try:
        text = wait_log(tmp_path / "local.log", "listening on", router, 30)
        assert "INSECURE" not in text
        assert "on this machine's loopback only, without mutual TLS" in text
    finally:
        assert stop_process(router) == 0


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_a_generated_configuration_is_accepted_and_connects(tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    subprocess.run(
        ["bash", str(ROOT / "deploy" / "make-certs.sh"), "-o", str(certs), "--cars", "1"],
        check=True,
        capture_output=True,
        timeout=60,
    )
    port = transport.free_tcp_port()
    configs = tmp_path / "zenoh"
    write_configs(
        configs, FLEET, 1, str(certs), [f"tls/localhost:{port}"], [f"tls/127.0.0.1:{port}"]
    )
    router = _start(["router", "--zenoh-config", str(configs / "router.json5")], tmp_path, "router")
    procs = [router]
    try:
        wait_log(tmp_path / "router.log", "listening on", router, 30)
        world = _start(
            [
                "mushr",
                "--world",
                "--backend",
                "loopback",
                "--fleet",
                FLEET,
                "--zenoh-config",
                str(configs / "world.json5"),
            ],
            tmp_path,
            "world",
        )
        procs.append(world)
        operator = zenoh.Config.from_file(str(configs / "operator.json5"))
        with zenoh.open(operator) as session:
            watch = transport.LivelinessWatch(session, FLEET)
            try:
                assert watch.wait_for(["sim"], 60) == set()
            finally:
                watch.close()
        text = wait_log(tmp_path / "world.log", "mutual TLS on", world, 10)
        assert "INSECURE" not in text
        router_text = (tmp_path / "router.log").read_text()
        assert "INSECURE" not in router_text and "mutual TLS on" in router_text
    finally:
        for p in reversed(procs):
            assert stop_process(p) == 0
