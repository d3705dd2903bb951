"""The coordinator under a flood of mission requests (docs/safety.md, "Bounded resources").

Starts ``carpush run``'s fleet on case 1 in real time (sim, two controllers, coordinator: real
processes, real zenoh on 127.0.0.1), then floods the coordinator's ``mission`` queryable with
refused requests from four threads: two strangers (no seal), another operator incarnation
(sealed, valid requests: rate-limited) and sealed garbage (malformed). It samples the
coordinator's RSS as it goes and, amid the flood, the operator (the fleet's own session) resets
the world and asks for a real mission: the time to its answer (planning included: the coordinator warmed its planner up as it
started; ``--warm`` runs the same mission once before the flood, so that its plan is cached)
and the answer.

    .venv/bin/python -m benchmarks.bench_intake [--requests 100000] [--warm] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from benchmarks import safety_harness as h
from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Sealer
from services import transport

ROOT = Path(__file__).resolve().parents[1]

IN_FLIGHT = 32  # queries each flooding thread keeps outstanding


def flood(fleet: h.SimFleet, total: int, warm: bool) -> dict:
    key = keys.mission(fleet.name)
    pid = fleet.procs["coordinator"].pid
    sent = [0]
    answered: dict[str, int] = {}
    lock = threading.Lock()
    stop = threading.Event()
    samples: list[tuple[int, float]] = [(0, h.rss_mb(pid))]

    def sender(kind: str) -> None:
        sealer = Sealer(fleet.fleet.secret, "operator")
        in_flight = threading.BoundedSemaphore(IN_FLIGHT)

        def on_reply(r: zenoh.Reply) -> None:
            if r.ok is not None:
                st = msg.MissionStatus.decode(r.ok.payload.to_bytes())
                why = st.reason.split(":")[0][:40]
                with lock:
                    answered[why] = answered.get(why, 0) + 1

        with zenoh.open(transport.build_config(connect=[fleet.hub])) as s:
            i = 0
            while not stop.is_set():
                with lock:
                    if sent[0] >= total:
                        break
                    sent[0] += 1
                i += 1
                if kind == "garbage":
                    payload = b"\xc1" * 64
                elif kind == "member":  # valid, but its goal is off the arena: refused
                    req = msg.MissionRequest(mission=f"{kind}-{i}", goal=(99.0, 99.0, 0.0))
                    payload = req.encode()
                else:
                    payload = msg.MissionRequest(mission=f"{kind}-{i}").encode()
                att = sealer.seal(key, payload) if kind in ("member", "garbage") else None
                in_flight.acquire()
                handler = zenoh.handlers.Callback(on_reply, in_flight.release)
                s.get(key, handler, payload=payload, attachment=att, timeout=2.0)
            for _ in range(IN_FLIGHT):  # every query answered or timed out
                in_flight.acquire()

    if warm:
        # the same mission once before the flood: its plan is cached, so the answer below is
        # the intake's latency without any search
        st = fleet.mission("warm-up", fleet.reset())
        print(f"warm-up mission {st.state} {st.reason}", flush=True)
        h.wait_for(lambda: fleet.obs.final("warm-up") is not None, 300, "the warm-up's end")
        samples[0] = (0, h.rss_mb(pid))
    threads = [
        threading.Thread(target=sender, args=(k,), daemon=True)
        for k in ("stranger", "stranger", "member", "garbage")
    ]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    operator: dict = {}
    next_sample = total // 10
    while any(t.is_alive() for t in threads):
        time.sleep(0.2)
        with lock:
            n = sent[0]
        if n >= next_sample:
            samples.append((n, h.rss_mb(pid)))
            print(f"{n:7d} requests, coordinator RSS {samples[-1][1]:.1f} MB", flush=True)
            next_sample += total // 10
        if not operator and n >= total * 9 // 10:
            epoch = fleet.reset()
            t_ask = time.monotonic()
            try:
                st = fleet.mission("operator-amid-flood", epoch)
            except CarpushError as err:  # no answer in 60 s: what the flood did before
                operator = {"answer_s": None, "state": None, "reason": str(err)}
                print(f"operator's request: {err}", flush=True)
            else:
                t_answer = time.monotonic() - t_ask
                operator = {"answer_s": t_answer, "state": st.state, "reason": st.reason}
                print(f"operator's request answered in {t_answer:.3f} s: {st.state}", flush=True)
    stop.set()
    samples.append((sent[0], h.rss_mb(pid)))
    # the refused flood alone: from the first tenth (warm) to the operator's mission
    refused_only = [r for n, r in samples if total // 10 <= n <= total * 9 // 10]
    return {
        "requests": sent[0],
        "seconds": time.monotonic() - t0,
        "rss_mb": samples,
        "rss_growth_refused_mb": max(refused_only) - refused_only[0],
        "answers": answered,
        "operator": operator,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--requests", type=int, default=100_000)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument(
        "--warm", action="store_true", help="run the operator's mission once before the flood"
    )
    p.add_argument("--logs", type=Path, default=None, help="the fleet's logs (a temporary folder)")
    args = p.parse_args(argv)
    if args.logs is None:
        args.logs = Path(tempfile.mkdtemp(prefix="carpush-bench-intake-"))
    args.logs.mkdir(parents=True, exist_ok=True)
    print(f"logs in {args.logs}")
    fleet = h.SimFleet(args.logs, "intake")
    try:
        result = flood(fleet, args.requests, args.warm)
    finally:
        fleet.close()
    print(json.dumps(result, indent=1))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
