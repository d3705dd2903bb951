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
import os
import sys
from typing import Callable, Protocol, TypeVar

import zenoh

from carpush_common.errors import CarpushError
from services import transport


class Service(Protocol):
    """What :func:`serve` runs: ``run`` until ``stop`` is set, then ``close`` (once)."""

    def run(self, stop: transport.StopFlag) -> None: ...

    def close(self) -> None: ...


S = TypeVar("S", bound=Service)

# Python lets a thread that waits for the GIL take it only every switch interval (5 ms by
# default), and a service passes each sample along threads (zenoh's callback, the link's worker,
# the main loop), so every handoff could wait that long (docs/results.md "Where a tick goes").
SWITCH_INTERVAL = 0.0005  # s
SWITCH_ENV = "CARPUSH_SWITCH_INTERVAL"  # s, another interval (for comparisons)


def set_switch_interval(log: logging.Logger) -> float:
    """Set the GIL switch interval: ``SWITCH_INTERVAL``, or ``$CARPUSH_SWITCH_INTERVAL`` s when
    that is a positive number (else a warning and the default). Returns the interval set."""
    interval = SWITCH_INTERVAL
    text = os.environ.get(SWITCH_ENV)
    if text:
        try:
            value = float(text)
        except ValueError:
            value = -1.0
        if 0.0 < value <= 1.0:
            interval = value
        else:
            log.warning(
                "%s=%r is not a number of seconds in (0, 1]: %g s", SWITCH_ENV, text, interval
            )
    sys.setswitchinterval(interval)
    return interval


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
    set_switch_interval(log)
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
