"""The onboard adapter over real zenoh (127.0.0.1, multicast off) with the loopback car.

The test session plays the coordinator (a 20 Hz mission heartbeat) and the controller.
Commands in -> states out, stale commands -> zero speed within the timeout, e-stop -> zeros on
the safety input until the coordinator's release, malformed payloads dropped and counted while
the adapter runs, the world bridge's clock, object state and resets. The ``carpush mushr`` processes and
deploy/onboard.sh are tested in test_onboard_deploy.py.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import pytest
import zenoh

from carpush_common.config import CarModel
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.onboard.driver import ObjectTracker, OnboardParams
from services import mushr_adapter, transport
from services.mushr_adapter import MushrAdapter, WorldBridge
from services.mushr_loopback import LoopbackCar, StaticPose
from tests.support import open_hub, open_peer, wait_until

FLEET = "onboard-test"
ROOT = Path(__file__).resolve().parents[2]
LOG = logging.getLogger("test_onboard_zenoh")


@dataclass
class Bench:
    """A hub, the adapter (own session, own thread) and a test session, all on 127.0.0.1."""

    hub: str
    test: zenoh.Session
    adapter: MushrAdapter
    car: LoopbackCar
    states: list[msg.CarState] = field(default_factory=list)
    tick: int = 0
    lease: int = 1  # the mission lease the test's heartbeat names (0: no heartbeat)

    def heartbeat_loop(self, stop: threading.Event) -> None:
        seq = 0
        while not stop.wait(0.05):
            if self.lease:
                hb = msg.MissionHeartbeat(mission="bench", lease=self.lease, seq=seq)
                self.test.put(keys.mission_heartbeat(FLEET), hb.encode())
                seq += 1

    def clock(self) -> None:
        self.test.put(
            keys.clock(FLEET),
            msg.ClockTick(
                tick=self.tick, t=0.05 * self.tick, period=0.05, mode="realtime"
            ).encode(),
        )
        self.tick += 1

    def command(self, speed: float, steer: float = 0.0, car: int = 0) -> None:
        self.test.put(
            keys.car_cmd(FLEET, 0),
            msg.CarCommand(car=car, tick=self.tick, speed=speed, steer=steer).encode(),
        )

    def estop(self, engaged: bool) -> None:
        """Engage (anyone), or release as the coordinator does: for a new mission's lease."""
        if engaged:
            stop = msg.EmergencyStop(source="test", reason="bench", t=0.0)
            self.test.put(keys.estop(FLEET), stop.encode())
            return
        self.lease += 1
        release = msg.EmergencyStop(
            source="coordinator", reason="bench", t=0.0, engaged=False, lease=self.lease
        )
        self.test.put(keys.estop_release(FLEET), release.encode())

    def drive(self, speed: float, seconds: float, steer: float = 0.0) -> float:
        """Clock and command at 20 Hz for ``seconds``; the monotonic time of the last command."""
        end = time.monotonic() + seconds
        last = time.monotonic()
        while time.monotonic() < end:
            self.clock()
            self.command(speed, steer)
            last = time.monotonic()
            time.sleep(0.05)
        return last

    def applied_since(self, t0: float) -> list[tuple[float, float, float, str]]:
        return [a for a in list(self.car.applied) if a[0] >= t0]


@pytest.fixture
def bench() -> Iterator[Bench]:
    hub, hub_ep = open_hub()
    with hub, open_peer(hub_ep) as a_session, open_peer(hub_ep) as test:
        car_model = CarModel()
        car = LoopbackCar(car_model, start=(1.0, 0.5, 0.0))
        adapter = MushrAdapter(a_session, FLEET, 0, car_model, OnboardParams(), car, LOG)
        b = Bench(hub_ep, test, adapter, car)

        def on_state(sample: zenoh.Sample) -> None:
            b.states.append(msg.CarState.decode(transport.payload_bytes(sample)))

        sub = test.declare_subscriber(keys.car_state(FLEET, 0), on_state)
        stop = transport.StopFlag()
        thread = threading.Thread(target=adapter.run, args=(stop,), daemon=True)
        thread.start()
        beating = threading.Thread(target=b.heartbeat_loop, args=(stop.event,), daemon=True)
        beating.start()
        wait_until(lambda: adapter.driver.mission == "bench", 5.0)

        # discovery: wait until a clock tick comes back as a state (no fixed sleep)
        def answered() -> bool:
            b.clock()
            return bool(b.states)

        wait_until(answered, 5.0)
        try:
            yield b
        finally:
            stop.event.set()
            thread.join(timeout=2.0)
            beating.join(timeout=2.0)
            sub.undeclare()
            adapter.close()


