"""Every fault of issue 8 on real fleets (slow): the simulated fleet (``carpush run``'s, real
time) and the real-car path with loopback cars. The faults and their figures come from
benchmarks/safety_harness.py (benchmarks/bench_safety.py prints them); here only behaviour is
asserted, with margins wide enough for a shared 2-core machine: every car comes to rest, nothing
moves again, the mission ends with the reason the fault deserves, strangers count for nothing.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks import safety_harness as h

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def _number(value: object) -> float:
    """A figure the harness measured: a number (not None, not text)."""
    assert isinstance(value, int | float) and not isinstance(value, bool), value
    return float(value)


REST = 1.0  # s: every car at rest after a fault (target 0.5 s, measured by the benchmark)
DRIVEN = 0.25  # m driven after it (target 0.1 m)
SAMPLES = 256  # MPPI samples: a lighter load on the shared machine (the faults do not care)


def stopped_for_good(fig: h.FaultFigures) -> None:
    rest = fig.worst_rest_s
    assert rest is not None and rest < REST, fig
    assert fig.worst_driven_m < DRIVEN, fig
    assert fig.extra.get("resumed") is False, fig


def test_sim_a_car_stopped_under_the_margin_is_not_lost_one_stopped_for_good_is(
    tmp_path: Path,
) -> None:
    f = h.SimFleet(tmp_path, f"faultcar{h.os.getpid()}", samples=SAMPLES)
    try:
        brief = h.car_starve(f, 0.1)  # half the 0.2 s margin
        assert not brief.extra["lost"], brief
        # (on an overloaded machine the mission may still lapse for the coordinator's own
        # starvation: that is a safe stop, not a lost car)
        assert brief.extra["state"] == "done" or "lease lapsed" in brief.reason, brief
        hung = h.car_hang(f, "sim")
        assert hung.reason.startswith("car_1_lost: car/1 silent"), hung
        stopped_for_good(hung)
    finally:
        f.close()


def test_sim_the_coordinator_stopped_or_killed_and_an_operator_stop(tmp_path: Path) -> None:
    f = h.SimFleet(tmp_path, f"faultcoord{h.os.getpid()}", samples=SAMPLES)
    try:
        stop = h.operator_estop(f)
        assert stop.extra["exit"] == 0, stop
        assert stop.reason.startswith("emergency_stop: by operator (unverified)"), stop
        stopped_for_good(stop)
        hang = h.coordinator_hang(f, "sim")
        assert "lease lapsed" in hang.reason, hang
        stopped_for_good(hang)
        kill = h.coordinator_kill(f, "sim")
        stopped_for_good(kill)
    finally:
        f.close()


def test_sim_a_stranger_spoofing_everything_changes_nothing(tmp_path: Path) -> None:
    f = h.SimFleet(tmp_path, f"faultspoof{h.os.getpid()}", samples=SAMPLES)
    try:
        fig = h.strangers(f, "sim")
    finally:
        f.close()
    assert fig.extra["state"] == "done", fig
    assert _number(fig.extra["strangers_counted"]) > 0
    refused, asked = str(fig.extra["queries_refused"]).split("/")
    assert refused == asked and int(asked) > 0, fig
    assert _number(fig.extra["max_speed_during"]) < 0.6


def test_sim_a_router_restart_under_carpush_run_is_reported_as_a_link_loss(
    tmp_path: Path,
) -> None:
    fig = h.run_router_restart(tmp_path)
    assert "link_lost" in fig.reason or "lost" in fig.reason, fig
    assert fig.extra["exit"] == 3, fig
    assert _number(fig.extra["report_after_link_s"]) < 5.0
    assert fig.worst_rest_s is not None and fig.worst_rest_s < REST, fig
    assert max(fig.driven_m) < DRIVEN and fig.extra["resumed"] is False, fig


@pytest.mark.parametrize("fault", ["coordinator_kill", "coordinator_hang", "car_hang"])
def test_real_path_a_lost_coordinator_or_controller_stops_the_cars(
    tmp_path: Path, fault: str
) -> None:
    f = h.RealFleet(tmp_path, f"fault{fault[:8]}{h.os.getpid()}")
    try:
        fig = getattr(h, fault)(f, "real")
    finally:
        f.close()
    stopped_for_good(fig)
    if fault == "car_hang":
        assert fig.reason.startswith("car_1_lost"), fig
    if fault == "coordinator_hang":
        assert "lease lapsed" in fig.reason, fig


def test_real_path_a_router_restart_stops_the_cars_for_good(tmp_path: Path) -> None:
    f = h.RealFleet(tmp_path, f"faultrouter{h.os.getpid()}")
    try:
        fig = h.real_router_restart(f)
    finally:
        f.close()
    assert fig.reason.startswith("link_lost"), fig
    assert _number(fig.extra["status_after_link_s"]) < 5.0
    assert all(r is not None and r < REST for r in fig.rest_s), fig  # zero commands, from logs
    assert max(fig.driven_m) < DRIVEN and fig.extra["resumed"] is False, fig


def test_real_path_a_strangers_commands_move_no_car(tmp_path: Path) -> None:
    f = h.RealFleet(tmp_path, f"faultspoofr{h.os.getpid()}")
    try:
        fig = h.strangers(f, "real", seconds=0.5)
    finally:
        f.close()
    # the stand-in object cannot move: the push ends by deviation, never by the stranger
    assert "object_deviation" in fig.reason, fig
    assert _number(fig.extra["max_speed_during"]) < 0.6
    refused, asked = str(fig.extra["queries_refused"]).split("/")
    assert refused == asked, fig


def test_a_flood_on_any_key_leaves_the_car_commanding_and_its_memory_bounded(
    tmp_path: Path,
) -> None:
    b = h.CarBench(tmp_path)
    try:
        base = b.measure(3.0, None)
        flood = b.measure(
            4.0,
            lambda: h.flooder(
                b.hub,
                "peer",
                [h.keys.car_reference(b.name, 0), h.keys.clock(b.name)],
                [b"\xff\x00garbage", bytes(1000)],
                10_000,
                8.0,
            ),
        )
        refs = b.measure(
            4.0,
            lambda: h.flooder(
                b.hub,
                "peer",
                [h.keys.car_reference(b.name, 0)],
                [],
                1000,
                8.0,
                b.secret,
                decreasing_refs="bench",
            ),
        )
    finally:
        b.close()
    assert base["rate_hz"] > 15.0, base
    # the numbers are the benchmark's; here: the car keeps answering and stays bounded
    assert flood["min_1s_rate_hz"] > 8.0, flood
    assert flood["rss_peak_mb"] - base["rss_before_mb"] < 100.0, flood
    assert refs["rss_peak_mb"] - base["rss_before_mb"] < 100.0, refs
