"""Teams of 3 and 4 cars plan to random goals in rooms a lab has (issue 12).

3 cars with a 1.2 x 0.12 m plank of 2.5 kg in a 12 x 12 m obstacle-free room, 4 cars with a
1.8 x 0.2 m beam of 4 kg in a 16 x 16 m room; the object starts at the room's centre heading +x;
goals are uniform over the room and headings, kept where the formation's footprint fits for some
face. At least 95 % of them must plan. The budget here is a number of expansions, not seconds, so
that the test does not depend on the machine's load: 3000 expansions, which take under 2 s
(``benchmarks/bench_team_planner.py`` measures the rate within 2 s of wall time, and the path
lengths before and after).
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from carpush_common.config import ObjectSpec, RobotsSpec, Scenario
from carpush_common.errors import PlanningError
from carpush_common.planning.mechanics import team_radii
from carpush_common.planning.planner import plan_object_path, random_goals

SETUPS = {3: ((0.12, 1.2, 0.1), 2.5, 6.0), 4: ((0.2, 1.8, 0.1), 4.0, 8.0)}
BUDGET = 3000  # expansions
RATE = 0.95


def room(count: int) -> Scenario:
    size, mass, half = SETUPS[count]
    return Scenario(
        name=f"room-{count}",
        object=ObjectSpec(size=size, mass=mass, start=(0.0, 0.0, 0.0), goal=(0.0, 0.0, 0.0)),
        robots=RobotsSpec(count=count),
        bounds=(-half, -half, half, half),
    )


def planned_share(count: int, n: int, seed: int) -> tuple[float, list[float]]:
    base = room(count)
    radius = team_radii(base).r_min_object
    planner = dataclasses.replace(base.planner, max_expansions=BUDGET, time_limit=120.0)
    ok, lengths = 0, []
    for goal in random_goals(base, n, seed):
        sc = dataclasses.replace(
            base, object=dataclasses.replace(base.object, goal=goal), planner=planner
        )
        try:
            path = plan_object_path(sc, radius)
        except PlanningError as err:
            assert err.reason in ("budget_exhausted", "unreachable"), err
            continue
        end = path.segments[-1].end_pose
        assert math.dist(end[:2], goal[:2]) <= planner.goal_tolerance_xy + 1e-9
        ok += 1
        lengths.append(path.length)
    return ok / n, lengths


@pytest.mark.parametrize(
    ("count", "n"),
    [
        (3, 20),
        (4, 20),
        pytest.param(3, 200, marks=pytest.mark.slow),
        pytest.param(4, 200, marks=pytest.mark.slow),
    ],
)
def test_random_goals_in_a_lab_sized_room_plan(count: int, n: int) -> None:
    radii = team_radii(room(count))
    assert radii.stability == "composite" and radii.r_min_object < 0.5 * radii.r_min_per_car
    share, lengths = planned_share(count, n, seed=12)
    assert share >= RATE, f"{share:.2%} of {n} goals planned"
    # the paths fit a room of this size: none is longer than going round it twice
    half = SETUPS[count][2]
    assert max(lengths) < 2 * 8 * half
