"""Safety benchmark: the faults of issue 8 on real processes, and the figures of docs/safety.md.

Faults, each mid-push on case 1 (2 cars, 0.3 m/s):
- sim path (``carpush run``'s fleet, real time): ``carpush estop``; a stranger spoofing commands,
  acks, heartbeats, releases, resets, missions and a token for car 7; car controller 1 stopped
  (SIGSTOP) for 0.1 s (under the margin); for good; the coordinator stopped for 0.6 s; killed;
  the router restarted under ``carpush run --router``;
- real-car path (router, ``carpush mushr --world``, loopback adapters, controllers,
  ``carpush coordinator --world real``): the coordinator killed; stopped; car controller 1
  stopped; the router restarted; the stranger.
Figures per fault: seconds from the fault until every car is at rest for good (under 0.02 m/s;
over a link loss, until the sim or adapters zeroed their commands, from their logs) and metres
driven after it (largest over the cars; over a link loss, the straight line), the mission's
reason, and whether any car moved again.

Floods (one ``carpush car`` whose fleet this session plays, 20 Hz real time): its control rate
(commands/s, overall and the lowest 1 s window), the longest gap and its RSS (before, peak),
without a flood and under each flood.

Usage: python benchmarks/bench_safety.py [--only sim|real|flood ...] [--json OUT] [--logs DIR]
(the whole run takes about 6 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

from benchmarks import safety_harness as h
from carpush_common.fleet import keys

RATE = 10_000  # samples/s in a flood
FLOOD_S = 5.0


def sim_faults(logs: Path) -> list[h.FaultFigures]:
    out = []
    f = h.SimFleet(logs / "sim", f"bsafe{h.os.getpid()}")
    try:
        out.append(h.operator_estop(f))
        out.append(h.strangers(f, "sim"))
        out.append(h.car_starve(f, 0.1))
        out.append(h.car_hang(f, "sim"))
        out.append(h.coordinator_hang(f, "sim"))
        out.append(h.coordinator_kill(f, "sim"))
    finally:
        f.close()
    out.append(h.run_router_restart(logs / "router"))
    return out


def real_faults(logs: Path) -> list[h.FaultFigures]:
    out = []
    for k, fault in enumerate(
        (
            lambda f: h.coordinator_kill(f, "real"),
            lambda f: h.coordinator_hang(f, "real"),
            lambda f: h.car_hang(f, "real"),
            h.real_router_restart,
            lambda f: h.strangers(f, "real", seconds=0.5),
        )
    ):
        f = h.RealFleet(logs / f"real{k}", f"breal{k}x{h.os.getpid()}")
        try:
            out.append(fault(f))
        finally:
            f.close()
    return out


def floods(logs: Path) -> list[dict]:
    b = h.CarBench(logs / "flood")
    garbage = [b"\xff\x00garbage", bytes(1000), h.msg.Ack(ok=True).encode()]
    car_keys = [
        keys.car_reference(b.name, 0),
        keys.car_state(b.name, 1),
        keys.clock(b.name),
        keys.clock_ack(b.name),
        keys.mission_heartbeat(b.name),
        keys.estop_release(b.name),
    ]
    ref_key = [keys.car_reference(b.name, 0)]
    elsewhere = [f"carpush/{b.name}-nobody/car/0/reference"]
    kinds = {
        "none": None,
        # the flooder's own CPU on these 2 cores, on a key nobody hears: the baseline
        "the same flood on a key nobody hears": lambda: h.flooder(
            b.hub, "peer", elsewhere, garbage, RATE, FLOOD_S
        ),
        "stranger garbage, reference key": lambda: h.flooder(
            b.hub, "peer", ref_key, garbage, RATE, FLOOD_S
        ),
        "stranger garbage, every key the car hears": lambda: h.flooder(
            b.hub, "peer", car_keys, garbage, RATE, FLOOD_S
        ),
        "member garbage (sealed), reference key": lambda: h.flooder(
            b.hub, "peer", ref_key, garbage, RATE, FLOOD_S, b.secret
        ),
        "member references, ids going down, 1 kHz": lambda: h.flooder(
            b.hub, "peer", ref_key, [], 1000, FLOOD_S, b.secret, decreasing_refs="bench"
        ),
    }
    rows = []
    try:
        for name, flood in kinds.items():
            row = {"flood": name, **b.measure(FLOOD_S, flood)}
            rows.append(row)
            print(
                f"  {name:45s} {row['rate_hz']:5.1f} Hz (lowest 1 s: {row['min_1s_rate_hz']:4.1f}),"
                f" longest gap {row['max_gap_s'] * 1000:4.0f} ms, RSS {row['rss_before_mb']:.0f}"
                f" -> peak {row['rss_peak_mb']:.0f} MB  [{row['flood_sent']}]",
                flush=True,
            )
            b.measure(2.0, None)  # let the car recover between floods
    finally:
        b.close()
    return rows


def show(fig: h.FaultFigures) -> None:
    if "state" in fig.extra:  # not a stop: the mission was to go on
        extra = ", ".join(f"{k} {v}" for k, v in fig.extra.items())
        print(f"  [{fig.path}] {fig.fault}: mission {extra}; reason {fig.reason[:100]!r}")
        return
    rest = fig.worst_rest_s
    rest_text = "not at rest" if rest is None else f"{rest:.3f} s"
    extra = ", ".join(f"{k} {v}" for k, v in fig.extra.items())
    print(
        f"  [{fig.path}] {fig.fault}: at rest {rest_text}, driven after {fig.worst_driven_m:.3f} m,"
        f" first e-stop {'-' if fig.estop_s is None else f'{fig.estop_s:.3f} s'};"
        f" reason: {fig.reason[:100]!r}; {extra}",
        flush=True,
    )


def markdown(result: dict[str, list]) -> str:
    """The figures as the tables of docs/safety.md."""
    lines = [
        "| path | fault | at rest after (s) | driven after (m) | first e-stop (s) | outcome |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for part in ("sim", "real"):
        for f in result.get(part, []):
            fig = h.FaultFigures(**f)
            ex = fig.extra
            if "state" in ex:
                rest, driven = "-", "-"
                outcome = f"mission {ex['state']}" + (f": {fig.reason[:60]}" if fig.reason else "")
                for k in ("queries_refused", "strangers_counted", "max_speed_during", "lost"):
                    if k in ex:
                        v = ex[k]
                        outcome += f"; {k} {v:.2f}" if isinstance(v, float) else f"; {k} {v}"
            else:
                r = fig.worst_rest_s
                rest = "-" if r is None else f"{r:.2f}"
                driven = f"{fig.worst_driven_m:.3f}"
                outcome = fig.reason[:70] or "(the coordinator is gone)"
                for k in ("report_after_link_s", "status_after_link_s", "resumed", "exit"):
                    if k in ex and ex[k] is not None:
                        v = ex[k]
                        outcome += f"; {k} {v:.2f}" if isinstance(v, float) else f"; {k} {v}"
            stop = "-" if fig.estop_s is None else f"{fig.estop_s:.2f}"
            lines.append(f"| {fig.path} | {fig.fault} | {rest} | {driven} | {stop} | {outcome} |")
    if result.get("flood"):
        lines += [
            "",
            "| flood | control rate (Hz) | lowest 1 s (Hz) | longest gap (ms) | RSS before -> peak (MB) |",
            "| --- | --- | --- | --- | --- |",
        ]
        for r in result["flood"]:
            lines.append(
                f"| {r['flood']} ({r['flood_sent'] or 'none'}) | {r['rate_hz']:.1f} | "
                f"{r['min_1s_rate_hz']:.1f} | {r['max_gap_s'] * 1000:.0f} | "
                f"{r['rss_before_mb']:.0f} -> {r['rss_peak_mb']:.0f} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", action="append", choices=("sim", "real", "flood"), default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--logs", type=Path, default=None, help="keep the services' logs here")
    args = p.parse_args(argv)
    parts = args.only or ["sim", "real", "flood"]
    result: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        logs = args.logs or Path(tmp)
        if "sim" in parts:
            print("sim path (real time):", flush=True)
            figs = sim_faults(logs)
            for fig in figs:
                show(fig)
            result["sim"] = [asdict(f) for f in figs]
        if "real" in parts:
            print("real-car path (loopback cars):", flush=True)
            figs = real_faults(logs)
            for fig in figs:
                show(fig)
            result["real"] = [asdict(f) for f in figs]
        if "flood" in parts:
            print(f"floods ({RATE} samples/s for {FLOOD_S:g} s) on one car controller:", flush=True)
            result["flood"] = floods(logs)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, default=str) + "\n")
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
