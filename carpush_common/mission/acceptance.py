"""What the coordinator decides when it accepts a mission, as pure objects: where the plan starts,
which plan it reuses, and how CL-CBS's repositioning paths become the cars' references.

- :class:`MissionPlanner`: a mission is planned from the scenario's start while the object's
  measured pose lies within :data:`START_DISTANCE` and :data:`START_HEADING` of it (the same plan
  for every trial, as in the paper), else from the measured pose; to the request's goal, or the
  scenario's. The last :data:`PLAN_CACHE` plans are kept by (start, goal), the oldest dropped
  first.
- :func:`clcbs_path_to_reference` and :func:`make_repositioner`: the repositioning planner a
  :class:`carpush_common.mission.legs.Mission` calls (CL-CBS, in waves for a change of face).

No I/O, no clock: the coordinator (services/coordinator.py) passes the measured pose in and
publishes what comes out. World poses (m, m, rad).
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from carpush_common.config import Scenario
from carpush_common.errors import CarpushError
from carpush_common.geometry import FloatArray, Pose, wrap_angle
from carpush_common.mission.positioning import RepositionFn
from carpush_common.planning.plan import Plan

# the object's measured start within this of the scenario's start (m, rad): plan from the
# scenario's start; farther: from the measurement
START_DISTANCE = 0.1
START_HEADING = 0.2
PLAN_CACHE = 16  # plans kept, by (start, goal)


class MissionPlanner:
    """Plans the missions of one ``scenario`` with ``make`` (scenario -> allocated plan, e.g.
    :func:`carpush_common.planning.pipeline.make_plan`); see the module docstring."""

    def __init__(
        self,
        scenario: Scenario,
        make: Callable[[Scenario], Plan],
        capacity: int = PLAN_CACHE,
        start_distance: float = START_DISTANCE,
        start_heading: float = START_HEADING,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"the plan cache holds at least 1 plan, got {capacity}")
        self.scenario = scenario
        self._make = make
        self.capacity = capacity
        self.start_distance = start_distance
        self.start_heading = start_heading
        self._plans: OrderedDict[tuple[Pose, Pose], Plan] = OrderedDict()
        self.made = 0  # plans made (the rest came from the cache)

    def start_for(self, measured: Pose) -> Pose:
        """The pose a mission plans from when the object was measured at ``measured``."""
        start = self.scenario.object.start
        if (
            math.dist(start[:2], measured[:2]) > self.start_distance
            or abs(wrap_angle(start[2] - measured[2])) > self.start_heading
        ):
            return measured
        return start

    def plan(self, measured: Pose, goal: Pose | None = None) -> tuple[Scenario, Plan]:
        """The mission's scenario (start and goal replaced) and its plan. Raises CarpushError:
        ScenarioError for a start or goal outside the arena, PlanningError or AllocationError
        when no plan exists (nothing is cached then)."""
        start = self.start_for(measured)
        goal = self.scenario.object.goal if goal is None else goal
        scenario = dataclasses.replace(
            self.scenario,
            object=dataclasses.replace(self.scenario.object, start=start, goal=goal),
        )
        plan = self._plans.get((start, goal))
        if plan is None:
            plan = self._make(scenario)
            self.made += 1
            self._plans[(start, goal)] = plan
            while len(self._plans) > self.capacity:
                self._plans.popitem(last=False)
        return scenario, plan

    def __len__(self) -> int:
        return len(self._plans)


def clcbs_path_to_reference(
    times: FloatArray, poses: FloatArray, direction: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A CL-CBS timed path as (times from 0, poses, signed speeds): the speed at sample k is that
    of the constant-curvature arc from pose k to pose k + 1 (zero at the end and while waiting).
    ``times`` (K,) s strictly increasing, ``poses`` (K, 3), ``direction`` (K,): +1 forwards,
    -1 reversing into sample k, 0 waiting. Raises CarpushError for times that do not increase."""
    n = len(times)
    speeds = np.zeros(n)
    for k in range(n - 1):
        dt = float(times[k + 1] - times[k])
        if not dt > 0.0:
            raise CarpushError(
                f"repositioning path: sample {k + 1} at {times[k + 1]} s is not after {times[k]} s"
            )
        chord = float(np.hypot(*(poses[k + 1, :2] - poses[k, :2])))
        dth = abs(wrap_angle(float(poses[k + 1, 2] - poses[k, 2])))
        arc = chord if dth < 1e-9 else chord * (dth / 2) / math.sin(dth / 2)
        speeds[k] = float(direction[k + 1]) * arc / dt
    return times - times[0], poses, speeds


def make_repositioner(scenario: Scenario, time_limit: float) -> RepositionFn:
    """The CL-CBS repositioning call the mission uses: one CL-CBS problem within a face, waves of
    them for a change of face (carpush_common.planning.repositioning; ``time_limit`` s per problem)."""
    from carpush_common.planning.repositioning import plan_team_repositioning

    def reposition(
        object_pose: Pose, starts: FloatArray, goals: FloatArray
    ) -> list[tuple[FloatArray, FloatArray, FloatArray]]:
        plan = plan_team_repositioning(
            object_pose,
            scenario.object.size,
            scenario.obstacles,
            scenario.bounds,
            starts,
            goals,
            car=scenario.robots.car,
            time_limit=time_limit,
        )
        return [
            clcbs_path_to_reference(
                np.asarray(p.times, dtype=float),
                np.asarray(p.poses, dtype=float),
                np.asarray(p.direction, dtype=float),
            )
            for p in plan.paths
        ]

    return reposition
