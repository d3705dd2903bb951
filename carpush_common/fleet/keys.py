"""Every Zenoh key expression of a fleet, built by small functions (never formatted inline).

Data lives under ``carpush/<fleet>/...``; liveliness tokens live under a separate root,
``carpush-alive/<fleet>/...``, so that a wildcard subscription on the data never matches a token
and a token query never matches data. Strings only: nothing here imports zenoh.

| key | message | publisher |
| --- | --- | --- |
| ``carpush/<fleet>/car/<id>/state`` | CarState | sim |
| ``carpush/<fleet>/car/<id>/cmd`` | CarCommand | car ``id`` |
| ``carpush/<fleet>/car/<id>/reference`` | SegmentReference | coordinator |
| ``carpush/<fleet>/car/<id>/status`` | CarStatus | car ``id`` |
| ``carpush/<fleet>/object/state`` | ObjectState | sim |
| ``carpush/<fleet>/clock`` | ClockTick | sim |
| ``carpush/<fleet>/clock/ack`` | TickAck | coordinator |
| ``carpush/<fleet>/estop`` | EmergencyStop (engage) | coordinator, adapters, operator (``carpush estop``) |
| ``carpush/<fleet>/estop/release`` | EmergencyStop release | coordinator only, when it starts a mission |
| ``carpush/<fleet>/mission/heartbeat`` | MissionHeartbeat (names the live mission) | coordinator |
| ``carpush/<fleet>/coordinator/leader`` | LeaderClaim (one coordinator per fleet) | every coordinator |
| ``carpush/<fleet>/mission`` | MissionRequest (query) / MissionStatus (reply) | coordinator |
| ``carpush/<fleet>/mission/status`` | MissionStatus (also the reply to a query there) | coordinator |
| ``carpush/<fleet>/sim/reset`` | ResetRequest (query) / ClockTick of the new state, or Ack refusing (reply) | sim |
| ``carpush/<fleet>/sim/stats`` | query / SimStats (reply) | sim |
| ``carpush/<fleet>/sim/truth/car/<id>`` | CarState, the simulator's exact state (scoring only) | sim |
| ``carpush/<fleet>/sim/truth/object`` | ObjectState, the simulator's exact state (scoring only) | sim |
| ``carpush-alive/<fleet>/car/<id>``, ``.../sim``, ``.../coordinator`` | liveliness | each |
| ``carpush-alive/<fleet>/driver/<id>`` | liveliness | ``carpush mushr`` on a real car |

The car and object states on ``car/<id>/state`` and ``object/state`` are what the fleet *measures*
(the simulator passes its exact poses through ``carpush_common.sim.sensing``); the exact ones go to
``sim/truth/...`` for the launcher and recorder to score with. No controller or coordinator reads
them.

``.../sim`` is declared by the simulator, or on a real fleet by ``carpush mushr --world``.
"""

from __future__ import annotations

import re

from carpush_common.errors import CarpushError

ROOT = "carpush"
ALIVE_ROOT = "carpush-alive"
_FLEET_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def check_fleet(fleet: str) -> str:
    """The fleet name, if it is 1-64 characters of [A-Za-z0-9_-]; raises CarpushError otherwise."""
    if not isinstance(fleet, str) or not _FLEET_RE.match(fleet):
        raise CarpushError(f"fleet name {fleet!r} must be 1-64 characters of [A-Za-z0-9_-]")
    return fleet


def _car(car: int) -> str:
    if isinstance(car, bool) or not isinstance(car, int) or car < 0:
        raise CarpushError(f"car id must be a non-negative integer, got {car!r}")
    return str(car)


def fleet_root(fleet: str) -> str:
    return f"{ROOT}/{check_fleet(fleet)}"


def fleet_all(fleet: str) -> str:
    """Every data key of the fleet (for recorders and tests)."""
    return f"{fleet_root(fleet)}/**"


def car_state(fleet: str, car: int) -> str:
    return f"{fleet_root(fleet)}/car/{_car(car)}/state"


def car_state_all(fleet: str) -> str:
    return f"{fleet_root(fleet)}/car/*/state"


def car_cmd(fleet: str, car: int) -> str:
    return f"{fleet_root(fleet)}/car/{_car(car)}/cmd"


def car_cmd_all(fleet: str) -> str:
    return f"{fleet_root(fleet)}/car/*/cmd"