def test_commands_in_states_out_at_the_rear_axle(bench: Bench) -> None:
    bench.states.clear()
    bench.drive(0.4, 1.0)
    wait_until(lambda: len(bench.states) >= 15, 2.0)
    s = bench.states[-1]
    assert s.car == 0 and s.tick >= 15
    assert s.speed == pytest.approx(0.4, abs=0.02)  # the loopback's odometry
    true_x, true_y, _true_th = bench.car.pose()
    # state lags the true pose by at most a few control periods of driving at 0.4 m/s
    assert math.hypot(s.pose[0] - true_x, s.pose[1] - true_y) < 0.05
    assert s.pose[1] == pytest.approx(0.5, abs=1e-6) and s.pose[2] == pytest.approx(0.0, abs=1e-6)
    # driven about 0.4 m/s * (1 s - 0.16 s of accelerating) forward from x = 1.0
    assert 1.25 < true_x < 1.45
    ticks = [st.tick for st in bench.states]
    assert ticks == sorted(ticks) and len(set(ticks)) == len(ticks)  # one state per clock tick
    assert bench.adapter.drops.total == 0


def test_stale_commands_mean_zero_speed_within_the_timeout(bench: Bench) -> None:
    last = bench.drive(0.5, 0.6)
    timeout = bench.adapter.driver.params.command_timeout
    wait_until(lambda: bench.adapter.driver.counters.stale_outputs > 0, 1.0)
    wait_until(lambda: bench.car.speed() == 0.0, 2.0)
    zeros = [a for a in bench.applied_since(last) if a[3] == "navigation" and a[1] == 0.0]
    assert zeros, "the adapter never commanded zero speed"
    delay = zeros[0][0] - last
    # the command leaves ``last`` a little later than measured; the car samples every 10 ms
    assert timeout - 0.02 < delay < timeout + 0.1, delay
    moving = [a for a in bench.applied_since(last) if a[0] < last + timeout - 0.02]
    assert moving and all(a[1] == 0.5 for a in moving)  # fresh until the timeout


def test_estop_zeros_on_the_safety_input_until_released(bench: Bench) -> None:
    bench.drive(0.5, 0.4)
    t_stop = time.monotonic()
    bench.estop(True)
    wait_until(lambda: bench.adapter.driver.estopped, 1.0)
    t_keep = bench.drive(0.5, 0.5)  # a controller that keeps commanding
    safety = [a for a in bench.applied_since(t_stop) if a[3] == "safety"]
    # zenoh hop, wake-up and the car's 10 ms step; generous for two loaded cores (0.13 s seen)
    assert safety and safety[0][0] - t_stop < 0.25, safety[0][0] - t_stop
    assert all(a[1] == 0.0 and a[2] == 0.0 for a in safety)
    after = [a for a in bench.applied_since(safety[0][0]) if a[0] <= t_keep]
    assert all(a[3] == "safety" and a[1] == 0.0 for a in after)  # safety outranks navigation
    wait_until(lambda: bench.car.speed() == 0.0, 1.0)
    bench.estop(False)
    wait_until(lambda: not bench.adapter.driver.estopped, 1.0)
    wait_until(lambda: bench.adapter.driver.mission == "bench", 1.0)  # the new lease
    t_release = time.monotonic()
    bench.drive(0.3, 0.5)
    assert bench.car.speed() == pytest.approx(0.3, abs=0.02)
    assert any(a[3] == "navigation" and a[1] == 0.3 for a in bench.applied_since(t_release))
    assert bench.adapter.driver.counters.estops == 1


