"""The simulator's parameter sets (``carpush_common.sim``): world settings and trial noise.

Imports no mujoco: processes that never simulate (the coordinator, the bench) read them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from carpush_common.errors import ScenarioError
from carpush_common.params import ParamSet, param


@dataclass(frozen=True)
class TrialNoise(ParamSet):
    """Random perturbations of one simulated trial, drawn from the seed given to ``reset``.

    ``object_pose_std`` (m, m, rad): Gaussian offset of the object's start pose; the cars move with
    it rigidly, so the team starts off the planned pose without the bumpers entering the object.
    ``car_pose_std`` (m, m, rad): Gaussian offset of each car in its own rear-axle frame, relative
    to the object; the longitudinal part is folded backwards (-|dx|) so a bumper never starts
    inside the object. ``mu_ground_rel`` and ``mu_contact_rel``: friction scaled by a uniform
    factor in [1 - rel, 1 + rel] (ground once per trial, bumper-object per car).
    """

    object_pose_std: tuple[float, float, float] = param((0.0, 0.0, 0.0), ge=0.0)
    car_pose_std: tuple[float, float, float] = param((0.0, 0.0, 0.0), ge=0.0)
    mu_ground_rel: float = param(0.0, ge=0.0, le=0.9)
    mu_contact_rel: float = param(0.0, ge=0.0, le=0.9)

    @property
    def enabled(self) -> bool:
        """True when any perturbation is nonzero."""
        return bool(
            any(self.object_pose_std)
            or any(self.car_pose_std)
            or self.mu_ground_rel
            or self.mu_contact_rel
        )


@dataclass(frozen=True)
class SimParams(ParamSet):
    """MuJoCo world settings (``carpush_common.sim``). Times in s, friction coefficients unitless.

    ``timestep`` is the physics step; ``control_period`` (a whole multiple of it) is how long one
    ``Simulator.step`` holds a command. ``drive`` is "rwd" (rear wheels) or "4wd" (all four, open
    differentials). ``latency_steps`` delays every command by that many control periods.
    The drive raises nonzero |speed| commands below ``CarModel.min_speed`` to it (the current VESC
    driver, ``carpush_common.kinematics``): a scenario with ``robots.min_speed = 0.26`` simulates
    that driver, one with 0 the older one. ``planar_cars`` replaces the wheeled cars by a faster planar
    kinematic-bicycle model (slide x/y + yaw driven by velocity actuators); wheeled is the default.
    Planar cars do not comply, so several of them in one rigid formation make the bumpers creep
    along the face (measured 2 mm/s on the planned arc, against a bounded 8 mm for wheeled cars).
    ``support_spacing`` (m) is the spacing of the grid of small spheres that carries the object
    (uniform pressure, as the planner assumes). ``settle_time`` runs with zero commands inside
    ``reset`` so contacts settle; ``time`` restarts at 0 after it.

    Model mismatch (the simulated world differs from what the planner and controllers assume):
    ``object_mass_scale``, ``mu_ground_scale`` and ``mu_contact_scale`` multiply the scenario's
    object mass, object-floor and bumper-object friction in the simulator only;
    ``speed_scale[i]`` is the fraction of its commanded speed car ``i`` really drives (cars beyond
    the tuple drive at 1.0), e.g. ``(0.8,)``: car 0 is 20 % slower than modelled.
    """

    timestep: float = param(0.005, ge=1e-4, le=0.02)
    control_period: float = param(0.05, gt=0.0, le=1.0)
    drive: str = "rwd"
    latency_steps: int = param(0, ge=0)
    planar_cars: bool = False
    mu_wheel: float = param(1.0, gt=0.0, le=5.0)  # tyre-floor friction
    drive_kv: float = param(1000.0, gt=0.0)  # N/(m/s), velocity servo gain of the drive
    drive_force_limit: float = param(30.0, gt=0.0)  # N, largest traction force the drive can apply
    # 1/s, integral gain of the speed loop (the VESC holds speed under load)
    drive_ki: float = param(5.0, ge=0.0)
    support_spacing: float = param(0.1, gt=0.001)
    support_max_per_axis: int = param(16, ge=2)
    walls: bool = False
    settle_time: float = param(0.1, ge=0.0, le=5.0)
    noise: TrialNoise = field(default_factory=TrialNoise)
    object_mass_scale: float = param(1.0, ge=0.01, le=100.0)
    mu_ground_scale: float = param(1.0, ge=0.01, le=100.0)
    mu_contact_scale: float = param(1.0, ge=0.01, le=100.0)
    speed_scale: tuple[float, ...] = param((), gt=0.0, le=2.0)

    def validate(self) -> None:
        ratio = self.control_period / self.timestep
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ScenarioError(
                "control_period",
                f"must be a whole multiple of timestep ({self.timestep}), got {self.control_period}",
            )
        if self.drive not in ("rwd", "4wd"):
            raise ScenarioError("drive", f'must be "rwd" or "4wd", got {self.drive!r}')

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return round(self.control_period / self.timestep)
