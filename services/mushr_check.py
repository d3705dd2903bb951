"""``carpush mushr --id N --check``: the dry run of one car before it may move (the shell around
:mod:`carpush_common.fleet.preflight`). It listens ``--check-seconds`` (2 s) to the car's ROS topics and
the fleet, publishing zeros on the mux's safety input and nothing on navigation, prints one line
per check and exits 0 when every required check passed, else 1.

Python 3.8 compatible (it runs with the adapter on the car's ROS Python).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import zenoh

from carpush_common.config import CarModel
from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from carpush_common.fleet.preflight import Check, PreflightObservation, preflight_checks
from carpush_common.onboard.driver import DriveOutput, OnboardDriver, OnboardParams
from services.mushr_ros import RosBackend


class _Heard:
    """What the dry run hears: each stream's arrival times (``time.monotonic()``, s), the
    odometry's speeds (m/s) and the mux's output speeds (m/s, from ``t_zero`` on, once our
    zeros have reached it). The poses go through the adapter's own checks (``driver``)."""

    def __init__(self, driver: OnboardDriver) -> None:
        self.driver = driver
        self.lock = threading.Lock()
        self.pose_times: list[float] = []
        self.odom_times: list[float] = []
        self.speeds: list[float] = []
        self.mux_out: list[float] = []
        self.teleop_times: list[float] = []
        self.clock_times: list[float] = []
        self.t_zero = 0.0

    def on_pose(self, position: Any, orientation: Any) -> None:
        if self.driver.pose(position, orientation, time.monotonic()):
            with self.lock:
                self.pose_times.append(time.monotonic())

    def on_speed(self, speed: float) -> None:
        with self.lock:
            self.odom_times.append(time.monotonic())
            self.speeds.append(speed)

    def on_mux(self, m: Any) -> None:
        if time.monotonic() >= self.t_zero:
            with self.lock:
                self.mux_out.append(abs(m.drive.speed))

    def on_teleop(self, m: Any) -> None:
        with self.lock:
            self.teleop_times.append(time.monotonic())

    def on_clock(self, sample: Any) -> None:
        self.clock_times.append(time.monotonic())


def _open(cfg: zenoh.Config) -> tuple[zenoh.Session | None, str | None]:
    """A zenoh session, or why none opened."""
    try:
        return zenoh.open(cfg), None
    except Exception as err:  # zenoh raises its own ZError for an unreachable router
        return None, f"cannot open a zenoh session: {err}"


def _listen(session: zenoh.Session, fleet: str, heard: _Heard) -> tuple[list[Any], list[str]]:
    """Hear ``fleet``'s clock; the liveliness tokens of the fleet now (their key expressions)."""
    subs = [session.declare_subscriber(keys.clock(fleet), heard.on_clock)]
    tokens: list[str] = []
    for reply in session.liveliness().get(keys.alive_all(fleet), timeout=1.0):
        if reply.ok is not None:
            tokens.append(str(reply.ok.key_expr))
    return subs, tokens


def dry_run(
    cfg: zenoh.Config,
    fleet: str,
    car_id: int,
    car: CarModel,
    params: OnboardParams,
    backend: RosBackend,
    log: logging.Logger,
    window: float = 2.0,
) -> list[Check]:
    """Observe for ``window`` s (see the module) and judge; closes ``backend``."""
    heard = _Heard(OnboardDriver(car, params))  # the adapter's own pose checks and conversion
    topics = backend.topics
    own = "/" + backend.node_name
    session, router = _open(cfg)
    ros = None
    try:
        backend.start(heard.on_pose, heard.on_speed)
    except CarpushError as err:
        ros = str(err)
    try:
        alive = ros is None
        watch_mux = (
            alive and bool(topics.mux_output) and bool(backend.peers(topics.mux_output or "")[0])
        )
        heard.t_zero = time.monotonic() + 0.5 * window  # our zeros have reached the mux by then
        if watch_mux and topics.mux_output:
            backend.subscribe_drive(topics.mux_output, heard.on_mux)
        if alive and topics.teleop:
            backend.subscribe_drive(topics.teleop, heard.on_teleop)
        subs, tokens = _listen(session, fleet, heard) if session is not None else ([], [])
        t0 = time.monotonic()
        zeros = DriveOutput(0.0, 0.0, "estop")  # "estop": the safety input
        while time.monotonic() - t0 < window:
            if alive:
                backend.drive(zeros)
            time.sleep(0.02)
        now = time.monotonic()
        nav_pubs, nav_subs = backend.peers(topics.cmd or "") if alive else ((), ())
        _, safety_subs = backend.peers(topics.safety or "") if alive else ((), ())
        teleop_pubs = backend.peers(topics.teleop)[0] if alive and topics.teleop else ()
        for s in subs:
            s.undeclare()
        with heard.lock:
            obs = PreflightObservation(
                window=window,
                ros=ros,
                pose_rate=len(heard.pose_times) / window,
                pose_age=(now - heard.pose_times[-1]) if heard.pose_times else None,
                poses_rejected=heard.driver.counters.rejected_poses,
                odom_rate=len(heard.odom_times) / window,
                speed=heard.speeds[-1] if heard.speeds else None,
                navigation_subscribers=tuple(nav_subs),
                safety_subscribers=tuple(safety_subs),
                navigation_publishers=tuple(n for n in nav_pubs if n != own),
                mux_zeros=(bool(heard.mux_out) and max(heard.mux_out) == 0.0)
                if watch_mux
                else None,
                router=router,
                clock_rate=len(heard.clock_times) / window,
                driver_token_taken=keys.alive_driver(fleet, car_id) in tokens,
                coordinator_alive=keys.alive_coordinator(fleet) in tokens,
                teleop_rate=len(heard.teleop_times) / window,
                teleop_age=(now - heard.teleop_times[-1]) if heard.teleop_times else None,
                teleop_publishers=tuple(teleop_pubs),
            )
    finally:
        backend.close()
        if session is not None:
            session.close()
    log.debug("dry run: %s", obs)
    return preflight_checks(obs, pose_timeout=params.pose_timeout)
