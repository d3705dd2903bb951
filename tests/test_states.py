"""The shared vocabularies (carpush_common/states.py) and the values the wire accepts agree."""

from __future__ import annotations

import pytest

from carpush_common import messages, states
from carpush_common.errors import DecodeError


def test_message_vocabularies_are_the_shared_ones() -> None:
    assert messages.MISSION_STATES == states.MISSION_STATES
    assert messages.PHASES == states.PHASES
    assert messages.CLOCK_MODES == states.CLOCK_MODES
    assert messages.CAR_STATES == states.CAR_STATES
    assert set(states.FINISHED_STATES) <= set(states.MISSION_STATES)


@pytest.mark.parametrize("mode", [*states.CLOCK_MODES, "lock_step"])
def test_clock_modes_on_the_wire(mode: str) -> None:
    tick = messages.ClockTick(tick=1, t=0.05, period=0.05, mode=mode)
    if mode in states.CLOCK_MODES:
        assert messages.ClockTick.decode(tick.encode()).mode == mode
    else:
        with pytest.raises(DecodeError):
            messages.ClockTick.decode(tick.encode())
