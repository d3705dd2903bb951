"""The end every long-running service's ``main`` shares: open the session, build, run, close.

A service's ``main`` parses its flags, sets up logging and the stop flag and loads its
configuration (exit code 2 on a CarpushError there); :func:`serve` does the rest the same way for
the simulator, the car controllers, the coordinator and the onboard adapter: exit code 1 when the
service cannot be built or its run fails with a CarpushError (logged, no traceback), 0 after a
stop; the summary and ``close`` run whatever happened once it was built. Python 3.8 compatible
(the onboard adapter uses it on the car).
"""

from __future__ import annotations

import logging
from typing import Callable, Protocol, TypeVar

import zenoh

from carpush_common.errors import CarpushError
from services import transport


class Service(Protocol):
    """What :func:`serve` runs: ``run`` until ``stop`` is set, then ``close`` (once)."""

    def run(self, stop: transport.StopFlag) -> None: ...

    def close(self) -> None: ...


S = TypeVar("S", bound=Service)


def serve(
    cfg: zenoh.Config,
    stop: transport.StopFlag,
    log: logging.Logger,
    what: str,
    build: Callable[[zenoh.Session], S],
    summary: Callable[[S], None] | None = None,
) -> int:
    """Open a session on ``cfg``, ``build`` the service on it and run it until ``stop``.

    ``what`` names the service in errors ("the simulator", "car 1"). ``summary(service)`` logs
    the service's counters (and may do a last action, such as failing a running mission) before
    it is closed. Returns the process's exit code.
    """
    log.info("%s", transport.describe(cfg))
    with zenoh.open(cfg) as session:
        try:
            service = build(session)
        except CarpushError as err:
            log.error("cannot start %s: %s", what, err)
            return 1
        try:
            service.run(stop)
        except CarpushError as err:
            log.error("%s failed: %s", what, err)
            return 1
        finally:
            try:
                if summary is not None:
                    summary(service)
            finally:
                service.close()
    return 0
