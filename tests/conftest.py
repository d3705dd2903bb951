"""Test tiers and the shared fixtures (helpers: tests/support.py; the fake session:
tests/fake_zenoh.py).

Every test gets exactly one tier marker (docs/testing.md):

- ``unit``: the pure core; no zenoh session, no subprocess (enforced: a unit test that opens a
  session or starts a process fails and says which marker it needs);
- ``integration``: real zenoh on 127.0.0.1, real MuJoCo, one service or a few processes, fast;
- ``e2e``: whole fleets, ``carpush run``, ROS graphs, long runs (``slow`` is the same tier,
  kept as its alias: ``pytest -m slow`` selects it as before).

A test marked ``e2e`` or ``slow`` (itself, its class or its module) is ``e2e`` (and ``slow``); one
marked ``integration`` or ``unit`` keeps that; any other is ``integration`` when its module
imports zenoh, subprocess, multiprocessing, MuJoCo or the simulator (carpush_common.sim), or it
uses a fixture below that opens a session, and ``unit`` otherwise. The default run
(pyproject.toml: ``-m 'not e2e'``) is unit plus integration.
"""

from __future__ import annotations

import os
import subprocess
import types
from collections.abc import Iterator

import pytest
import zenoh
from hypothesis import settings

from tests.fake_zenoh import FakeSession
from tests.support import open_hub, open_peer

# a property test's example may take longer than hypothesis's 200 ms deadline when other work
# shares the 2 cores: DeadlineExceeded is then noise, not a finding (no timing assertions).
# Derandomized: every run (CI's included) tries the same examples, so a run's verdict is the
# code's, not the draw's; HYPOTHESIS_PROFILE=explore draws fresh examples to hunt for new cases
settings.register_profile("carpush", deadline=None, derandomize=True)
settings.register_profile("explore", deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "carpush"))

TIERS = ("unit", "integration", "e2e")
# a module that imports one of these (or anything from them) talks to processes or the world
INTEGRATION_ROOTS = frozenset({"zenoh", "subprocess", "multiprocessing", "mujoco"})
INTEGRATION_PREFIXES = ("carpush_common.sim",)
# fixtures that open real sessions
INTEGRATION_FIXTURES = frozenset({"hub", "hub_and_peer"})


def _talks_to_the_world(module: types.ModuleType | None) -> bool:
    if module is None:
        return False
    for value in vars(module).values():
        if isinstance(value, types.ModuleType):
            name = value.__name__
        else:
            name = getattr(value, "__module__", None) or ""
            if not isinstance(name, str):
                continue
        if name.split(".")[0] in INTEGRATION_ROOTS or name.startswith(INTEGRATION_PREFIXES):
            return True
        if getattr(value, "talks_to_the_world", False) is True:  # tests.support's helpers
            return True
    return False


def tier_of(item: pytest.Item) -> str:
    """The tier of ``item`` (module docstring)."""
    if item.get_closest_marker("e2e") or item.get_closest_marker("slow"):
        return "e2e"
    for tier in ("integration", "unit"):
        if item.get_closest_marker(tier):
            return tier
    fixtures = set(getattr(item, "fixturenames", ()))
    if fixtures & INTEGRATION_FIXTURES or _talks_to_the_world(getattr(item, "module", None)):
        return "integration"
    return "unit"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        tier = tier_of(item)
        item.user_properties.append(("tier", tier))
        if not item.get_closest_marker(tier):
            item.add_marker(getattr(pytest.mark, tier))
        if tier == "e2e" and not item.get_closest_marker("slow"):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(autouse=True)
def _unit_stays_in_process(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """A unit test may open no zenoh session and start no process."""
    if request.node.get_closest_marker("unit") is None:
        return
    where = request.node.nodeid

    def refuse(what: str) -> object:
        def refused(*args: object, **kwargs: object) -> None:
            raise AssertionError(
                f"{where} is a unit test but {what}: mark it @pytest.mark.integration "
                "(tests/conftest.py)"
            )

        return refused

    monkeypatch.setattr(zenoh, "open", refuse("opens a zenoh session"))
    monkeypatch.setattr(subprocess.Popen, "__init__", refuse("starts a process"))


@pytest.fixture
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    """A real zenoh session listening on a free port of 127.0.0.1, and its endpoint."""
    session, endpoint = open_hub()
    with session:
        yield session, endpoint


@pytest.fixture
def hub_and_peer() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two real zenoh sessions on 127.0.0.1: a listening hub and a peer connected to it."""
    hub_session, endpoint = open_hub()
    with hub_session, open_peer(endpoint) as peer:
        yield hub_session, peer


@pytest.fixture
def fake_session() -> Iterator[FakeSession]:
    """An in-process stand-in for a zenoh session (tests/fake_zenoh.py)."""
    with FakeSession() as session:
        yield session
