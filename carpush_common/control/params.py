"""The MPPI controller's parameter set (``carpush_common.control``), beside the controller.

Light on purpose (no torch): the onboard adapter reads its defaults on a car's Python 3.8.
"""

from __future__ import annotations

from dataclasses import dataclass

from carpush_common.errors import ScenarioError
from carpush_common.params import ParamSet, param


@dataclass(frozen=True)
class MppiParams(ParamSet):
    """Per-car MPPI controller (paper II-C), see ``carpush_common/control``.

    Controls are (speed m/s, steering rad); the prediction model is the rear-axle kinematic bicycle
    (paper eq. 1) with the car's acceleration and steering-rate limits. Costs are summed over the
    ``horizon`` steps of ``dt`` seconds; weights are per step. Position errors in m, headings in rad,
    speeds in m/s, steering rate in rad/s.
    """

    num_samples: int = param(1024, least=2)  # K, sampled control sequences per iteration
    horizon: int = param(30, least=2)  # T, steps; horizon * dt = 1.5 s
    dt: float = param(0.05, gt=0.0)  # s, model step; call command() every dt seconds
    temperature: float = param(1.0, gt=0.0)  # lambda of the softmax over sample costs
    # pytorch_mppi's pull of controls to zero, times lambda; it biases steering, so off by default
    control_cost: float = param(0.0, ge=0.0)
    noise_speed: float = param(0.1, gt=0.0)  # m/s, std of the speed perturbation
    noise_steer: float = param(0.1, gt=0.0)  # rad, std of the steering perturbation
    noise_knots: int = 6  # perturbations interpolated between this many knots; 0: white per step
    iterations: int = param(1, least=1)  # MPPI updates per command
    weight_position: float = param(50.0, ge=0.0)  # per m^2, distance to the timed reference
    weight_heading: float = param(5.0, ge=0.0)  # per rad^2 (as 2 (1 - cos) of the heading error)
    weight_speed: float = param(5.0, ge=0.0)  # per (m/s)^2, speed minus reference speed
    # per m^2 per other car, pose relative to that car
    weight_formation_position: float = param(100.0, ge=0.0)
    weight_formation_heading: float = param(10.0, ge=0.0)  # per rad^2 per other car
    # per (rad/s)^2, steering rate of the predicted steering
    weight_steer_rate: float = param(0.01, ge=0.0)
    weight_accel: float = param(0.001, ge=0.0)  # per (m/s^2)^2
    # the last step's pose costs count (1 + terminal_factor) times
    terminal_factor: float = param(5.0, ge=0.0)
    # the sampling noise while pushing, as a fraction of noise_speed / noise_steer: the command's
    # jitter makes the bumper forces chatter between the cars, and the object stick-slips along
    # the bumpers (measured over case 2's turn: 5.4 cm of slip at 1, 1.5 cm at 1/2, 0.9 cm at 1/3)
    push_noise_scale: float = param(1 / 3, gt=0.0, le=1.0)
    model_rate_limits: bool = True  # predict the acceleration and steering-rate limits
    allow_reverse: bool = True  # sample negative speeds; False clamps speed to >= 0

    def validate(self) -> None:
        if self.noise_knots != 0 and not 2 <= self.noise_knots <= self.horizon:
            raise ScenarioError(
                "noise_knots", f"must be 0 or 2..horizon ({self.horizon}), got {self.noise_knots}"
            )

    @property
    def horizon_time(self) -> float:
        """Prediction horizon (s)."""
        return self.horizon * self.dt
