"""Key expressions: layout, validation, parsing, and that data and liveliness never overlap."""

from __future__ import annotations

import pytest

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys


def test_layout() -> None:
    assert keys.car_cmd("f1", 2) == "carpush/f1/car/2/cmd"
    assert keys.car_state("f1", 0) == "carpush/f1/car/0/state"
    assert keys.car_state_all("f1") == "carpush/f1/car/*/state"
    assert keys.object_state("f1") == "carpush/f1/object/state"
    assert keys.clock("f1") == "carpush/f1/clock"
    assert keys.mission("f1") == "carpush/f1/mission"
    assert keys.alive_car("f1", 3) == "carpush-alive/f1/car/3"
    assert keys.alive_sim("f1") == "carpush-alive/f1/sim"


def test_all_keys_are_distinct_and_under_their_roots() -> None:
    fleet = "abc"
    data = [
        keys.car_state(fleet, 1),
        keys.car_cmd(fleet, 1),
        keys.car_reference(fleet, 1),
        keys.car_status(fleet, 1),
        keys.object_state(fleet),
        keys.clock(fleet),
        keys.clock_ack(fleet),
        keys.estop(fleet),
        keys.mission(fleet),
        keys.mission_status(fleet),
        keys.sim_reset(fleet),
        keys.sim_stats(fleet),
    ]
    alive = [keys.alive_car(fleet, 1), keys.alive_sim(fleet), keys.alive_coordinator(fleet)]
    assert len(set(data + alive)) == len(data) + len(alive)
    assert all(k.startswith("carpush/abc/") for k in data)
    assert all(k.startswith("carpush-alive/abc/") for k in alive)


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x" * 65, "spa ce", "$"])
def test_bad_fleet_names_are_refused(bad: str) -> None:
    with pytest.raises(CarpushError, match="fleet name"):
        keys.car_cmd(bad, 0)


@pytest.mark.parametrize("bad", [-1, True, 1.5])
def test_bad_car_ids_are_refused(bad: object) -> None:
    with pytest.raises(CarpushError, match="car id"):
        keys.car_cmd("f", bad)  # type: ignore[arg-type]


def test_parse_car_ids_and_tokens() -> None:
    assert keys.car_id_of("f", keys.car_cmd("f", 12)) == 12
    assert keys.car_id_of("f", keys.alive_car("f", 0)) == 0
    assert keys.car_id_of("f", keys.car_cmd("g", 12)) is None
    assert keys.car_id_of("f", "carpush/f/car/x/cmd") is None
    assert keys.car_id_of("f", "carpush/f/car/01/cmd") is None
    assert keys.service_of_token("f", keys.alive_car("f", 4)) == "car/4"
    assert keys.service_of_token("f", keys.alive_sim("f")) == "sim"
    assert keys.service_of_token("f", keys.alive_coordinator("f")) == "coordinator"
    assert keys.service_of_token("f", keys.car_cmd("f", 4)) is None
    assert keys.service_of_token("f", "carpush-alive/f/car/4/extra") is None
    assert keys.service_of_token("f", keys.alive_driver("f", 3)) == "driver/3"
    assert keys.service_of_token("f", "carpush-alive/f/driver/03") is None
    assert keys.service_of_token("f", "carpush-alive/f/driver/x") is None
