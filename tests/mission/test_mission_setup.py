"""The coordinator's mission setup without a network: where a plan starts, the plan cache,
CL-CBS paths as references (carpush_common/mission/acceptance.py), and which members a mission needs
(membership.Members.mission_needs, safety.MemberMonitor.refusal)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carpush_common.config import Scenario
from carpush_common.errors import CarpushError, PlanningError, ScenarioError
from carpush_common.fleet.membership import Members
from carpush_common.fleet.safety import MemberMonitor, SafetyParams
from carpush_common.mission.acceptance import (
    START_DISTANCE,
    START_HEADING,
    MissionPlanner,
    clcbs_path_to_reference,
)
from carpush_common.planning.plan import Plan, Segment

SCENARIO = Scenario(name="fake")
START = SCENARIO.object.start
GOAL = SCENARIO.object.goal


class Maker:
    """A stand-in planner: one straight segment from the scenario's start, and the scenarios it
    was asked for (a real make_plan runs in tests/fleets/test_fleet.py through the coordinator)."""

    def __init__(self) -> None:
        self.asked: list[Scenario] = []

    def __call__(self, scenario: Scenario) -> Plan:
        self.asked.append(scenario)
        s, g = scenario.object.start, scenario.object.goal
        length = math.dist(s[:2], g[:2])
        seg = Segment("straight", s, g, length, None, (0.1, 0.0, 0.0))
        return Plan(scenario.name, r_min_car=1.0, r_min_object=1.0, segments=(seg,))


def test_a_start_near_the_scenarios_plans_from_the_scenarios_start() -> None:
    planner = MissionPlanner(SCENARIO, Maker())
    x, y, th = START
    near = (x + 0.9 * START_DISTANCE, y, th - 0.9 * START_HEADING)
    assert planner.start_for(near) == START
    far = (x + 1.1 * START_DISTANCE, y, th)
    assert planner.start_for(far) == far
    turned = (x, y, th + 1.1 * START_HEADING)
    assert planner.start_for(turned) == turned
    # headings compare on the circle: 2 pi away is the same heading
    assert planner.start_for((x, y, th + 2 * math.pi)) == START


def test_plans_are_reused_by_start_and_goal_and_the_oldest_go_first() -> None:
    make = Maker()
    planner = MissionPlanner(SCENARIO, make, capacity=2)
    scenario, plan = planner.plan(START)
    assert scenario.object.start == START and scenario.object.goal == GOAL
    assert planner.plan(START)[1] is plan and make.asked == [scenario]
    other = (GOAL[0], GOAL[1] + 0.5, GOAL[2])
    s2, p2 = planner.plan(START, other)
    assert s2.object.goal == other and p2 is not plan and planner.made == 2
    far = (START[0] + 1.0, START[1], START[2])
    planner.plan(far)  # a third plan: the first one is dropped
    assert len(planner) == 2 and planner.made == 3
    assert planner.plan(START)[1] is not plan and planner.made == 4
    assert planner.plan(START, other)[1] is not p2  # dropped by the re-made first one


def test_a_failed_plan_is_not_cached_and_says_why() -> None:
    calls = []

    def failing(scenario: Scenario) -> Plan:
        calls.append(scenario)
        raise PlanningError("unreachable", "walled in")

    planner = MissionPlanner(SCENARIO, failing)
    for _ in range(2):
        with pytest.raises(PlanningError, match="walled in"):
            planner.plan(START)
    assert len(calls) == 2 and len(planner) == 0
    with pytest.raises(ScenarioError):  # a goal outside the arena: the scenario's own check
        planner.plan(START, (9000.0, 0.0, 0.0))
    assert len(calls) == 2


def test_clcbs_paths_with_times_that_do_not_increase_are_refused() -> None:
    poses = np.zeros((3, 3))
    with pytest.raises(CarpushError, match=r"sample 2 at 0\.5 s is not after 0\.5 s"):
        clcbs_path_to_reference(np.array([0.0, 0.5, 0.5]), poses, np.zeros(3))


@pytest.mark.parametrize("real", [False, True])
def test_a_mission_needs_the_sim_every_car_and_on_real_cars_every_adapter(real: bool) -> None:
    need, heard = Members(2, drivers=real).mission_needs()
    drivers = ["driver/0", "driver/1"] if real else []
    assert heard == ["car/0", "car/1", *drivers]
    assert need == ["sim", *heard]


def test_a_refusal_names_the_missing_and_the_silent_members() -> None:
    need, heard = Members(2).mission_needs()
    m = MemberMonitor(Members(2).token_holders(), SafetyParams())
    assert m.refusal(need, 0.0, heard) == "missing services: car/0, car/1, sim"
    for s in ("sim", "car/0", "car/1"):
        m.token(s, True, 0.0)
    m.heard("car/0", 0.0)
    later = SafetyParams().lost_after + 0.01
    assert m.refusal(need, 0.0, heard) == "no heartbeat within 0.25 s from: car/1"
    m.heard("car/1", 0.0)
    assert m.refusal(need, 0.0, heard) == ""
    m.token("car/0", False, later)
    assert m.refusal(need, later, heard) == (
        "missing services: car/0; no heartbeat within 0.25 s from: car/1"
    )
