"""Configuration: scenario files (TOML) and the parameter sets of every component.

All configuration is frozen dataclasses, validated on construction with errors that name the field
(:class:`~carpush_common.errors.ScenarioError`). Loading a file is the only I/O here and lives in
:func:`load_scenario`; everything else takes plain dicts.

Frames: world poses ``(x, y, theta)`` in m and rad (counter-clockwise). The object's body frame has
its origin at the object's centre; with ``size = [0.1, 0.8, 0.1]`` its long faces lie at
body x = +/-0.05 and pushing broadside moves it along body x.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from carpush_common.errors import ScenarioError
from carpush_common.kinematics import STALE_COMMAND_TIMEOUT
from carpush_common.params import ParamSet, from_table, number, param, vector

GRAVITY = 9.81  # m/s^2


_number = number  # the name carpush_common/clcbs/config.py imports


# --------------------------------------------------------------------------------------------
# the car


@dataclass(frozen=True)
class CarModel(ParamSet):
    """Geometry and limits of one car-like pusher. Lengths in m, in the car's rear-axle frame
    (origin at the middle of the rear axle, x forward), unless noted.

    The MuSHR preset follows ../shared/reference/mushr.md (racecar-uw-nano plus a flat bumper).
    """

    wheelbase: float = param(0.29, gt=0.0)  # m, rear to front axle (the MuSHR software value)
    track: float = param(0.23, gt=0.0)  # m, between left and right wheel centres
    wheel_radius: float = param(0.0488, gt=0.0)  # m
    chassis_front: float = 0.362  # m ahead of the rear axle (0.204 + 0.158)
    chassis_rear: float = param(0.078, ge=0.0)  # m behind the rear axle (0.44 - 0.362)
    chassis_width: float = param(0.265, gt=0.0)  # m
    bumper_front: float = 0.378  # m, bumper contact face ahead of the rear axle (0.22 + 0.158)
    bumper_width: float = param(0.22, gt=0.0)  # m, length of the flat bumper (line contact)
    bumper_depth: float = param(0.01, gt=0.0)  # m
    mass: float = param(5.9, gt=0.0)  # kg, whole car
    max_speed: float = param(0.93, gt=0.0)  # m/s
    # m/s, smallest nonzero |speed| the drive accepts (0.26 on current VESC)
    min_speed: float = param(0.0, ge=0.0)
    max_accel: float = param(2.5, gt=0.0)  # m/s^2
    max_steer: float = param(0.38, gt=0.0, le=1.2)  # rad, steering angle limit
    max_steer_rate: float = param(3.2, gt=0.0)  # rad/s
    # m/s, nominal speed of the object's reference point while pushing
    push_speed: float = param(0.3, gt=0.0)

    def validate(self) -> None:
        number("min_speed", self.min_speed, hi=self.max_speed)
        if self.bumper_front < self.chassis_front:
            raise ScenarioError("bumper_front", "must be at or ahead of chassis_front")
        if self.push_speed > self.max_speed:
            raise ScenarioError("push_speed", f"must be <= max_speed ({self.max_speed})")

    @property
    def min_turning_radius(self) -> float:
        """Rear-axle turning radius (m) at the steering limit: L / tan(max_steer)."""
        return self.wheelbase / math.tan(self.max_steer)

    @property
    def length(self) -> float:
        """Overall length (m) from the chassis rear to the bumper face."""
        return self.chassis_rear + self.bumper_front


CAR_PRESETS: dict[str, CarModel] = {"mushr": CarModel()}


# --------------------------------------------------------------------------------------------
# sensing: how the fleet measures poses (carpush_common/sensing.py)


@dataclass(frozen=True)
class SensingParams(ParamSet):
    """A pose sensor between the world and everything that consumes poses (coordinator, cars).

    Every ``1 / rate`` s (sim time; ``rate = 0``: at every query) each tracked body is measured:
    its true pose at the sample time plus Gaussian noise of ``position_std`` (m, per axis) and
    ``heading_std`` (rad), lost with probability ``dropout`` (the consumer keeps the previous
    measurement). A measurement reaches the consumer ``latency`` s after its sample time. With
    ``correlation_time`` > 0 (s) the noise is a first-order Gauss-Markov process of that time
    constant (a filter's slowly wandering error) instead of white. ``preset`` names the preset it
    was built from (see :data:`SENSING_PRESETS`).
    """

    preset: str = "custom"
    position_std: float = param(0.0, ge=0.0, le=1.0)
    heading_std: float = param(0.0, ge=0.0, le=1.0)
    latency: float = param(0.0, ge=0.0, le=5.0)
    rate: float = param(0.0, ge=0.0, le=10000.0)
    dropout: float = param(0.0, ge=0.0, le=0.99)
    correlation_time: float = param(0.0, ge=0.0, le=60.0)

    @property
    def period(self) -> float:
        """Seconds between samples (0: continuous)."""
        return 1.0 / self.rate if self.rate > 0.0 else 0.0


@dataclass(frozen=True)
class EstimatorParams(ParamSet):
    """A car's pose estimate from its measured poses and its odometry
    (``carpush_common.estimation``): the pose is predicted along the arc of the measured speed and
    steering, then corrected by ``position_gain`` / ``heading_gain`` times the innovation (1: take
    the measurement as it is). The innovation compares each measurement with the estimate
    ``latency`` s ago, so a delayed sensor does not leave the car a latency behind.
    """

    position_gain: float = param(1.0, gt=0.0, le=1.0)
    heading_gain: float = param(1.0, gt=0.0, le=1.0)
    latency: float = param(0.0, ge=0.0, le=5.0)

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
            position_gain=gain(odometry_position_std, sensing.position_std),
            heading_gain=gain(odometry_heading_std, sensing.heading_std),
            # a sample is latency old when it arrives and held until the next: half a period more
            latency=sensing.latency + sensing.period / 2.0,
        )


# ``ideal``: the simulator's exact pose, at once (the loop carpush ran before sensing existed).
# ``mocap``: a motion-capture system (Vicon/OptiTrack class): about 1 mm and 0.005 rad, 10 ms,
# 100 Hz, 1 % of samples lost. ``vision``: onboard vision or a particle filter: about 2 cm and
# 0.03 rad, 50 ms, 30 Hz, 5 % lost.
SENSING_PRESETS: dict[str, SensingParams] = {
    "ideal": SensingParams(preset="ideal"),
    "mocap": SensingParams(
        preset="mocap",
        position_std=0.001,
        heading_std=0.005,
        latency=0.01,
        rate=100.0,
        dropout=0.01,
    ),
    "vision": SensingParams(
        preset="vision", position_std=0.02, heading_std=0.03, latency=0.05, rate=30.0, dropout=0.05
    ),
}
DEFAULT_SENSING = "mocap"


def sensing_preset(name: str, **overrides: float) -> SensingParams:
    """Preset ``name`` of :data:`SENSING_PRESETS` with fields overridden (e.g. ``latency=0.1``);
    raises ScenarioError naming the preset or the field."""
    if name not in SENSING_PRESETS:
        raise ScenarioError(
            "sensing", f"unknown preset {name!r} (known: {', '.join(SENSING_PRESETS)})"
        )
    base = SENSING_PRESETS[name]
    if not overrides:
        return base
    return from_table(SensingParams, "sensing", dict(overrides), base=base)


# --------------------------------------------------------------------------------------------
# the scenario


@dataclass(frozen=True)
class ObjectSpec(ParamSet):
    """The pushed box: ``size`` (body x, body y, height) in m, ``mass`` in kg, poses in the world."""

    size: tuple[float, float, float] = param((0.1, 0.8, 0.1), gt=0.0)
    mass: float = param(1.5, gt=0.0)
    mu_ground: float = param(0.4, gt=0.0, le=5.0)
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    goal: tuple[float, float, float] = (4.0, 0.0, 0.0)

    @property
    def normal_force(self) -> float:
        """Weight on the floor (N)."""
        return self.mass * GRAVITY


@dataclass(frozen=True)
class RobotsSpec(ParamSet):
    """The team: ``count`` identical cars of ``car`` model; friction and force limit per car."""

    count: int = param(2, least=1)
    model: str = "mushr"
    mu_contact: float = param(0.5, gt=0.0, le=5.0)
    max_push_force: float = param(4.0, gt=0.0)  # N per car
    car: CarModel = field(default_factory=CarModel)


@dataclass(frozen=True)
class Obstacle(ParamSet):
    """A static obstacle: ``kind`` "box" (``size`` along its own x, y; ``yaw`` rad) or "circle"."""

    kind: str = "box"
    center: tuple[float, float] = (0.0, 0.0)
    size: tuple[float, float] = (0.5, 0.5)
    yaw: float = 0.0
    radius: float = 0.25

    def validate(self) -> None:
        if self.kind not in ("box", "circle"):
            raise ScenarioError("kind", f'must be "box" or "circle", got {self.kind!r}')
        if self.kind == "box":
            for i, s in enumerate(self.size):
                number(f"size[{i}]", s, 0.0, lo_open=True)
        else:
            number("radius", self.radius, 0.0, lo_open=True)


STABILITY_MODES = ("composite", "per_car")


@dataclass(frozen=True)
class PlannerParams(ParamSet):
    """Hybrid A* over the object's pose. Lengths in m, angles in rad, times in s."""

    step: float = param(0.2, gt=0.0)  # arc length of one motion primitive (m)
    xy_resolution: float = param(0.1, gt=0.0)  # closed-set cell size (m)
    heading_bins: int = param(72, least=4)  # closed-set heading cells
    turn_penalty: float = param(1.05, gt=0.0)  # cost factor on arc primitives
    # extra cost (m) for changing between straight, left and right
    switch_penalty: float = param(0.2, ge=0.0)
    # try the Dubins shot to the goal every this many expansions
    analytic_every: int = param(5, least=1)
    goal_tolerance_xy: float = param(0.05, gt=0.0)  # m
    goal_tolerance_heading: float = param(0.05, gt=0.0)  # rad
    clearance: float = param(0.05, ge=0.0)  # m, kept between the moving footprint and obstacles
    max_expansions: int = param(50000, least=1)
    time_limit: float = param(5.0, gt=0.0)  # s
    collision_step: float = param(0.05, gt=0.0)  # m, spacing of swept-footprint checks along a path
    # f = g + weight * h; 1 keeps the search closest to optimal
    heuristic_weight: float = param(1.5, ge=1.0)
    # extra grid-heuristic cost factor in gaps narrower than the team
    narrow_penalty: float = param(2.0, ge=0.0)
    expansion_batch: int = param(8, least=1)  # nodes expanded per vectorised collision check
    # Formation turning radius: "composite" (the bumpers on one face act as one line contact,
    # mechanics.composite_radius) or "per_car" (the paper's eq. 2: one bumper's radius plus the
    # farthest contact offset). Composite falls back to per_car where it does not hold.
    stability: str = "composite"
    # The composite radius R keeps condition F (which binds at the bare radius R_F) with the
    # formation shifted towards the turn's centre relative to the object by composite_margin m
    # (the cars' placement) plus the creep of a turn of composite_creep_turn rad in the opposite
    # direction just before (allocation.creep m per m of arc):
    # R = (R_F + composite_margin) / (1 - creep * composite_creep_turn)
    composite_margin: float = param(0.02, ge=0.0, le=1.0)
    composite_creep_turn: float = param(1.5707963267948966, ge=0.0, le=2.0 * math.pi)
    face_changes: bool = True  # search pushes from either long face (a face change is a cusp)
    # m of free floor kept around the object (each side) where the cars change face
    face_change_room: float = param(1.4, ge=0.0)
    # a face change costs (m) this times the lower bound on its repositioning time (s) times
    # car.push_speed (a second of repositioning weighs like a second of pushing); CL-CBS's waves
    # measured 1.34-1.37 times the bound for 2-4 cars (benchmarks/bench_face_change.py)
    face_change_weight: float = param(1.3, ge=0.0)

    def validate(self) -> None:
        if self.stability not in STABILITY_MODES:
            raise ScenarioError(
                "stability",
                f"must be one of {', '.join(repr(m) for m in STABILITY_MODES)}, got "
                f"{self.stability!r}",
            )


@dataclass(frozen=True)
class AllocationParams(ParamSet):
    """Force distribution (paper II-B): objective weights and the contact grid."""

    weight_l1: float = param(1.0, ge=0.0)  # weight of sum_i (f_n + |f_t|)
    weight_linf: float = param(1.0, ge=0.0)  # weight of max_i (f_n)
    grid_step: float = param(0.02, gt=0.0)  # m, spacing of candidate bumper positions along an edge
    min_gap: float = param(0.02, ge=0.0)  # m, free space kept between neighbouring bumpers
    corner_margin: float = param(0.0, ge=0.0)  # m, kept between a bumper end and the face's corner
    regularisation: float = param(1e-6, gt=0.0)  # QP Hessian diagonal, keeps the LP strictly convex
    # eq. 6: allowed |lateral| / |speed| of a car's rear axle
    kinematic_tolerance: float = param(1e-3, gt=0.0)
    # keep the previous contact layout if within this relative cost
    keep_tolerance: float = param(0.2, ge=0.0)
    # composite stability: m the object creeps outwards along the bumpers per m the formation's
    # reference point travels on an arc; layouts leave room for it (MuJoCo measured 0.025-0.031
    # at the composite radius, benchmarks/bench_composite_push.py)
    creep: float = param(0.035, ge=0.0, le=1.0)
    # the object's friction model: "rectangle" (the exact limit surface of uniform pressure,
    # computed numerically) or "ellipsoid" (the paper's approximation, eq. 4)
    limit_surface: str = "rectangle"

    def validate(self) -> None:
        if self.limit_surface not in ("rectangle", "ellipsoid"):
            raise ScenarioError(
                "limit_surface", f'must be "rectangle" or "ellipsoid", got {self.limit_surface!r}'
            )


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


@dataclass(frozen=True)
class Scenario:
    """Everything a mission needs: the object, the team, the arena and its obstacles."""

    name: str
    object: ObjectSpec = field(default_factory=ObjectSpec)
    robots: RobotsSpec = field(default_factory=RobotsSpec)
    bounds: tuple[float, float, float, float] = (-1.0, -2.0, 6.0, 2.0)  # xmin, ymin, xmax, ymax
    obstacles: tuple[Obstacle, ...] = ()
    planner: PlannerParams = field(default_factory=PlannerParams)
    allocation: AllocationParams = field(default_factory=AllocationParams)
    # how the simulated fleet measures poses (the simulator only; a real fleet has real sensors)
    sensing: SensingParams = field(default_factory=lambda: SENSING_PRESETS[DEFAULT_SENSING])

    def __post_init__(self) -> None:
        if not self.name:
            raise ScenarioError("name", "must be a non-empty string")
        xmin, ymin, xmax, ymax = self.bounds
        if not (xmin < xmax and ymin < ymax):
            raise ScenarioError(
                "arena.bounds", f"need xmin < xmax and ymin < ymax, got {self.bounds}"
            )
        for where, pose in (("object.start", self.object.start), ("object.goal", self.object.goal)):
            if not (xmin <= pose[0] <= xmax and ymin <= pose[1] <= ymax):
                raise ScenarioError(
                    where, f"({pose[0]}, {pose[1]}) lies outside arena.bounds {self.bounds}"
                )


def scenario_from_dict(data: Mapping[str, Any]) -> Scenario:
    """Validate a parsed scenario table (see README, "Scenario files") and build a :class:`Scenario`."""
    allowed = {"name", "object", "robots", "arena", "obstacles", "planner", "allocation", "sensing"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ScenarioError(unknown[0], f"unknown section (allowed: {', '.join(sorted(allowed))})")
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise ScenarioError("name", f"expected a non-empty string, got {name!r}")
    obj = from_table(ObjectSpec, "object", data.get("object", {}))

    raw_robots = data.get("robots", {})
    if not isinstance(raw_robots, Mapping):
        raise ScenarioError("robots", f"expected a table, got {raw_robots!r}")
    robots_table = dict(raw_robots)
    model = robots_table.pop("model", "mushr")
    if not isinstance(model, str) or model not in CAR_PRESETS:
        raise ScenarioError(
            "robots.model", f"unknown preset {model!r} (known: {', '.join(CAR_PRESETS)})"
        )
    team_fields = {"count", "mu_contact", "max_push_force"}
    allowed_robots = team_fields | {"model"} | {f.name for f in dataclasses.fields(CarModel)}
    unknown = sorted(set(raw_robots) - allowed_robots)
    if unknown:
        raise ScenarioError(
            f"robots.{unknown[0]}", f"unknown field (allowed: {', '.join(sorted(allowed_robots))})"
        )
    car_table = {k: v for k, v in robots_table.items() if k not in team_fields}
    car = from_table(CarModel, "robots", car_table, base=CAR_PRESETS[model])
    team = from_table(
        RobotsSpec, "robots", {k: v for k, v in robots_table.items() if k in team_fields}
    )
    team = dataclasses.replace(team, model=model, car=car)

    arena = data.get("arena", {})
    if not isinstance(arena, Mapping):
        raise ScenarioError("arena", "expected a table")
    unknown = sorted(set(arena) - {"bounds"})
    if unknown:
        raise ScenarioError(f"arena.{unknown[0]}", "unknown field (allowed: bounds)")
    bounds = vector("arena.bounds", arena.get("bounds", [-1.0, -2.0, 6.0, 2.0]), 4)

    raw_obstacles = data.get("obstacles", [])
    if isinstance(raw_obstacles, str) or not isinstance(raw_obstacles, Sequence):
        raise ScenarioError(
            "obstacles", f"expected an array of tables ([[obstacles]]), got {raw_obstacles!r}"
        )
    obstacles = tuple(
        from_table(Obstacle, f"obstacles[{i}]", o) for i, o in enumerate(raw_obstacles)
    )
    planner = from_table(PlannerParams, "planner", data.get("planner", {}))
    allocation = from_table(AllocationParams, "allocation", data.get("allocation", {}))
    raw_sensing = data.get("sensing", {})
    if not isinstance(raw_sensing, Mapping):
        raise ScenarioError("sensing", f"expected a table, got {raw_sensing!r}")
    sensing_table = dict(raw_sensing)
    preset = sensing_table.pop("preset", DEFAULT_SENSING)
    if not isinstance(preset, str):
        raise ScenarioError("sensing.preset", f"expected a string, got {preset!r}")
    if preset not in SENSING_PRESETS:
        raise ScenarioError(
            "sensing.preset", f"unknown preset {preset!r} (known: {', '.join(SENSING_PRESETS)})"
        )
    sensing = from_table(SensingParams, "sensing", sensing_table, base=SENSING_PRESETS[preset])
    return Scenario(
        name=name,
        object=obj,
        robots=team,
        bounds=bounds,  # type: ignore[arg-type]
        obstacles=obstacles,
        planner=planner,
        allocation=allocation,
        sensing=sensing,
    )


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")  # TOML files are UTF-8 whatever the locale
    except OSError as err:
        raise ScenarioError(str(p), f"cannot read: {err.strerror}") from None
    except UnicodeDecodeError as err:
        raise ScenarioError(str(p), f"not valid TOML (not UTF-8): {err}") from None
    toml = _toml_reader(p)
    try:
        data = toml.loads(text)
    except toml.TOMLDecodeError as err:
        raise ScenarioError(str(p), f"not valid TOML: {err}") from None
    return scenario_from_dict(data)


def _toml_reader(path: Path) -> Any:
    """tomllib (Python 3.11+), else tomli, its backport (the onboard adapter on a car's Python
    3.8 or 3.10: deploy/onboard-requirements.txt installs it there)."""
    try:
        import tomllib  # novermin (guarded: Python < 3.11 falls back to tomli)

        return tomllib
    except ModuleNotFoundError:
        pass
    try:
        import tomli

        return tomli
    except ModuleNotFoundError:
        raise ScenarioError(
            str(path), "reading TOML on Python < 3.11 needs tomli (pip install tomli)"
        ) from None


# --------------------------------------------------------------------------------------------
# scoring a trial (carpush_common/metrics.py)


@dataclass(frozen=True)
class SuccessTolerance(ParamSet):
    """A trial succeeds when its mission finished and the object's final centre lies within
    ``position`` (m) of the goal's and its heading within ``heading`` (rad). 5 cm is an eighth of
    the 0.8 m object's half length; 0.1 rad turns its ends by 4 cm."""

    position: float = param(0.05, gt=0.0)
    heading: float = param(0.1, gt=0.0, le=math.pi)


# --------------------------------------------------------------------------------------------
# the MuJoCo simulator (carpush_common/sim)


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


# --------------------------------------------------------------------------------------------
# the onboard adapter (real cars)


@dataclass(frozen=True)
class OnboardParams(ParamSet):
    """Parameters of the onboard adapter between the fleet and one real MuSHR car
    (``carpush_common.onboard``, ``carpush mushr``).

    ``command_timeout``: s after which the last fleet command is stale and the car gets zero speed
    (0.2 s, like the MuSHR command mux's input timeout). ``output_rate``: Hz at which drive
    commands go to the car; at least 20 (the mux drops an input it has not heard from for 0.2 s,
    so 10 Hz is its floor). ``rear_axle_offset``: m along the heading from the pose topic's frame
    (MuSHR ``base_link``) to the rear-axle middle the fleet uses (-0.158 on racecar-uw-nano).
    ``pose_timeout``: s after which the last pose is too old to report as the car's state.
    """

    command_timeout: float = param(STALE_COMMAND_TIMEOUT, ge=0.01, le=5.0)
    output_rate: float = param(50.0, ge=20.0, le=1000.0)
    rear_axle_offset: float = param(-0.158, ge=-1.0, le=1.0)
    pose_timeout: float = param(0.5, ge=0.01, le=60.0)


# --------------------------------------------------------------------------------------------
# the coordinator's mission (carpush_common/mission.py)


@dataclass(frozen=True)
class MissionParams(ParamSet):
    """How the coordinator runs a mission (``carpush_common.mission``). Times in s (sim time),
    lengths in m, angles in rad."""

    dt: float = param(0.05, gt=0.0)  # spacing of reference samples
    # a new reference starts this long after the tick that made it
    lead_time: float = param(0.0, ge=0.0)
    # m/s, backing away and the straight approach to a contact
    approach_speed: float = param(0.15, gt=0.0)
    # a car is at its contact pose within this distance
    position_tolerance: float = param(0.04, gt=0.0)
    heading_tolerance: float = param(0.08, gt=0.0)  # ... and this heading error
    # straight approach allowed up to this lateral offset
    approach_lateral_max: float = param(0.06, ge=0.0)
    approach_heading_max: float = param(0.2, ge=0.0)  # ... this heading error
    # ... and this distance behind the contact pose
    approach_distance_max: float = param(0.6, gt=0.0)
    # after a positioning reference ends, wait this long for the cars
    settle_wait: float = param(0.5, ge=0.0)
    # fail a positioning phase this long after its reference ended
    phase_grace: float = param(4.0, ge=0.0)
    settle_time: float = param(0.5, ge=0.0)  # after the last push, before done
    deviation_limit: float = param(0.35, gt=0.0)  # object this far from its planned pose: fail
    contact_gap_limit: float = param(0.1, gt=0.0)  # bumper this far from its face ...
    contact_loss_time: float = param(1.5, ge=0.0)  # ... for this long: fail (contact lost)
    feedback_interval: float = param(0.5, gt=0.0)  # at most one feedback correction per this long
    # correct when lateral (m) + heading (rad) error exceeds this
    feedback_threshold: float = param(0.01, gt=0.0)
    feedback_lookahead: float = param(0.5, gt=0.0)  # m, length scale L of the feedback steering law
    # feedback turns the formation at most this fraction of 1 / r_min_object: at most 1, so that
    # no car is ever asked to turn tighter than its stable-push radius r_min_car (paper eq. 2)
    feedback_curvature_factor: float = param(1.0, gt=0.0, le=1.0)
    # s, time constant of the filter on the measured slip
    feedback_slip_time: float = param(0.5, gt=0.0)
    # s, how old the object's measured pose is when it arrives (the sensor's latency plus half its
    # sample period): the feedback compares it with the formation as it was then
    object_latency: float = param(0.0, ge=0.0)
    # m/s^2, push references brake into the end of a leg at this; harder, and the object slides
    # on off the bumpers once its floor friction decelerates it less (measured: 0.9 cm past the
    # goal braking at 1.0, a stop from the push speed at once 1.8 cm)
    stop_decel: float = param(0.3, gt=0.0)
    # m; a push ending farther from the goal fails (goal_missed)
    goal_tolerance: float = param(0.25, gt=0.0)
    # s a push reference holds its end pose (the cars catch up on it)
    push_hold: float = param(1.0, ge=0.0)
