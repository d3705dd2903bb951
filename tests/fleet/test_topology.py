"""The fleet's table (carpush_common/fleet/topology.py) against what is built from it or beside it:
the messages it names, the key builders, the access plan and the real fleet's grants."""

from __future__ import annotations

import inspect

import pytest

from carpush_common.fleet import keys, membership, security, topology
from carpush_common.fleet import messages as msg

FLEET = "lab"


def _data_builders() -> dict[str, str]:
    """Every data-key builder of keys.py with the key it makes (car 3 for per-car ones), below
    the fleet root; wildcard and liveliness builders left out."""
    out = {}
    root = keys.fleet_root(FLEET) + "/"
    for name, fn in vars(keys).items():
        if not inspect.isfunction(fn) or fn.__module__ != keys.__name__ or name.startswith("_"):
            continue
        params = list(inspect.signature(fn).parameters)
        if params == ["fleet"]:
            key = fn(FLEET)
        elif params == ["fleet", "car"]:
            key = fn(FLEET, 3)
        else:
            continue
        if key.startswith(root) and "*" not in key:
            out[name] = key[len(root) :]
    return out


def test_every_flow_names_a_message_and_declared_roles() -> None:
    declared = {r.name for r in topology.ROLES}
    for flow in topology.FLOWS:
        for name in (flow.message, flow.reply):
            assert name == "" or isinstance(getattr(msg, name, None), type), (flow.key, name)
        for role in (*flow.senders, *flow.receivers, *flow.sim_only):
            if role == topology.ANY_MEMBER:
                continue
            assert role in declared or role.endswith("/" + topology.EVERY_CAR), (flow.key, role)


def test_every_key_builder_makes_a_key_of_the_table_and_every_key_has_a_builder() -> None:
    built = _data_builders()
    assert "car_cmd" in built and "mission" in built
    for name, rest in built.items():
        assert topology.match(rest), f"keys.{name} makes {rest!r}, which the table lacks"
    made = set(built.values())
    for flow in topology.FLOWS:
        assert flow.key.replace(topology.CAR, "3") in made, f"no builder makes {flow.key!r}"


@pytest.mark.parametrize("flow", topology.FLOWS, ids=lambda f: f"{'?' if f.query else ''}{f.key}")
def test_the_access_plan_is_the_table(flow: topology.Flow) -> None:
    key = f"{keys.fleet_root(FLEET)}/{flow.key.replace(topology.CAR, '2')}"
    senders = {s.replace(topology.CAR, "2") for s in flow.senders}
    if flow.query:
        assert senders <= membership.allowed(FLEET, key, "reply")
        askers = {a for a in flow.receivers}
        assert askers <= membership.allowed(FLEET, key, "query")
    else:
        assert membership.allowed(FLEET, key) == senders


def test_a_real_fleet_grants_what_the_table_says_and_no_simulator_part() -> None:
    g = security.grants(FLEET, 2)
    root = keys.fleet_root(FLEET)
    assert list(g) == security.roles(2)[1:]  # every role but the router, which enforces
    adapter = g["car1-adapter"]
    assert adapter.publish == (f"{root}/car/1/state", f"{root}/estop")
    assert f"{root}/car/1/cmd" in adapter.subscribe and f"{root}/car/0/cmd" not in adapter.subscribe
    assert f"{root}/car/0/state" not in g["world"].publish  # the simulator's own car states
    assert not any("sim/truth" in k for grant in g.values() for k in grant.publish)
    assert f"{root}/sim/reset" not in g["operator"].ask  # only carpush run's launcher resets
    assert g["recorder"].publish == () and g["recorder"].subscribe == (keys.fleet_all(FLEET),)
    assert g["car0-controller"].subscribe[0] == keys.car_state_all(FLEET)