def test_malformed_payloads_are_dropped_counted_and_the_adapter_keeps_running(
    bench: Bench,
) -> None:
    t = bench.test
    nan_cmd = msgpack.packb(
        {
            "v": 1,
            "type": "car_command",
            "car": 0,
            "tick": 0,
            "speed": math.nan,
            "steer": 0.0,
            "compute_s": 0.0,
        }
    )
    bad = [
        (keys.car_cmd(FLEET, 0), b"\xc1garbage"),
        (keys.car_cmd(FLEET, 0), nan_cmd),
        (
            keys.car_cmd(FLEET, 0),
            msg.ClockTick(tick=1, t=0.0, period=0.05, mode="realtime").encode(),
        ),
        (keys.estop(FLEET), b""),
        (keys.clock(FLEET), b"\x93\x01\x02\x03"),
    ]
    for key, payload in bad:
        t.put(key, payload)
    bench.command(0.4, car=3)  # valid message, wrong car for this key
    wait_until(
        lambda: bench.adapter.drops.total == len(bad) + 1,
        2.0,
        what=lambda: bench.adapter.drops.by_key(),
    )
    assert bench.adapter.drops.by_key()[keys.car_cmd(FLEET, 0)] == 4
    assert bench.adapter.driver.counters.commands == 0  # none of them reached the car
    bench.states.clear()
    bench.drive(0.4, 0.5)
    assert bench.car.speed() == pytest.approx(0.4, abs=0.02)
    assert bench.states and bench.adapter.driver.counters.commands >= 8


def test_world_bridge_clock_object_state_resets_and_tokens() -> None:
    test, ep = open_hub()
    with test, open_peer(ep) as w_session:
        watch = transport.LivelinessWatch(test, FLEET)
        ticks: list[msg.ClockTick] = []
        objects: list[msg.ObjectState] = []
        subs = [
            test.declare_subscriber(
                keys.clock(FLEET),
                lambda s: ticks.append(msg.ClockTick.decode(transport.payload_bytes(s))),
            ),
            test.declare_subscriber(
                keys.object_state(FLEET),
                lambda s: objects.append(msg.ObjectState.decode(transport.payload_bytes(s))),
            ),
        ]
        world = WorldBridge(
            w_session, FLEET, 0.05, ObjectTracker(), StaticPose((2.0, 0.0, 0.3)), LOG
        )
        stop = transport.StopFlag()
        thread = threading.Thread(target=world.run, args=(stop,), daemon=True)
        thread.start()
        try:
            assert not watch.wait_for(["sim"], 5.0)  # the coordinator's requirement
            wait_until(lambda: len(ticks) >= 12, 5.0)
            t0 = time.monotonic()
            n0 = len(ticks)
            wait_until(lambda: len(ticks) >= n0 + 20, 3.0)
            rate = 20 / (time.monotonic() - t0)
            assert 15.0 < rate < 25.0, rate  # 20 Hz
            recent = ticks[-10:]
            assert all(c.mode == "realtime" and c.period == 0.05 for c in recent)
            assert all(b.tick > a.tick for a, b in itertools.pairwise(recent))
            assert all(c.t == pytest.approx(c.tick * 0.05) for c in recent)
            o = objects[-1]
            assert o.pose == pytest.approx((2.0, 0.0, 0.3)) and o.twist == pytest.approx((0, 0, 0))
            replies = list(
                test.get(
                    keys.sim_reset(FLEET), payload=msg.ResetRequest(seed=3).encode(), timeout=5.0
                )
            )
            assert replies and replies[0].ok is not None
            clock = msg.ClockTick.decode(bytes(replies[0].ok.payload.to_bytes()))
            assert clock.epoch == 1 and clock.tick == 0
            wait_until(lambda: ticks[-1].epoch == 1, 2.0)
            bad = list(test.get(keys.sim_reset(FLEET), payload=b"nonsense", timeout=5.0))
            reply = bad[0].ok
            assert reply is not None
            ack = msg.Ack.decode(bytes(reply.payload.to_bytes()))
            assert not ack.ok and "malformed" in ack.reason
            assert world.drops.total == 1
        finally:
            stop.event.set()
            thread.join(timeout=2.0)
            world.close()
            for s in subs:
                s.undeclare()
        wait_until(lambda: not watch.is_alive("sim"), 2.0)
        watch.close()


@pytest.mark.parametrize("flag", ["--cmd-topic", "--safety-topic"])
def test_a_car_without_a_mux_input_topic_is_refused_before_any_backend(
    flag: str, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.ERROR):
        rc = mushr_adapter.main(["--id", "0", "--backend", "ros1", flag, ""])
    assert rc == 2
    assert "must both name a topic" in caplog.text
