"""Start-up cost of securing a local fleet: no authentication, user/password, mutual TLS.

Run: ``python benchmarks/bench_fleet_auth.py [--repeats 15] [--peers 5]``

Each repeat, for each mechanism in turn (interleaved, so that load drifts hit all alike):
``setup`` makes the credential (``services.run_credentials``: a password and two private files;
for TLS a CA and one certificate with openssl, what per-run certificates would need at least);
``join`` opens a hub session (the launcher's) and ``--peers`` peer sessions listening on their
own loopback ports and connecting to the hub (sim, cars, coordinator; gossip on, multicast off,
as ``carpush run``), each declaring a liveliness token, until the hub sees every token. Every
repeat also checks that a stranger without the credential cannot open a link to the hub (it
must fail to connect; for "none" it must succeed, the control). Prints medians and ratios to
"none" measured in this run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from carpush_common.fleet import keys
from services import transport
from services.run_credentials import run_credentials

FLEET = "bench"


@contextmanager
def tls_credentials() -> Iterator[dict[str, str | bool]]:
    """A CA and one certificate for 127.0.0.1/localhost, as per-run certificates would need."""
    with tempfile.TemporaryDirectory() as d:
        p = Path(d)

        def ssl(*args: str) -> None:
            subprocess.run(["openssl", *args], check=True, capture_output=True)

        ssl(
            "genpkey",
            "-algorithm",
            "EC",
            "-pkeyopt",
            "ec_paramgen_curve:P-256",
            "-out",
            f"{d}/ca.key",
        )
        ssl(
            "req",
            "-new",
            "-x509",
            "-key",
            f"{d}/ca.key",
            "-subj",
            "/CN=run CA",
            "-days",
            "1",
            "-out",
            f"{d}/ca.crt",
        )
        ssl(
            "genpkey",
            "-algorithm",
            "EC",
            "-pkeyopt",
            "ec_paramgen_curve:P-256",
            "-out",
            f"{d}/run.key",
        )
        ssl("req", "-new", "-key", f"{d}/run.key", "-subj", "/CN=run", "-out", f"{d}/run.csr")
        (p / "ext.cnf").write_text(
            "subjectAltName = DNS:localhost, IP:127.0.0.1\n"
            "extendedKeyUsage = serverAuth, clientAuth\n"
        )
        ssl(
            "x509", "-req", "-in", f"{d}/run.csr", "-CA", f"{d}/ca.crt", "-CAkey", f"{d}/ca.key",
            "-CAcreateserial", "-days", "1", "-extfile", f"{d}/ext.cnf", "-out", f"{d}/run.crt",
        )  # fmt: skip
        yield {
            "root_ca_certificate": f"{d}/ca.crt",
            "listen_private_key": f"{d}/run.key",
            "listen_certificate": f"{d}/run.crt",
            "connect_private_key": f"{d}/run.key",
            "connect_certificate": f"{d}/run.crt",
            "enable_mtls": True,
        }


def peer_config(mechanism: str, cred: object, listen: str, connect: list[str]) -> zenoh.Config:
    proto = "tls" if mechanism == "mtls" else "tcp"
    listen = listen.replace("tcp/", f"{proto}/")
    connect = [c.replace("tcp/", f"{proto}/") for c in connect]
    if mechanism == "usrpwd":
        return transport.build_config("peer", connect, [listen], None, cred)  # type: ignore[arg-type]
    cfg = transport.build_config("peer", connect, [listen])
    if mechanism == "mtls":
        cfg.insert_json5("transport/link/tls", json.dumps(cred))
    return cfg


def join(mechanism: str, cred: object, n_peers: int) -> tuple[float, float, bool]:
    """Seconds until the hub sees every peer's token, median seconds of one peer's
    ``zenoh.open`` (its handshake with the hub), whether a stranger got a link."""
    hub = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    t0 = time.perf_counter()
    sessions = [zenoh.open(peer_config(mechanism, cred, hub, []))]
    seen: set[str] = set()
    cond = threading.Condition()

    def on_token(s: zenoh.Sample) -> None:
        with cond:
            seen.add(str(s.key_expr))
            cond.notify_all()

    sub = sessions[0].liveliness().declare_subscriber(keys.alive_all(FLEET), on_token)
    tokens = []
    opens = []
    for i in range(n_peers):
        own = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
        cfg = peer_config(mechanism, cred, own, [hub])
        t_open = time.perf_counter()
        s = zenoh.open(cfg)
        opens.append(time.perf_counter() - t_open)
        sessions.append(s)
        tokens.append(s.liveliness().declare_token(keys.alive_car(FLEET, i)))
    with cond:
        if not cond.wait_for(lambda: len(seen) == n_peers, 30):
            raise RuntimeError(f"{mechanism}: only {len(seen)} of {n_peers} tokens")
    elapsed = time.perf_counter() - t0
    stranger = transport.build_config(
        "peer", [hub.replace("tcp/", "tls/" if mechanism == "mtls" else "tcp/")]
    )
    stranger.insert_json5("connect/exit_on_failure", "true")
    stranger.insert_json5("connect/timeout_ms", "500")
    try:
        zenoh.open(stranger).close()
        got_in = True
    except zenoh.ZError:
        got_in = False
    for t in tokens:
        t.undeclare()
    sub.undeclare()
    for s in reversed(sessions):
        s.close()
    return elapsed, statistics.median(opens), got_in


def timed(make: Callable[[], object]) -> tuple[float, object]:
    t0 = time.perf_counter()
    v = make()
    return time.perf_counter() - t0, v


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--peers", type=int, default=5)
    args = ap.parse_args()
    mechanisms: dict[str, Callable[[], Any]] = {
        "none": lambda: None,
        "usrpwd": run_credentials,
        "mtls": tls_credentials,
    }
    setup: dict[str, list[float]] = {m: [] for m in mechanisms}
    joined: dict[str, list[float]] = {m: [] for m in mechanisms}
    opened: dict[str, list[float]] = {m: [] for m in mechanisms}
    for r in range(args.repeats):
        for name, factory in mechanisms.items():
            t0 = time.perf_counter()
            ctx = factory()
            if ctx is None:
                cred: object = None
                setup[name].append(time.perf_counter() - t0)
                elapsed, t_open, got_in = join(name, cred, args.peers)
            else:
                with ctx as made:
                    setup[name].append(time.perf_counter() - t0)
                    cred = made.credentials if name == "usrpwd" else made
                    elapsed, t_open, got_in = join(name, cred, args.peers)
            joined[name].append(elapsed)
            opened[name].append(t_open)
            if got_in != (name == "none"):
                raise RuntimeError(f"{name}: a stranger {'got in' if got_in else 'was kept out'}")
        print(f"repeat {r + 1}/{args.repeats} done", flush=True)
    base_join = statistics.median(joined["none"])
    base_open = statistics.median(opened["none"])
    print(f"\n{args.peers} peers + hub, {args.repeats} repeats, medians (ratio to none):")
    print(
        f"{'mechanism':<10} {'setup ms':>9} {'open ms':>8} {'(ratio)':>7} "
        f"{'join ms':>8} {'(ratio)':>7}  stranger"
    )
    for name in mechanisms:
        s = statistics.median(setup[name]) * 1e3
        o = statistics.median(opened[name])
        j = statistics.median(joined[name])
        kept = "gets in (control)" if name == "none" else "kept out"
        print(
            f"{name:<10} {s:9.1f} {o * 1e3:8.1f} {o / base_open:7.2f} "
            f"{j * 1e3:8.1f} {j / base_join:7.2f}  {kept}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
