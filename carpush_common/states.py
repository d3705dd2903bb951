"""The fleet's shared vocabularies: mission states, leg phases, clock modes, car states.

Each is a ``Literal`` type (mypy rejects a comparison or an assignment with a value outside it,
a misspelt ``"pushng"`` included) and a tuple of its values for the wire checks and the CLI.
These are the values the messages carry (carpush_common/messages.py); a vocabulary that only one
module decides on lives next to that module (``onboard.DriveReason``, ``lockstep.SettleDecision``,
``safety.GateState`` ...). Python 3.8 compatible (the onboard adapter imports the messages).
"""

from __future__ import annotations

from typing import Literal, get_args

# A mission (carpush_common.mission.Mission) runs accepted -> positioning -> pushing, with
# repositioning between legs, and ends done or failed; "planning" is reserved for a coordinator
# that reports while it plans.
MissionState = Literal[
    "accepted", "planning", "positioning", "pushing", "repositioning", "done", "failed"
]
# What a car's reference is for: the first approach, a push, a repositioning between legs, or
# holding still.
Phase = Literal["position", "push", "reposition", "hold"]
# lockstep: the simulator steps only when every car's command and the coordinator's ack of a tick
# arrived; realtime: the clock runs on.
ClockMode = Literal["lockstep", "realtime"]
# The car agent's state (carpush_common.car_agent.CarAgent) as its CarStatus reports it.
CarStateName = Literal["idle", "tracking", "holding", "stopped"]

MISSION_STATES: tuple[MissionState, ...] = get_args(MissionState)
FINISHED_STATES: tuple[MissionState, ...] = ("done", "failed")
PHASES: tuple[Phase, ...] = get_args(Phase)
CLOCK_MODES: tuple[ClockMode, ...] = get_args(ClockMode)
CAR_STATES: tuple[CarStateName, ...] = get_args(CarStateName)
