"""CL-CBS parameters: the car's footprint and motion primitives, costs, and search bounds.

Lengths in m, angles in rad, times in s. A car's pose is its rear-axle middle and heading; the
footprint is the rectangle from ``length_back`` behind the rear axle to ``length_front`` ahead of it,
``width`` wide. One time step is one motion primitive of arc length ``step`` (or a wait).

Two presets: :data:`BENCHMARK` (the scale of the CL-CBS benchmark, ../shared/reference/clcbs.md)
and :func:`mushr_config` (MuSHR cars repositioning around a pushed object). The only file I/O is
:func:`load_car_config` (YAML), which also reads the reference implementation's ``config.yaml``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from carpush_common.config import CarModel, _number
from carpush_common.errors import ScenarioError

BOUNDS_MODES = ("pose", "body")


@dataclass(frozen=True)
class ClcbsCarConfig:
    """One car-like robot as CL-CBS sees it, and the cost of its moves.

    ``step``: arc length (m) of one motion primitive, driven in one time step; a turning primitive
    follows the minimum ``turning_radius`` and turns ``step / turning_radius`` rad.
    Costs: a primitive costs ``step`` times ``penalty_turning`` when it turns, times
    ``penalty_reversing`` when it drives backwards, times ``penalty_direction_change`` when it
    reverses the direction of the previous move; a wait costs ``wait_cost`` (m).
    ``obstacle_radius``: radius (m) of the discs that the benchmark's point obstacles stand for.
    ``safety_margin``: clearance (m) the planner keeps from static obstacles;
    ``agent_margin``: clearance (m) it keeps between cars.
    ``bounds_mode``: "pose" keeps the rear-axle point inside the map (as the reference does),
    "body" keeps the whole footprint inside.
    ``speed``: m/s at which one full ``step`` is driven; sets the duration of a time step.
    ``constraint_extra_steps``: CBS constraints hold for this many steps after the conflict.
    """

    turning_radius: float = 3.0
    step: float = 2.118
    length_front: float = 2.0
    length_back: float = 1.0
    width: float = 2.0
    allow_reverse: bool = True
    penalty_turning: float = 1.5
    penalty_reversing: float = 2.0
    penalty_direction_change: float = 2.0
    wait_cost: float = 2.118
    obstacle_radius: float = 0.8
    safety_margin: float = 0.0
    agent_margin: float = 0.0
    bounds_mode: str = "pose"
    speed: float = 1.0
    constraint_extra_steps: int = 2

    def __post_init__(self) -> None:
        for name in ("turning_radius", "step", "length_front", "width", "speed"):
            _number(name, getattr(self, name), 0.0, lo_open=True)
        for name in (
            "length_back",
            "obstacle_radius",
            "safety_margin",
            "agent_margin",
            "wait_cost",
        ):
            _number(name, getattr(self, name), 0.0)
        for name in ("penalty_turning", "penalty_reversing", "penalty_direction_change"):
            _number(name, getattr(self, name), 1.0)
        if self.step > math.pi * self.turning_radius:
            raise ScenarioError(
                "step", f"must turn less than pi per step (<= {math.pi * self.turning_radius:.3f})"
            )
        if self.bounds_mode not in BOUNDS_MODES:
            raise ScenarioError(
                "bounds_mode", f"must be one of {BOUNDS_MODES}, got {self.bounds_mode!r}"
            )
        if not isinstance(self.allow_reverse, bool):
            raise ScenarioError(
                "allow_reverse", f"expected true or false, got {self.allow_reverse!r}"
            )
        if (
            not isinstance(self.constraint_extra_steps, int)
            or not 0 <= self.constraint_extra_steps <= 50
        ):
            raise ScenarioError(
                "constraint_extra_steps",
                f"must be an integer in [0, 50], got {self.constraint_extra_steps!r}",
            )

    @property
    def step_angle(self) -> float:
        """Heading change (rad) of one turning primitive."""
        return self.step / self.turning_radius

    @property
    def dt(self) -> float:
        """Duration (s) of one time step."""
        return self.step / self.speed


def step_cost(car: ClcbsCarConfig, kappa: float, length: float, last_dir: int) -> tuple[float, int]:
    """Cost (m) of one step of curvature ``kappa`` and signed ``length`` after a move in
    direction ``last_dir`` (+1, -1, 0 none yet), and the direction after it (a wait keeps it)."""
    if length == 0.0:
        return car.wait_cost, last_dir
    c = abs(length)
    if kappa != 0.0:
        c *= car.penalty_turning
    d = 1 if length > 0 else -1
    if d < 0:
        c *= car.penalty_reversing
    if last_dir != 0 and d != last_dir:
        c *= car.penalty_direction_change
    return c, d


@dataclass(frozen=True)
class ClcbsSearchParams:
    """Bounds and resolutions of the two search levels.

    The low level's closed set has cells of ``xy_resolution`` m and ``heading_bins`` headings per
    turn, per time step up to the last time any constraint or moving obstacle matters (the
    defaults, one step's length and about one step's turn, are the reference's cells). A search
    that runs out of states at that resolution is repeated with ``fine_xy_resolution`` and
    ``fine_heading_bins`` (equal to the first: never), so narrow passages are not lost to coarse
    cells. The 2D
    heuristic runs Dijkstra on a grid of ``grid_resolution`` m. The analytic Reeds-Shepp (Dubins)
    shot to the goal is tried from every expanded node within ``analytic_radius`` m of the goal.
    ``heuristic_weight`` >= 1 trades optimality for speed (1.1 took a third less CPU than 1.0 on
    the 50x50 benchmark with 10 cars, at the same mean sum of costs; 1.3 took 29 % less CPU than
    1.1 on five 100x100 / 20-car instances, for 0.7 % more cost). Swept collision checks are
    exact up to ``collision_tolerance`` m (never missed; a motion closer than that to touching
    counts as a collision for the planner). With ``batch_size`` 0 and more than
    ``fallback_batch_size`` cars (0: never), all cars are searched together for ``fallback_after``
    of the time limit, then, if that failed, in batches of ``fallback_batch_size``.

    The high level is a focal search (as in ECBS): among the open nodes whose sum of costs is
    within ``focal_weight`` (>= 1) of the lowest, it expands the one with the fewest conflicting
    pairs of cars; a solution therefore costs at most ``focal_weight`` times the lowest sum of
    costs of any open node (1: best first on the sum of costs, as CBS; 1.1 took a fifth of the
    CPU time of 1.0 on four hard 100x100 / 20-car instances, for 0.3 % more cost). ``bypass`` adopts a
    child's path in its parent when it costs no more and removes conflicts (improved CBS).
    """

    xy_resolution: float = 2.118
    heading_bins: int = 9
    fine_xy_resolution: float = 1.0
    fine_heading_bins: int = 36
    grid_resolution: float = 1.0
    analytic_radius: float = 9.0
    heuristic_weight: float = 1.3
    collision_tolerance: float = 1e-3
    low_level_max_expansions: int = 50_000
    low_level_time_limit: float = 20.0
    high_level_max_nodes: int = 20_000
    time_limit: float = 60.0
    batch_size: int = 0  # 0: all robots in one batch (see fallback_batch_size)
    fallback_batch_size: int = 10  # with batch_size 0 and more cars: batches after a timeout
    fallback_after: float = 0.25  # fraction of the time limit given to all cars at once
    focal_weight: float = 1.1
    bypass: bool = True

    def __post_init__(self) -> None:
        for name in (
            "xy_resolution",
            "fine_xy_resolution",
            "grid_resolution",
            "analytic_radius",
            "collision_tolerance",
            "low_level_time_limit",
            "time_limit",
        ):
            _number(name, getattr(self, name), 0.0, lo_open=True)
        _number("heuristic_weight", self.heuristic_weight, 1.0, 100.0)
        _number("fallback_after", self.fallback_after, 0.0, 1.0, lo_open=True)
        _number("focal_weight", self.focal_weight, 1.0, 100.0)
        if not isinstance(self.bypass, bool):
            raise ScenarioError("bypass", f"expected true or false, got {self.bypass!r}")
        for name, lo in (
            ("heading_bins", 4),
            ("fine_heading_bins", 4),
            ("low_level_max_expansions", 1),
            ("high_level_max_nodes", 1),
            ("batch_size", 0),
            ("fallback_batch_size", 0),
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or v < lo:
                raise ScenarioError(name, f"must be an integer >= {lo}, got {v!r}")


BENCHMARK = ClcbsCarConfig()
"""The CL-CBS benchmark scale: R 3 m, 0.706 rad (2.118 m) per step, LF 2, LB 1, W 2, discs 0.8 m."""


def mushr_config(
    car: CarModel | None = None,
    steer: float = 0.314,
    step: float = 0.15,
    speed: float = 0.4,
    safety_margin: float = 0.03,
) -> ClcbsCarConfig:
    """Repositioning MuSHR cars around a pushed object: footprint from :class:`CarModel`
    (``chassis_rear`` behind the rear axle to ``bumper_front``, ``chassis_width`` wide), turning
    radius ``wheelbase / tan(steer)`` (0.314 rad leaves the controller steering margin below the
    car's limit: R = 0.89 m), reverse allowed, ``step`` m per time step driven at ``speed`` m/s,
    the whole body kept inside the arena."""
    car = car if car is not None else CarModel()
    radius = car.wheelbase / math.tan(steer)
    return ClcbsCarConfig(
        turning_radius=radius,
        step=step,
        length_front=car.bumper_front,
        length_back=car.chassis_rear,
        width=car.chassis_width,
        allow_reverse=True,
        wait_cost=step,
        obstacle_radius=0.0,
        safety_margin=safety_margin,
        bounds_mode="body",
        speed=speed,
    )


# The reference implementation's config.yaml keys and what they map to.
_REFERENCE_KEYS = {
    "r": "turning_radius",
    "penaltyTurning": "penalty_turning",
    "penaltyReversing": "penalty_reversing",
    "penaltyCOD": "penalty_direction_change",
    "carWidth": "width",
    "LF": "length_front",
    "LB": "length_back",
    "obsRadius": "obstacle_radius",
    "constraintWaitTime": "constraint_extra_steps",
}


def car_config_from_dict(
    data: Mapping[str, Any], base: ClcbsCarConfig = BENCHMARK
) -> ClcbsCarConfig:
    """Build a :class:`ClcbsCarConfig` from a mapping of its field names, overriding ``base``.

    The reference's keys (``r``, ``deltat``, ``LF``, ``LB``, ``carWidth``, ``obsRadius``,
    ``penaltyTurning``, ``penaltyReversing``, ``penaltyCOD``, ``constraintWaitTime``) are accepted
    too; ``deltat`` (rad per step) sets ``step = r * deltat``; ``mapResolution`` is ignored.
    """
    if not isinstance(data, Mapping):
        raise ScenarioError("car", f"expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(ClcbsCarConfig)}
    kwargs: dict[str, Any] = {}
    deltat = None
    for key, value in data.items():
        if key == "deltat":
            deltat = _number("deltat", value, 0.0, lo_open=True)
            continue
        if key == "mapResolution":
            continue
        name = _REFERENCE_KEYS.get(key, key)
        if name not in fields:
            raise ScenarioError(key, f"unknown field (allowed: {', '.join(sorted(fields))})")
        default = getattr(base, name)
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise ScenarioError(key, f"expected true or false, got {value!r}")
            kwargs[name] = value
        elif isinstance(default, str):
            if not isinstance(value, str):
                raise ScenarioError(key, f"expected a string, got {value!r}")
            kwargs[name] = value
        elif isinstance(default, int):
            v = _number(key, value)
            if not v.is_integer():
                raise ScenarioError(key, f"expected an integer, got {value!r}")
            kwargs[name] = int(v)
        else:
            kwargs[name] = _number(key, value)
    if deltat is not None:
        kwargs["step"] = kwargs.get("turning_radius", base.turning_radius) * deltat
        kwargs.setdefault("wait_cost", kwargs["step"])
    return dataclasses.replace(base, **kwargs)


def load_car_config(path: str | Path, base: ClcbsCarConfig = BENCHMARK) -> ClcbsCarConfig:
    """Read a car configuration YAML file (see :func:`car_config_from_dict`)."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except OSError as err:
        raise ScenarioError(str(p), f"cannot read: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise ScenarioError(str(p), f"not valid YAML: {err}") from None
    return car_config_from_dict(data or {}, base)


def mushr_search_params(time_limit: float = 10.0) -> ClcbsSearchParams:
    """Search resolutions for MuSHR-scale repositioning (steps of about 0.15 m)."""
    return ClcbsSearchParams(
        heuristic_weight=1.1,
        xy_resolution=0.1,
        heading_bins=36,
        fine_xy_resolution=0.1,
        fine_heading_bins=36,
        grid_resolution=0.1,
        analytic_radius=1.5,
        time_limit=time_limit,
        low_level_time_limit=max(1.0, 0.5 * time_limit),
    )
