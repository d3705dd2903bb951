"""services.service_main.serve: the shared end of every service's main, on a real zenoh session."""

from __future__ import annotations

import logging
import sys

import pytest
import zenoh

from carpush_common.errors import CarpushError
from services import service_main, transport
from services.service_main import serve

LOG = logging.getLogger("test.serve")


class Toy:
    """A service that records what serve did with it; its run raises ``error`` when given."""

    def __init__(self, session: zenoh.Session, error: Exception | None = None) -> None:
        self.session = session
        self.error = error
        self.ran = self.closed = 0

    def run(self, stop: transport.StopFlag) -> None:
        self.ran += 1
        self.session.put("carpush/toy/ran", b"1")  # the session is open while it runs
        if self.error is not None:
            raise self.error

    def close(self) -> None:
        self.closed += 1


def _cfg() -> zenoh.Config:
    return transport.build_config(mode="peer", listen=["tcp/127.0.0.1:0"])


@pytest.mark.parametrize("error", [None, CarpushError("the toy broke")])
def test_serve_runs_summarises_before_closing_once(
    error: Exception | None, caplog: pytest.LogCaptureFixture
) -> None:
    built: list[Toy] = []
    summaries: list[int] = []  # how often the toy was closed when its summary ran

    def build(session: zenoh.Session) -> Toy:
        built.append(Toy(session, error))
        return built[-1]

    with caplog.at_level(logging.INFO, logger=LOG.name):
        code = serve(
            _cfg(),
            transport.StopFlag(),
            LOG,
            "the toy",
            build,
            lambda t: summaries.append(t.closed),
        )
    assert code == (0 if error is None else 1)
    assert len(built) == 1 and built[0].ran == 1 and built[0].closed == 1
    assert summaries == [0]
    assert ("the toy failed: the toy broke" in caplog.text) == (error is not None)


def test_a_service_that_cannot_be_built_exits_1(caplog: pytest.LogCaptureFixture) -> None:
    def build(session: zenoh.Session) -> Toy:
        raise CarpushError("no scenario")

    with caplog.at_level(logging.ERROR, logger=LOG.name):
        assert serve(_cfg(), transport.StopFlag(), LOG, "car 3", build) == 1
    assert "cannot start car 3: no scenario" in caplog.text


def test_a_bug_propagates_after_the_service_is_closed() -> None:
    built: list[Toy] = []

    def build(session: zenoh.Session) -> Toy:
        built.append(Toy(session, RuntimeError("a bug")))
        return built[-1]

    with pytest.raises(RuntimeError, match="a bug"):
        serve(_cfg(), transport.StopFlag(), LOG, "the toy", build)
    assert built[0].closed == 1


def test_services_hand_the_gil_on_sooner_and_a_bad_override_keeps_the_default(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    before = sys.getswitchinterval()
    log = logging.getLogger("test_switch_interval")
    try:
        monkeypatch.delenv(service_main.SWITCH_ENV, raising=False)
        assert service_main.set_switch_interval(log) == service_main.SWITCH_INTERVAL
        assert sys.getswitchinterval() == pytest.approx(service_main.SWITCH_INTERVAL)
        monkeypatch.setenv(service_main.SWITCH_ENV, "0.005")
        assert service_main.set_switch_interval(log) == 0.005
        for bad in ("fast", "0", "-1", "nan"):
            monkeypatch.setenv(service_main.SWITCH_ENV, bad)
            with caplog.at_level(logging.WARNING):
                assert service_main.set_switch_interval(log) == service_main.SWITCH_INTERVAL
            assert service_main.SWITCH_ENV in caplog.text
    finally:
        sys.setswitchinterval(before)
