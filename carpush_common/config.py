"""Configuration: scenario files (TOML), the car presets and the scenario's own sections.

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
from typing import Any, Literal, get_args

from carpush_common.errors import ScenarioError
from carpush_common.kinematics import RealDrive
from carpush_common.params import ParamSet, from_table, number, param, vector

GRAVITY = 9.81  # m/s^2


_number = number  # the name carpush_common/clcbs/config.py imports

# The scenario file's own sections (car, object, team, obstacles, planner, allocation, sensing)
# live in this module, which the onboard adapter loads too; the components' parameter sets live
# beside their components and are imported from there (control/params.py, sim/params.py,
# mission/params.py, mission/metrics.py, mission/estimation.py, onboard/driver.py).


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


@dataclass(frozen=True)
class CarActuation(ParamSet):
    """How the simulated cars really drive (``[actuation]``; the simulator, the loopback and the
    stand-in cars only: a real fleet has real cars, and no controller is told these). Every field
    is off by default (the ideal car of :class:`CarModel`); ``kinematics.RealDrive`` has the
    model. ``breakaway_speed`` (m/s, actual speed): from rest a car does not move below it (real
    MuSHRs: about 0.30); ``holding_speed`` (m/s): once moving, it keeps moving down to this (about
    0.17; at most ``breakaway_speed``); ``throttle_accel`` (m/s^2): the rate the throttle really
    ramps at (MuSHR's throttle_interpolator measured 5.1; 0: ``robots.max_accel``);
    ``speed_gain[i]``: car ``i``'s actual over commanded speed (its VESC gain is off: 1.18 is 18 %
    fast; cars beyond the list drive at 1.0; the odometry carries the same error);
    ``steer_offset[i]`` (rad): car ``i``'s wheels steer this much left of its servo set-point."""

    breakaway_speed: float = param(0.0, ge=0.0, le=2.0)
    holding_speed: float = param(0.0, ge=0.0, le=2.0)
    throttle_accel: float = param(0.0, ge=0.0, le=50.0)
    speed_gain: tuple[float, ...] = param((), gt=0.0, le=2.0)
    steer_offset: tuple[float, ...] = param((), ge=-0.2, le=0.2)

    def validate(self) -> None:
        if self.breakaway_speed > 0.0 and self.holding_speed > self.breakaway_speed:
            raise ScenarioError(
                "holding_speed",
                f"must be <= breakaway_speed ({self.breakaway_speed}), got {self.holding_speed}",
            )

    @property
    def enabled(self) -> bool:
        """True when any car departs from the ideal one."""
        return bool(
            self.breakaway_speed
            or self.holding_speed
            or self.throttle_accel
            or any(g != 1.0 for g in self.speed_gain)
            or any(self.steer_offset)
        )

    def for_car(self, i: int, speed_scale: float = 1.0) -> RealDrive:
        """Car ``i``'s drive; ``speed_scale`` multiplies its gain (``SimParams.speed_scale``)."""
        gain = self.speed_gain[i] if i < len(self.speed_gain) else 1.0
        offset = self.steer_offset[i] if i < len(self.steer_offset) else 0.0
        return RealDrive(
            speed_gain=gain * speed_scale,
            steer_offset=offset,
            breakaway_speed=self.breakaway_speed,
            holding_speed=self.holding_speed if self.breakaway_speed > 0.0 else 0.0,
            max_accel=self.throttle_accel,
        )


# A MuSHR car as the MuSHR lab measured them (issue 18), with an ideal gain and steering
REAL_MUSHR = CarActuation(breakaway_speed=0.30, holding_speed=0.17, throttle_accel=5.1)


# --------------------------------------------------------------------------------------------
# sensing: how the fleet measures poses (carpush_common/sim/sensing.py)


