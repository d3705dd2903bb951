"""The simulator's command gate and settle rule without a network (carpush_common/sim/lockstep.py)."""

from __future__ import annotations

import pytest

from carpush_common.config import CarModel
from carpush_common.errors import SimulationError
from carpush_common.sim.lockstep import CommandGate, SettleRule, states_are_current

CAR = CarModel()


def test_lockstep_commands_count_only_for_their_tick_and_are_clipped() -> None:
    g = CommandGate(3, CAR, watchdog=0.15)
    g.command(0, 7, 5.0, -1.0, now=0.0)  # beyond the limits
    g.command(1, 6, 0.3, 0.1, now=0.0)  # an old tick
    assert g.late(7, [0, 1, 2]) == [1, 2] and not g.answered(7, [0, 1])
    cmds, seen = g.commands(7, 0.0, live=[0, 1], drive=True, lockstep=True)
    assert cmds[0].tolist() == [CAR.max_speed, -CAR.max_steer]
    assert cmds[1].tolist() == [0.0, 0.0] and cmds[2].tolist() == [0.0, 0.0]
    assert (seen.on_time, seen.missed, seen.stale) == (1, 1, 2)
    assert g.answered(7, [0])


def test_real_time_commands_count_while_fresh() -> None:
    g = CommandGate(2, CAR, watchdog=0.15)
    g.command(0, 1, 0.3, 0.0, now=10.0)
    assert g.commands(5, 10.14, [0], True, lockstep=False)[0][0, 0] == 0.3
    assert g.commands(5, 10.16, [0], True, lockstep=False)[0][0, 0] == 0.0


def test_nothing_drives_while_the_drive_gate_says_no() -> None:
    g = CommandGate(2, CAR, watchdog=0.15)
    g.command(0, 3, 0.3, 0.0, now=0.0)
    g.command(1, 3, 0.3, 0.0, now=0.0)
    cmds, seen = g.commands(3, 0.0, [0, 1], drive=False, lockstep=True)
    assert not cmds.any() and seen.stale == 0
    g.clear()
    assert g.latest(0) is None
    with pytest.raises(SimulationError):
        g.command(2, 0, 0.0, 0.0, 0.0)


def test_after_a_stop_the_sim_settles_the_cars_then_idles() -> None:
    r = SettleRule(limit=10.0)
    assert r.decide(False, 0.0, [0.3, 0.3]) == "run"
    assert r.decide(True, 1.0, [0.3, 0.1]) == "settle"
    assert r.decide(True, 1.05, [0.01, 0.0]) == "idle" and not r.gave_up
    # cars that never settle: at most 10 s of sim time, then it gives up
    assert r.decide(True, 5.0, [0.5]) == "settle"
    assert r.decide(True, 11.0, [0.5]) == "idle" and r.gave_up
    assert r.decide(False, 12.0, [0.5]) == "run" and not r.gave_up


def test_states_from_before_a_reset_are_not_current() -> None:
    # a trial ended by a stop at tick 480 left its states behind; the reset (epoch 2) restarts
    # the ticks: the clock says tick 0 while the object's last state says 480
    assert not states_are_current(2, 0, 2, [480, 480, 480], 3)
    assert states_are_current(2, 0, 2, [0, 0, 0], 3)
    assert not states_are_current(1, 0, 2, [0, 0, 0], 3)  # the clock from before the reset
    assert not states_are_current(2, 3, 2, [3, 3], 3)  # a car's state missing
    assert states_are_current(2, 5, 2, [4, 5, 5], 3)  # one tick behind is current
