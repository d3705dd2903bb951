"""The per-phase time profile behind the per-tick breakdown (carpush_common/fleet/tick_profile.py)."""

from __future__ import annotations

import threading
import time

from carpush_common.fleet.tick_profile import TickProfile, per_tick_ms


def test_phases_sum_across_threads_and_per_tick_takes_the_difference() -> None:
    profile = TickProfile()
    profile.add("seal", 0.001)
    before = profile.snapshot()

    def work() -> None:
        for _ in range(1000):
            profile.add("seal", 0.000002)
            profile.count("ticks")

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    with profile.phase("mppi"):
        time.sleep(0.01)  # the timed work itself, not a wait for something
    after = profile.snapshot()
    assert after["counts"]["ticks"] == 4000
    ms = per_tick_ms(before, after, ticks=4000)
    assert abs(ms["seal"] - 0.002) < 1e-9  # 4000 x 2 us over 4000 ticks, the first ms left out
    assert 0.01 / 4000 * 1e3 <= ms["mppi"] < 1.0 / 4000 * 1e3
    assert per_tick_ms(before, after, ticks=0) == {}
