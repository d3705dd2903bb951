"""Sensing in the real simulator process: the fleet's keys carry measured states, delayed in sim
time in lockstep; the truth keys carry the exact ones (real zenoh, real MuJoCo, real process)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from services import transport

ROOT = Path(__file__).resolve().parents[2]
FLEET = "sensing1"
SPEED = 0.3  # m/s, car 0's command
LATENCY = 0.1  # s
TICKS = 40


def test_lockstep_states_are_measured_with_latency_in_sim_time_and_truth_is_exact() -> None:
    port = transport.free_tcp_port()
    hub = f"tcp/127.0.0.1:{port}"
    cfg = transport.build_config(listen=[hub])
    measured: dict[int, tuple[float, float]] = {}
    truth: dict[int, tuple[float, float]] = {}
    ticks: list[msg.ClockTick] = []
    cv = threading.Condition()
    with zenoh.open(cfg) as session:
        token = session.liveliness().declare_token(keys.alive_car(FLEET, 0))
        coordinator = session.liveliness().declare_token(keys.alive_coordinator(FLEET))
        ack = session.declare_publisher(keys.clock_ack(FLEET))
        heartbeat = session.declare_publisher(keys.mission_heartbeat(FLEET))
        beating = threading.Event()

        def beat() -> None:  # the coordinator's mission lease: without it no command is driven
            seq = 0
            while not beating.wait(0.05):
                heartbeat.put(msg.MissionHeartbeat(mission="sensing", lease=1, seq=seq).encode())
                seq += 1

        beater = threading.Thread(target=beat, daemon=True)
        beater.start()
        cmd = session.declare_publisher(keys.car_cmd(FLEET, 0))

        def on_state(store: dict[int, tuple[float, float]]):
            def cb(sample: zenoh.Sample) -> None:
                m = msg.CarState.decode(sample.payload.to_bytes())
                if m.car == 0:
                    with cv:
                        store[m.tick] = (m.t, m.pose[0])

            return cb

        def on_clock(sample: zenoh.Sample) -> None:
            m = msg.ClockTick.decode(sample.payload.to_bytes())
            with cv:
                if ticks and ticks[-1].tick == m.tick:
                    return  # a re-announced tick
                ticks.append(m)
                cv.notify_all()
            if m.tick < TICKS:
                cmd.put(msg.CarCommand(car=0, tick=m.tick, speed=SPEED, steer=0.0).encode())
                ack.put(msg.TickAck(tick=m.tick, ref_ids=(-1, -1)).encode())

        subs = [
            session.declare_subscriber(keys.car_state(FLEET, 0), on_state(measured)),
            session.declare_subscriber(keys.sim_truth_car(FLEET, 0), on_state(truth)),
            session.declare_subscriber(keys.clock(FLEET), on_clock),
        ]
        sim = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.sim_service",
                str(ROOT / "scenarios" / "case1.toml"),
                "--fleet",
                FLEET,
                "--connect",
                hub,
                "--sensing",
                "mocap",
                "--sensing-latency",
                str(LATENCY),
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        try:
            with cv:
                done = cv.wait_for(lambda: bool(ticks) and ticks[-1].tick >= TICKS, timeout=60.0)
                got_m, got_t = dict(measured), dict(truth)
        finally:
            os.killpg(sim.pid, signal.SIGINT)
            out, _ = sim.communicate(timeout=20)
            beating.set()
            beater.join()
            for s in subs:
                s.undeclare()
            token.undeclare()
            coordinator.undeclare()
        assert done, out[-2000:]
    assert "preset='mocap'" in out and f"latency={LATENCY}" in out
    steady = [k for k in range(20, TICKS) if k in got_m and k in got_t]
    assert len(steady) >= 15
    lag = np.array([got_t[k][1] - got_m[k][1] for k in steady])
    # the measurement is the newest 100 Hz sample at or before t - latency: the car, at 0.3 m/s,
    # has moved on by 0.3 * 0.1 = 3 cm since (plus the 1 mm noise of motion capture)
    assert np.mean(lag) == pytest.approx(SPEED * LATENCY, abs=0.003)
    assert np.all(np.abs(lag - SPEED * LATENCY) < 0.006)
    assert np.std(lag) > 1e-4  # noise: the measurement is not the truth shifted
    # the ticks are 0.05 s of sim time apart however long the wall clock took
    t = np.array([got_t[k][0] for k in steady])
    np.testing.assert_allclose(np.diff(t), 0.05, atol=1e-9)
