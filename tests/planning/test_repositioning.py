"""Team repositioning round the object (carpush_common.planning.repositioning): waves, the time bound the
planner charges for a change of face, and CL-CBS's plans checked by its independent validator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carpush_common.clcbs import Instance, mushr_config, validate_paths
from carpush_common.clcbs.model import obstacles_to_arrays
from carpush_common.config import CarModel, Obstacle
from carpush_common.planning.mechanics import max_lateral_offset, spread_positions
from carpush_common.planning.plan import Contact
from carpush_common.planning.repositioning import (
    STAY_TOLERANCE,
    around_object_length,
    face_change_time_bound,
    plan_team_repositioning,
    repositioning_time_bound,
    repositioning_waves,
    steps_of,
)

CAR = CarModel()
OBJECTS = {2: (0.1, 0.8, 0.1), 3: (0.12, 1.2, 0.1), 4: (0.2, 1.8, 0.1)}


def slots(
    count: int, face: str, object_pose=(0.0, 0.0, 0.0), lateral=None
) -> tuple[tuple[float, ...], np.ndarray]:
    """Rear-axle poses (N, 3) of ``count`` cars with their bumpers on ``face`` ("rear" or "front")
    at body y ``lateral`` (default: spread over the face)."""
    size = OBJECTS[count]
    if lateral is None:
        off = max_lateral_offset(size[1], CAR.bumper_width)
        lateral = spread_positions(size[1], count, CAR.bumper_width, off)
    x, n = (-size[0] / 2, (1.0, 0.0)) if face == "rear" else (size[0] / 2, (-1.0, 0.0))
    contacts = [Contact(i, (x, float(y)), n, 0.0, 0.0) for i, y in enumerate(lateral)]
    return size, np.array([c.car_pose(object_pose, CAR) for c in contacts])


def test_waves_of_a_change_of_face_go_outermost_first_one_car_per_end() -> None:
    obj = (0.3, -0.2, 0.7)
    for count, expected in ((3, ((0, 2), (1,))), (4, ((0, 3), (1, 2)))):
        size, rear = slots(count, "rear", obj)
        _, front = slots(count, "front", obj)
        waves = repositioning_waves(obj, size, CAR, rear, front)
        assert not waves.joint and waves.waves == expected
    # two cars: one joint CL-CBS problem
    size, rear = slots(2, "rear", obj)
    _, front = slots(2, "front", obj)
    assert repositioning_waves(obj, size, CAR, rear, front).joint
    # cars arriving from away: one at a time, the outermost slots first
    size, rear = slots(3, "rear", obj)
    far = rear + np.array([-2.0, 0.0, 0.0])
    assert repositioning_waves(obj, size, CAR, far, rear).waves == ((0,), (2,), (1,))
    far2 = slots(2, "rear", obj)[1] + np.array([0.0, 2.5, 1.0])
    assert repositioning_waves(obj, OBJECTS[2], CAR, far2, slots(2, "rear", obj)[1]).waves == (
        (0,),
        (1,),
    )
    # ... but bound for somewhere else than a long face: joint
    assert repositioning_waves(obj, size, CAR, rear, far).joint


def test_waves_within_a_face_move_one_car_at_a_time_towards_free_slots() -> None:
    size, start = slots(4, "rear", lateral=(-0.79, -0.5, 0.0, 0.79))
    _, goal = slots(4, "rear", lateral=(-0.79, -0.2, 0.3, 0.79))
    waves = repositioning_waves((0.0, 0.0, 0.0), size, CAR, start, goal)
    # cars 1 and 2 both move towards +y: car 2 (nearer the +y end) goes first
    assert waves.waves == ((1, 2),) or waves.waves == ((2,), (1,))
    _, goal3 = slots(4, "rear", lateral=(-0.5, -0.2, 0.3, 0.79))
    waves = repositioning_waves((0.0, 0.0, 0.0), size, CAR, start, goal3)
    assert waves.waves == ((2,), (1,), (0,))
    # a car within the stay tolerance of its goal does not move at all
    nudged = start.copy()
    nudged[3, 1] += 0.8 * STAY_TOLERANCE[0]
    assert repositioning_waves((0.0, 0.0, 0.0), size, CAR, start, nudged).waves == ()


def test_around_object_length() -> None:
    half = (0.5, 1.0)
    # nothing in the way: straight
    assert around_object_length((-2.0, 2.0), (2.0, 2.0), half) == pytest.approx(4.0)
    # opposite sides of the box: round one end through two corners
    expected = 2 * math.hypot(1.5, 1.0) + 1.0
    assert around_object_length((-2.0, 0.0), (2.0, 0.0), half) == pytest.approx(expected)


def test_face_change_bound_is_pose_invariant_and_grows_with_the_team() -> None:
    b2, b3, b4 = (
        face_change_time_bound(OBJECTS[n], slots(n, "rear")[1][:, 1], CAR) for n in (2, 3, 4)
    )
    assert 0.0 < b2 < b3 <= b4
    obj = (1.0, 2.0, -2.5)
    size, rear = slots(3, "rear", obj)
    _, front = slots(3, "front", obj)
    assert repositioning_time_bound(obj, size, rear, front, CAR) == pytest.approx(b3)


def check_against_clcbs(count: int, obj: tuple[float, float, float]) -> None:
    """CL-CBS's plan for a change of face: valid for its own validator (swept collisions with
    the object, each other and the walls; motions; starts and goals), and at least the bound."""
    size, rear = slots(count, "rear", obj)
    _, front = slots(count, "front", obj)
    bounds = (-5.0, -5.0, 5.0, 5.0)
    plan = plan_team_repositioning(obj, size, (), bounds, rear, front, CAR, time_limit=120.0)
    bound = repositioning_time_bound(obj, size, rear, front, CAR)
    assert plan.duration >= bound - 1e-9
    assert plan.duration <= 2.0 * bound  # a useful estimate, not only a bound (1.34-1.37 measured)
    cfg = mushr_config(CAR)
    discs, boxes = obstacles_to_arrays(
        [Obstacle("box", (obj[0], obj[1]), (size[0], size[1]), obj[2])]
    )
    instance = Instance(
        starts=tuple(tuple(p) for p in rear),
        goals=tuple(tuple(p) for p in front),
        bounds=bounds,
        discs=discs,
        boxes=boxes,
        touchable=np.array([True]),
    )
    steps = steps_of(plan)
    assert all(len(s) == len(steps[0]) for s in steps)
    violations = validate_paths(instance, cfg, [[tuple(p) for p in s] for s in steps])
    assert not violations, violations[:3]


def test_two_cars_change_face_within_the_bound() -> None:
    check_against_clcbs(2, (0.5, -0.3, 0.7))


@pytest.mark.slow
@pytest.mark.parametrize("count", [3, 4])
def test_three_and_four_cars_change_face_in_waves_within_the_bound(count: int) -> None:
    check_against_clcbs(count, (-0.4, 0.6, 2.0))


@pytest.mark.parametrize(("name", "seed"), [("three_cars_turn", 0), ("obstacles", 0)])
def test_cars_scattered_2_to_3_m_away_reach_their_first_contacts_one_at_a_time(
    name: str, seed: int
) -> None:
    """A mission's first positioning from wherever the cars are (carpush_common.planning.starts): one car
    per wave, valid for CL-CBS's own validator (swept collisions with the object, the obstacles,
    each other and the walls), every car ending at its contact pose."""
    from pathlib import Path

    from carpush_common.config import load_scenario
    from carpush_common.mission.plan_legs import split_legs
    from carpush_common.planning.pipeline import make_plan
    from carpush_common.planning.starts import scattered_car_starts

    scenario = load_scenario(Path(__file__).resolve().parents[2] / "scenarios" / f"{name}.toml")
    obj, size = scenario.object.start, scenario.object.size
    leg = split_legs(make_plan(scenario))[0]
    goals = np.array([c.car_pose(obj, CAR) for c in sorted(leg.contacts, key=lambda c: c.robot)])
    starts = scattered_car_starts(scenario, seed)
    waves = repositioning_waves(obj, size, CAR, starts, goals)
    assert not waves.joint and sorted(w for (w,) in waves.waves) == list(range(len(goals)))
    plan = plan_team_repositioning(
        obj, size, scenario.obstacles, scenario.bounds, starts, goals, CAR, time_limit=20.0
    )
    for path, s, g in zip(plan.paths, starts, goals, strict=True):
        assert np.allclose(path.poses[0], s) and np.allclose(path.poses[-1], g)
    discs, boxes = obstacles_to_arrays(
        [Obstacle("box", (obj[0], obj[1]), (size[0], size[1]), obj[2]), *scenario.obstacles]
    )
    instance = Instance(
        starts=tuple(tuple(p) for p in starts),
        goals=tuple(tuple(p) for p in goals),
        bounds=scenario.bounds,
        discs=discs,
        boxes=boxes,
        touchable=np.array([True] + [False] * (len(boxes) - 1)),
    )
    steps = steps_of(plan)
    violations = validate_paths(instance, mushr_config(CAR), [[tuple(p) for p in s] for s in steps])
    assert not violations, violations[:3]
