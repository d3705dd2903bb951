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
    driver = OnboardDriver(car, params)  # the adapter's own pose checks and conversion
    lock = threading.Lock()
    pose_times: list[float] = []
    odom_times: list[float] = []
    speeds: list[float] = []
    mux_out: list[float] = []
    teleop_times: list[float] = []
    clock_times: list[float] = []

    def on_pose(position: Any, orientation: Any) -> None:
        if driver.pose(position, orientation, time.monotonic()):
            with lock:
                pose_times.append(time.monotonic())

    def on_speed(speed: float) -> None:
        with lock:
            odom_times.append(time.monotonic())
            speeds.append(speed)

    topics = backend.topics
    own = "/" + backend.node_name
    router = None
    session = None
    try:
        session = zenoh.open(cfg)
    except Exception as err:  # zenoh raises its own ZError for an unreachable router
        router = f"cannot open a zenoh session: {err}"
    ros = None
    try:
        backend.start(on_pose, on_speed)
    except CarpushError as err:
        ros = str(err)
    try:
        alive = ros is None
        watch_mux = (
            alive and bool(topics.mux_output) and bool(backend.peers(topics.mux_output or "")[0])
        )
        t_zero = time.monotonic() + 0.5 * window  # our zeros have reached the mux by then

        def on_mux(m: Any) -> None:
            if time.monotonic() >= t_zero:
                with lock:
                    mux_out.append(abs(m.drive.speed))

        if watch_mux and topics.mux_output:
            backend.subscribe_drive(topics.mux_output, on_mux)

        def on_teleop(m: Any) -> None:
            with lock:
                teleop_times.append(time.monotonic())

        if alive and topics.teleop:
            backend.subscribe_drive(topics.teleop, on_teleop)
        subs = []
        tokens: list[str] = []
        if session is not None:
            subs.append(
                session.declare_subscriber(
                    keys.clock(fleet), lambda s: clock_times.append(time.monotonic())
                )
            )
            for reply in session.liveliness().get(keys.alive_all(fleet), timeout=1.0):
                if reply.ok is not None:
                    tokens.append(str(reply.ok.key_expr))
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
        with lock:
            obs = PreflightObservation(
                window=window,
                ros=ros,
                pose_rate=len(pose_times) / window,
                pose_age=(now - pose_times[-1]) if pose_times else None,
                poses_rejected=driver.counters.rejected_poses,
                odom_rate=len(odom_times) / window,
                speed=speeds[-1] if speeds else None,
                navigation_subscribers=tuple(nav_subs),
                safety_subscribers=tuple(safety_subs),
                navigation_publishers=tuple(n for n in nav_pubs if n != own),
                mux_zeros=(bool(mux_out) and max(mux_out) == 0.0) if watch_mux else None,
                router=router,
                clock_rate=len(clock_times) / window,
                driver_token_taken=keys.alive_driver(fleet, car_id) in tokens,
                coordinator_alive=keys.alive_coordinator(fleet) in tokens,
                teleop_rate=len(teleop_times) / window,
                teleop_age=(now - teleop_times[-1]) if teleop_times else None,
                teleop_publishers=tuple(teleop_pubs),
            )
    finally:
        backend.close()
        if session is not None:
            session.close()
    log.debug("dry run: %s", obs)
    return preflight_checks(obs, pose_timeout=params.pose_timeout)
