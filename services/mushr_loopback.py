"""``carpush mushr --backend loopback``: an in-process car and a fixed object pose, for tests and
bench runs without a car or ROS.

:class:`LoopbackCar` runs the stand-in MuSHR car of ``carpush_common.onboard.standin`` (the command mux
with its four inputs and 0.2 s timeouts, the kinematic car with the car's limits) on its own
thread; the adapter drives its navigation and safety inputs. :class:`StaticPose` reports one
fixed pose, standing in for motion capture of the object. Unlike the ROS backends this needs
numpy (through ``carpush_common.kinematics``).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

from carpush_common.config import CarModel
from carpush_common.errors import CarpushError
from carpush_common.kinematics import RealDrive
from carpush_common.onboard.driver import DriveOutput
from carpush_common.onboard.standin import AckermannMux, KinematicCar
from services.mushr_ros import Backend, PoseCallback, SpeedCallback


class LoopbackCar(Backend):
    """The stand-in car stepped every ``dt`` s (rear-axle ``start`` pose). It reports
    ``base_link`` poses (``-rear_axle_offset`` ahead of the rear axle) and its speed, like motion
    capture and the VESC odometry; ``real`` is how it departs from the model (the scenario's
    ``[actuation]`` for this car: breakaway, gain, steering offset, throttle ramp; the odometry
    carries the gain error like a real VESC's).

    ``applied`` keeps the last few thousand ``(monotonic s, speed, steer, input)`` the mux passed
    on (input "navigation", "safety" or "none") for tests and bench checks.
    """

    name = "loopback"

    def __init__(
        self,
        car: CarModel,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        rear_axle_offset: float = -0.158,
        dt: float = 0.01,
        vesc_min_speed: float = 0.0,
        real: RealDrive | None = None,
    ) -> None:
        self.offset = rear_axle_offset
        self.dt = dt
        self._lock = threading.Lock()
        self._mux = AckermannMux()
        self._car = KinematicCar(car, start, vesc_min_speed, real)
        self.applied: deque[tuple[float, float, float, str]] = deque(maxlen=5000)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._on_pose: PoseCallback | None = None
        self._on_speed: SpeedCallback | None = None
        self._paused_until = -math.inf

    def pause_poses(self, seconds: float) -> None:
        """Report no pose for ``seconds`` from now (motion capture lost; the car drives on)."""
        self._paused_until = time.monotonic() + seconds

    def start(self, on_pose: PoseCallback, on_speed: SpeedCallback | None = None) -> None:
        self._on_pose, self._on_speed = on_pose, on_speed
        self._thread = threading.Thread(target=self._loop, name="loopback-car", daemon=True)
        self._thread.start()

    def drive(self, out: DriveOutput) -> None:
        with self._lock:
            name = "safety" if out.safety else "navigation"
            self._mux.command(name, out.speed, out.steer, time.monotonic())

    def pose(self) -> tuple[float, float, float]:
        """The rear-axle pose (m, m, rad) now."""
        with self._lock:
            return self._car.pose

    def speed(self) -> float:
        """The actual speed (m/s; the odometry callback gets the VESC's reading)."""
        with self._lock:
            return self._car.speed

    def _loop(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                cmd = self._mux.select(now)
                self._car.step(cmd.speed, cmd.steer, self.dt)
                self.applied.append((now, cmd.speed, cmd.steer, cmd.source))
                bx, by, th = self._car.base_link(self.offset)
                v = self._car.odometry
            if self._on_pose is not None and now >= self._paused_until:
                self._on_pose((bx, by, 0.0), (0.0, 0.0, math.sin(th / 2), math.cos(th / 2)))
            if self._on_speed is not None:
                self._on_speed(v)
            nxt += self.dt
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None


class StaticPose(Backend):
    """A motion-capture stand-in for ``--world --backend loopback``: one fixed pose, reported
    every ``dt`` s on its own thread."""

    name = "loopback"

    def __init__(self, pose: tuple[float, float, float], dt: float = 0.02) -> None:
        self._pose = pose
        self.dt = dt
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._paused_until = -math.inf

    def pause_poses(self, seconds: float) -> None:
        """Report no pose for ``seconds`` from now (motion capture lost)."""
        self._paused_until = time.monotonic() + seconds

    def start(self, on_pose: PoseCallback, on_speed: SpeedCallback | None = None) -> None:
        x, y, th = self._pose
        q = (0.0, 0.0, math.sin(th / 2), math.cos(th / 2))

        def loop() -> None:
            while not self._stop.is_set():
                if time.monotonic() >= self._paused_until:
                    on_pose((x, y, 0.0), q)
                self._stop.wait(self.dt)

        self._thread = threading.Thread(target=loop, name="static-pose", daemon=True)
        self._thread.start()

    def drive(self, out: DriveOutput) -> None:
        raise CarpushError("a motion-capture feed drives nothing")

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
