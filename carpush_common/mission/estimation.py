"""Pose estimation for the fleet: a car's measured pose fused with its odometry.

A measured pose (motion capture, onboard vision, a particle filter) is noisy and late; the car's
odometry (the VESC's speed and the steering it commands) is smooth and current but drifts.
:class:`CarPoseFilter` predicts the pose along the exact arc of the odometry
(``kinematics.advance``) and corrects it by a fixed fraction of each innovation (a steady-state
Kalman filter, gains from ``EstimatorParams.for_sensing``), comparing each measurement with the
estimate of ``latency`` s before, so that the estimate is not left a latency behind
(delayed-measurement update). A measurement farther from the prediction than
``innovation_gate`` (plus what the car drove since) is an outlier (a jumped pose, swapped
identities: the coordinator stops the fleet for those, ``carpush_common.fleet.pose_watch``) and
is not fused. :class:`FleetPoseFilter` keeps one per car.

Times are the fleet's clock (sim time in simulation), poses ``(x, y, theta)`` in m and rad,
speeds in m/s, steering in rad. Pure: no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from carpush_common.config import SensingParams
from carpush_common.geometry import Pose, wrap_angle
from carpush_common.kinematics import advance
from carpush_common.params import ParamSet, param

_RESTART_GAP = 1.0  # s without an update (or time going backwards): start from the measurement
_HISTORY_MARGIN = 0.3  # s of estimates kept beyond the latency


@dataclass(frozen=True)
class EstimatorParams(ParamSet):
    """A car's pose estimate from its measured poses and its odometry
    (``carpush_common.mission.estimation``): the pose is predicted along the arc of the measured speed and
    steering, then corrected by ``position_gain`` / ``heading_gain`` times the innovation (1: take
    the measurement as it is). The innovation compares each measurement with the estimate
    ``latency`` s ago, so a delayed sensor does not leave the car a latency behind.
    """

    position_gain: float = param(1.0, gt=0.0, le=1.0)
    heading_gain: float = param(1.0, gt=0.0, le=1.0)
    latency: float = param(0.0, ge=0.0, le=5.0)
    # m: a measurement this far from the odometry's prediction (plus the distance driven since
    # the last update) is an outlier (a jump, a swapped identity): the prediction stands, and
    # after ``gate_restart`` outliers in a row the estimate starts again from the measurement
    innovation_gate: float = param(0.15, gt=0.0)
    gate_restart: int = param(10, least=1)

    @staticmethod
    def for_sensing(
        sensing: SensingParams,
        odometry_position_std: float = 0.0005,
        odometry_heading_std: float = 0.002,
    ) -> EstimatorParams:
        """Steady-state Kalman gains for measurements with ``sensing``'s noise and odometry that
        drifts by the given standard deviations (m, rad) per update (one control period): the
        gain of a random walk of variance q observed with variance r is
        (sqrt(q^2 + 4 q r) - q) / (2 r). Motion capture gives about 0.39 and 0.33, vision 0.025
        and 0.065; exact poses 1. The latency to correct for is the sensor's plus half its sample
        period (the mean age of a held sample)."""

        def gain(q_std: float, r_std: float) -> float:
            q, r = q_std**2, r_std**2
            return 1.0 if r <= 0.0 else min(1.0, (math.sqrt(q * q + 4.0 * q * r) - q) / (2.0 * r))

        return EstimatorParams(
            # with the measurements' own spread well inside it (vision: 2 cm per axis)
            innovation_gate=max(0.15, 8.0 * sensing.position_std),
            position_gain=gain(odometry_position_std, sensing.position_std),
            heading_gain=gain(odometry_heading_std, sensing.heading_std),
            # a sample is latency old when it arrives and held until the next: half a period more
            latency=sensing.latency + sensing.period / 2.0,
        )


class CarPoseFilter:
    """The pose estimate of one car (see the module docstring); ``wheelbase`` in m."""

    def __init__(self, params: EstimatorParams, wheelbase: float) -> None:
        self.params = params
        self.wheelbase = wheelbase
        self._pose: Pose | None = None
        self._t = 0.0
        self._history: deque[tuple[float, Pose]] = deque()
        self.outliers = 0  # measurements the innovation gate refused
        self._outlier_run = 0

    def reset(self) -> None:
        self._pose = None
        self._history.clear()
        self._outlier_run = 0

    def update(self, t: float, measured: Sequence[float], speed: float, steer: float) -> Pose:
        """The estimate at ``t`` from the pose ``measured`` there and the car's ``speed`` and
        ``steer`` (the odometry of the interval that ends at ``t``)."""
        p = self.params
        z = (float(measured[0]), float(measured[1]), float(measured[2]))
        kappa = math.tan(steer) / self.wheelbase
        restart = self._outlier_run >= p.gate_restart
        if self._pose is None or t < self._t or t - self._t > _RESTART_GAP or restart:
            # the measurement is latency old: start from it, moved on by the odometry
            self._pose = advance(z, kappa, speed * p.latency)
            self._history.clear()
            self._outlier_run = 0
        else:
            driven = abs(speed) * (t - self._t)
            self._pose = advance(self._pose, kappa, speed * (t - self._t))
            past = self._at(t - p.latency, t, self._pose)
            innovation = (z[0] - past[0], z[1] - past[1], wrap_angle(z[2] - past[2]))
            if math.hypot(innovation[0], innovation[1]) > p.innovation_gate + driven:
                self.outliers += 1
                self._outlier_run += 1
                innovation = (0.0, 0.0, 0.0)
            else:
                self._outlier_run = 0
            gain = (p.position_gain, p.position_gain, p.heading_gain)
            correction = tuple(g * d for g, d in zip(gain, innovation, strict=True))
            self._pose = self._shift(self._pose, correction)
            self._history = deque((ht, self._shift(hp, correction)) for ht, hp in self._history)
        self._t = t
        self._history.append((t, self._pose))
        while len(self._history) > 2 and self._history[1][0] < t - p.latency - _HISTORY_MARGIN:
            self._history.popleft()
        return self._pose

    @staticmethod
    def _shift(pose: Pose, d: Sequence[float]) -> Pose:
        return (pose[0] + d[0], pose[1] + d[1], wrap_angle(pose[2] + d[2]))

    def _at(self, t: float, now: float, current: Pose) -> Pose:
        """The estimate at time ``t``: interpolated between the stored updates and ``current``,
        the prediction for ``now``."""
        points = [*self._history, (now, current)]
        if t >= now:
            return current
        prev_t, prev = points[0]
        if t <= prev_t:
            return prev
        for ht, hp in points[1:]:
            if ht >= t:
                a = (t - prev_t) / (ht - prev_t) if ht > prev_t else 1.0
                return (
                    prev[0] + a * (hp[0] - prev[0]),
                    prev[1] + a * (hp[1] - prev[1]),
                    wrap_angle(prev[2] + a * wrap_angle(hp[2] - prev[2])),
                )
            prev_t, prev = ht, hp
        return current


class FleetPoseFilter:
    """One :class:`CarPoseFilter` per car id; ``update`` takes the cars' measurements of one
    instant and returns their estimates."""

    def __init__(self, params: EstimatorParams, wheelbase: float) -> None:
        self.params = params
        self.wheelbase = wheelbase
        self._filters: dict[int, CarPoseFilter] = {}

    def reset(self) -> None:
        self._filters.clear()

    def update(
        self, states: Mapping[int, tuple[float, Sequence[float], float, float]]
    ) -> dict[int, Pose]:
        """``states[car] = (t, measured pose, speed, steer)`` -> ``{car: estimated pose}``."""
        out: dict[int, Pose] = {}
        for car, (t, pose, speed, steer) in states.items():
            f = self._filters.get(car)
            if f is None:
                f = self._filters[car] = CarPoseFilter(self.params, self.wheelbase)
            out[car] = f.update(t, pose, speed, steer)
        return out