PAUSE_TARGETS = ("any", "object", "car", "all")  # which bodies a sensing pause hits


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

    Faults of a real stream, drawn per trial from its seed in the sim-time window
    [``events_from``, ``events_until``] s: *pauses* (no sample at all of the bodies it hits, as
    when motion capture loses them), ``pause_count`` per trial plus a Poisson process of
    ``pause_rate`` per s, each lasting a uniform draw in [``pause_min``, ``pause_max``] s and
    hitting ``pause_target``: "any" (one body drawn uniformly), "object", "car" (one car drawn
    uniformly) or "all"; *jumps* (``jump_rate`` per s per body: the body's measurements are off
    by ``jump_size`` m in a random direction for ``jump_duration`` s, at least one sample);
    *swaps* (``swap_rate`` per s: two cars' measurements exchanged for ``swap_duration`` s).
    """

    preset: str = "custom"
    position_std: float = param(0.0, ge=0.0, le=1.0)
    heading_std: float = param(0.0, ge=0.0, le=1.0)
    latency: float = param(0.0, ge=0.0, le=5.0)
    rate: float = param(0.0, ge=0.0, le=10000.0)
    dropout: float = param(0.0, ge=0.0, le=0.99)
    correlation_time: float = param(0.0, ge=0.0, le=60.0)
    events_from: float = param(2.0, ge=0.0, le=1e5)
    events_until: float = param(60.0, ge=0.0, le=1e5)
    pause_count: int = param(0, least=0)
    pause_rate: float = param(0.0, ge=0.0, le=10.0)
    pause_min: float = param(3.4, ge=0.0, le=600.0)
    pause_max: float = param(6.4, ge=0.0, le=600.0)
    pause_target: str = "any"
    jump_rate: float = param(0.0, ge=0.0, le=10.0)
    jump_size: float = param(0.3, ge=0.0, le=100.0)
    jump_duration: float = param(0.0, ge=0.0, le=600.0)
    swap_rate: float = param(0.0, ge=0.0, le=10.0)
    swap_duration: float = param(1.0, ge=0.0, le=600.0)

    def validate(self) -> None:
        if self.pause_target not in PAUSE_TARGETS:
            raise ScenarioError(
                "sensing.pause_target",
                f"expected one of {', '.join(PAUSE_TARGETS)}, got {self.pause_target!r}",
            )
        if self.pause_max < self.pause_min:
            raise ScenarioError(
                "sensing.pause_max", f"{self.pause_max} is below pause_min {self.pause_min}"
            )
        if self.events_until < self.events_from:
            raise ScenarioError(
                "sensing.events_until", f"{self.events_until} is before events_from"
            )

    @property
    def period(self) -> float:
        """Seconds between samples (0: continuous)."""
        return 1.0 / self.rate if self.rate > 0.0 else 0.0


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
    # ``mocap``, paused as the lab's motion capture was with real MuSHR cars (issue 18: 15 pauses
    # in 55 minutes, 3.4-6.4 s each, of one body at a time). Jumps and swapped identities were
    # seen there too but not counted: their rates stay 0 here, set jump_rate / swap_rate to add
    # them.
    "mocap-lab": SensingParams(
        preset="mocap-lab",
        position_std=0.001,
        heading_std=0.005,
        latency=0.01,
        rate=100.0,
        dropout=0.01,
        pause_rate=15.0 / (55.0 * 60.0),
        pause_min=3.4,
        pause_max=6.4,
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


ObstacleKind = Literal["box", "circle"]
StabilityMode = Literal["composite", "per_car"]
LimitSurfaceModel = Literal["rectangle", "ellipsoid"]
OBSTACLE_KINDS: tuple[ObstacleKind, ...] = get_args(ObstacleKind)
STABILITY_MODES: tuple[StabilityMode, ...] = get_args(StabilityMode)
LIMIT_SURFACE_MODELS: tuple[LimitSurfaceModel, ...] = get_args(LimitSurfaceModel)


@dataclass(frozen=True)
class Obstacle(ParamSet):
    """A static obstacle: ``kind`` "box" (``size`` along its own x, y; ``yaw`` rad) or "circle"."""

    kind: ObstacleKind = "box"
    center: tuple[float, float] = (0.0, 0.0)
    size: tuple[float, float] = (0.5, 0.5)
    yaw: float = 0.0
    radius: float = 0.25

    def validate(self) -> None:
        if self.kind not in OBSTACLE_KINDS:
            raise ScenarioError("kind", f'must be "box" or "circle", got {self.kind!r}')
        if self.kind == "box":
            for i, s in enumerate(self.size):
                number(f"size[{i}]", s, 0.0, lo_open=True)
        else:
            number("radius", self.radius, 0.0, lo_open=True)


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
    stability: StabilityMode = "composite"
    # The composite radius R keeps condition F (which binds at the bare radius R_F) with the
    # formation shifted towards the turn's centre relative to the object by composite_margin m
    # (the cars' placement) plus the creep of a turn of composite_creep_turn rad in the opposite
    # direction just before (allocation.creep m per m of arc):
    # R = (R_F + composite_margin) / (1 - creep * composite_creep_turn)
    composite_margin: float = param(0.02, ge=0.0, le=1.0)
    composite_creep_turn: float = param(1.5707963267948966, ge=0.0, le=2.0 * math.pi)
    # Headroom for the feedback (issue 20): composite turns are planned at (1 + turn_headroom)
    # times the composite radius (never above the per-car bound), the radius the feedback may
    # tighten them to, so it has curvature left to pull back an outward slip. Chosen from the
    # trade-off of path length against final error in docs/results.md; "per_car" plans keep
    # the paper's radius (their headroom is the gap to the composite radius already).
    turn_headroom: float = param(0.1, ge=0.0, le=2.0)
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
    limit_surface: LimitSurfaceModel = "rectangle"

    def validate(self) -> None:
        if self.limit_surface not in LIMIT_SURFACE_MODELS:
            raise ScenarioError(
                "limit_surface", f'must be "rectangle" or "ellipsoid", got {self.limit_surface!r}'
            )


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
    # how the simulated cars really drive (the simulator and stand-in cars only)
    actuation: CarActuation = field(default_factory=CarActuation)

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
    """Validate a parsed scenario table (see docs/scenarios.md) and build a :class:`Scenario`."""
    allowed = {
        "name",
        "object",
        "robots",
        "arena",
        "obstacles",
        "planner",
        "allocation",
        "sensing",
        "actuation",
    }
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
    actuation = from_table(CarActuation, "actuation", data.get("actuation", {}))
    return Scenario(
        name=name,
        object=obj,
        robots=team,
        bounds=bounds,  # type: ignore[arg-type]
        obstacles=obstacles,
        planner=planner,
        allocation=allocation,
        sensing=sensing,
        actuation=actuation,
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
