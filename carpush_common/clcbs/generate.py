"""Seeded CL-CBS instances in the benchmark's format, like the benchmark's own: integer start
and goal positions, headings from the four axis directions, point obstacles (discs of the car
configuration's ``obstacle_radius``). Every start and goal is collision-free and apart from the
others by the footprint's circumscribed circle, so an instance is never refused as unsolvable
for its poses alone (it may still be unsolvable: enclosed goals, crowding)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from carpush_common.clcbs.config import ClcbsCarConfig
from carpush_common.clcbs.formats import theta_to_yaw
from carpush_common.errors import ScenarioError

HEADINGS = (0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi)  # rad, counter-clockwise
MAX_DRAWS_PER_POSE = 2000


def _footprint_centre(car: ClcbsCarConfig, x: float, y: float, theta: float) -> tuple[float, float]:
    offset = 0.5 * (car.length_front - car.length_back)
    return x + offset * math.cos(theta), y + offset * math.sin(theta)


def random_instance(
    seed: int, width: int, height: int, agents: int, obstacles: int, car: ClcbsCarConfig
) -> dict[str, Any]:
    """An instance of ``agents`` cars and ``obstacles`` point obstacles on a ``width`` x
    ``height`` m map, as the plain data of the YAML format (``agents``: name, start, goal as
    ``[x, y, yaw]`` with the file's clockwise yaw; ``map``: dimensions, obstacles ``[x, y]``).
    The same seed gives the same instance. Raises ScenarioError when the map cannot hold them."""
    if width < 1 or height < 1 or agents < 1 or obstacles < 0:
        raise ScenarioError(
            "instance",
            f"need a map of at least 1 x 1 m and one agent, got {width} x {height}, "
            f"{agents} agents, {obstacles} obstacles",
        )
    rng = np.random.default_rng(seed)
    reach = math.hypot(0.5 * (car.length_front + car.length_back), 0.5 * car.width)
    edge = math.ceil(max(car.length_front, car.length_back, 0.5 * car.width))
    if 2 * edge >= min(width, height):
        raise ScenarioError("map.dimensions", f"{width} x {height} m cannot hold one car")
    obs = [
        (float(rng.integers(0, width + 1)), float(rng.integers(0, height + 1)))
        for _ in range(obstacles)
    ]
    taken: list[list[tuple[float, float]]] = [[], []]  # footprint centres of starts, goals

    def draw(which: int) -> tuple[float, float, float]:
        for _ in range(MAX_DRAWS_PER_POSE):
            x = float(rng.integers(edge, width - edge + 1))
            y = float(rng.integers(edge, height - edge + 1))
            theta = HEADINGS[int(rng.integers(0, 4))]
            cx, cy = _footprint_centre(car, x, y, theta)
            if any(math.dist((cx, cy), o) <= reach + car.obstacle_radius for o in obs):
                continue
            if any(math.dist((cx, cy), c) <= 2.0 * reach for c in taken[which]):
                continue
            taken[which].append((cx, cy))
            return x, y, theta
        raise ScenarioError(
            "instance",
            f"no free pose left for {agents} agents among {obstacles} obstacles on "
            f"{width} x {height} m: use fewer of either or a larger map",
        )

    def row(pose: tuple[float, float, float]) -> list[float]:
        yaw = math.remainder(theta_to_yaw(pose[2]), 2.0 * math.pi)  # (-pi, pi], as the files do
        return [int(pose[0]), int(pose[1]), round(3.14 if yaw <= -3.14 else yaw, 2)]

    rows = []
    for i in range(agents):
        start, goal = draw(0), draw(1)
        rows.append({"start": row(start), "name": f"agent{i}", "goal": row(goal)})
    points = [[int(x), int(y)] for x, y in obs]
    return {"agents": rows, "map": {"dimensions": [width, height], "obstacles": points}}
