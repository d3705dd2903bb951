"""Seeded scenarios nobody tuned for: team size, object size and mass, ground friction, obstacles,
start and goal drawn at random, kept only where the object planner finds a path, so that
accuracy is measured beyond the paper's four cases (``benchmarks/generate_scenarios.py``,
``carpush bench --scenarios DIR``).

Units: m, kg, rad; world frame. The draws come from ``numpy.random.default_rng(seed)`` alone, so
a seed gives the same scenario on every machine (given the same planner).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from carpush_common.config import Scenario, scenario_from_dict
from carpush_common.errors import CarpushError, PlanningError


@dataclass(frozen=True)
class TeamRoom:
    """What a team of ``cars`` pushes and where: object length range (m), square room side (m)."""

    length: tuple[float, float]
    room: float


TEAM_ROOMS: dict[int, TeamRoom] = {
    2: TeamRoom((0.6, 1.0), 8.0),
    3: TeamRoom((1.0, 1.4), 12.0),
    4: TeamRoom((1.4, 1.8), 16.0),
}
MAX_OBSTACLES = 3
MIN_TRAVEL = 2.5  # m between the object's start and goal centres
MAX_DRAWS = 200  # scenarios drawn per seed before giving up


def _draw(rng: np.random.Generator, name: str, cars: int) -> dict[str, Any]:
    """One candidate scenario as the tables of a scenario file."""
    team = TEAM_ROOMS[cars]
    half = team.room / 2.0
    length = float(rng.uniform(*team.length))
    start = (float(rng.uniform(-half + 2.5, -half / 3)), float(rng.uniform(-half / 2, half / 2)))
    th0 = float(rng.uniform(-math.pi / 4, math.pi / 4))
    goal = (float(rng.uniform(0.0, half - 1.5)), float(rng.uniform(-half + 1.5, half - 1.5)))
    th1 = float(rng.uniform(-math.pi, math.pi))
    obstacles = []
    for _ in range(int(rng.integers(0, MAX_OBSTACLES + 1))):
        centre = [float(rng.uniform(-half + 1, half - 1)), float(rng.uniform(-half + 1, half - 1))]
        if rng.random() < 0.5:
            obstacles.append(
                {"kind": "circle", "center": centre, "radius": float(rng.uniform(0.2, 0.5))}
            )
        else:
            size = [float(rng.uniform(0.3, 1.2)), float(rng.uniform(0.3, 1.2))]
            yaw = float(rng.uniform(-math.pi, math.pi))
            obstacles.append({"kind": "box", "center": centre, "size": size, "yaw": yaw})
    data: dict[str, Any] = {
        "name": name,
        "object": {
            "size": [float(rng.uniform(0.1, 0.12)), length, 0.1],
            "mass": float(rng.uniform(1.0, 2.5)),
            "mu_ground": float(rng.uniform(0.3, 0.5)),
            "start": [start[0], start[1], th0],
            "goal": [goal[0], goal[1], th1],
        },
        "robots": {"count": cars, "mu_contact": 0.5, "max_push_force": 4.0},
        "arena": {"bounds": [-half, -half, half, half]},
    }
    if obstacles:
        data["obstacles"] = obstacles
    return data


def _round(v: Any) -> Any:
    """Numbers to 4 decimals (mm, 0.1 mrad): the files stay readable and load the same."""
    if isinstance(v, float):
        return round(v, 4)
    if isinstance(v, list):
        return [_round(x) for x in v]
    if isinstance(v, dict):
        return {k: _round(x) for k, x in v.items()}
    return v


def unseen_scenario(seed: int, cars: int) -> tuple[dict[str, Any], Scenario]:
    """The scenario of ``seed`` for a team of ``cars`` (2, 3 or 4): its file tables and the
    validated :class:`Scenario`. Candidates are drawn until the start is at least
    :data:`MIN_TRAVEL` m from the goal and the object planner finds a path; PlanningError after
    :data:`MAX_DRAWS`."""
    from carpush_common.planning.pipeline import make_plan

    if cars not in TEAM_ROOMS:
        raise CarpushError(f"teams of {sorted(TEAM_ROOMS)} cars, got {cars}")
    rng = np.random.default_rng([seed, cars])
    for _ in range(MAX_DRAWS):
        data = _round(_draw(rng, f"unseen-{cars}cars-{seed}", cars))
        obj = data["object"]
        if math.dist(obj["start"][:2], obj["goal"][:2]) < MIN_TRAVEL:
            continue
        try:
            scenario = scenario_from_dict(data)
            make_plan(scenario)
        except CarpushError:
            continue
        return data, scenario
    raise PlanningError("unreachable", f"no plannable scenario in {MAX_DRAWS} draws of seed {seed}")