def car_reference(fleet: str, car: int) -> str:
    return f"{fleet_root(fleet)}/car/{_car(car)}/reference"


def car_status(fleet: str, car: int) -> str:
    return f"{fleet_root(fleet)}/car/{_car(car)}/status"


def car_status_all(fleet: str) -> str:
    return f"{fleet_root(fleet)}/car/*/status"


def object_state(fleet: str) -> str:
    return f"{fleet_root(fleet)}/object/state"


def clock(fleet: str) -> str:
    return f"{fleet_root(fleet)}/clock"


def clock_ack(fleet: str) -> str:
    return f"{fleet_root(fleet)}/clock/ack"


def estop(fleet: str) -> str:
    return f"{fleet_root(fleet)}/estop"


def estop_release(fleet: str) -> str:
    """Releases of the latched emergency stop: only the coordinator publishes here."""
    return f"{fleet_root(fleet)}/estop/release"


def mission_heartbeat(fleet: str) -> str:
    """The coordinator's heartbeat naming the live mission (the cars' mission lease)."""
    return f"{fleet_root(fleet)}/mission/heartbeat"


def coordinator_leader(fleet: str) -> str:
    """The well-known key every coordinator claims the fleet's lead on (docs/safety.md)."""
    return f"{fleet_root(fleet)}/coordinator/leader"


def mission(fleet: str) -> str:
    return f"{fleet_root(fleet)}/mission"


def mission_status(fleet: str) -> str:
    return f"{fleet_root(fleet)}/mission/status"


def sim_reset(fleet: str) -> str:
    return f"{fleet_root(fleet)}/sim/reset"


def sim_stats(fleet: str) -> str:
    return f"{fleet_root(fleet)}/sim/stats"


def sim_truth_car(fleet: str, car: int) -> str:
    """The simulator's exact state of car ``car`` (ground truth, for scoring only)."""
    return f"{fleet_root(fleet)}/sim/truth/car/{_car(car)}"


def sim_truth_car_all(fleet: str) -> str:
    return f"{fleet_root(fleet)}/sim/truth/car/*"


def sim_truth_all(fleet: str) -> str:
    """Every exact state a simulator publishes (``sim/truth/**``)."""
    return f"{fleet_root(fleet)}/sim/truth/**"


def sim_truth_object(fleet: str) -> str:
    """The simulator's exact object state (ground truth, for scoring only)."""
    return f"{fleet_root(fleet)}/sim/truth/object"


def alive_root(fleet: str) -> str:
    return f"{ALIVE_ROOT}/{check_fleet(fleet)}"


def alive_all(fleet: str) -> str:
    """Every liveliness token of the fleet."""
    return f"{alive_root(fleet)}/**"


def alive_car(fleet: str, car: int) -> str:
    return f"{alive_root(fleet)}/car/{_car(car)}"


def alive_driver(fleet: str, car: int) -> str:
    """Token of car ``car``'s onboard adapter (``carpush mushr``) on a real fleet."""
    return f"{alive_root(fleet)}/driver/{_car(car)}"


def alive_sim(fleet: str) -> str:
    return f"{alive_root(fleet)}/sim"


def alive_coordinator(fleet: str) -> str:
    return f"{alive_root(fleet)}/coordinator"


def car_id_of(fleet: str, key: str) -> int | None:
    """The car id in a per-car data key or car liveliness token of ``fleet``; None if not one."""
    for root in (fleet_root(fleet) + "/car/", alive_root(fleet) + "/car/"):
        if key.startswith(root):
            part = key[len(root) :].split("/", 1)[0]
            if part.isdigit() and (part == "0" or not part.startswith("0")):
                return int(part)
    return None


def service_of_token(fleet: str, key: str) -> str | None:
    """ "sim", "coordinator", "car/<id>" or "driver/<id>" for a token of ``fleet``; else None."""
    root = alive_root(fleet) + "/"
    if not key.startswith(root):
        return None
    rest = key[len(root) :]
    if rest in ("sim", "coordinator"):
        return rest
    if rest.startswith("driver/"):
        part = rest[len("driver/") :]
        if part.isdigit() and (part == "0" or not part.startswith("0")):
            return rest
        return None
    car = car_id_of(fleet, key)
    return f"car/{car}" if car is not None and rest == f"car/{car}" else None
