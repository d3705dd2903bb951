"""Scenario to checked plan: radii (mechanics), object path (planner), contacts and forces (allocation)."""

from __future__ import annotations

import dataclasses
import time

from carpush_common.config import Scenario
from carpush_common.errors import PlanningError
from carpush_common.planning import allocation, mechanics, planner
from carpush_common.planning.plan import Plan


def make_plan(scenario: Scenario) -> Plan:
    """Plan the object's path from ``scenario.object.start`` to its goal and allocate every segment.

    The formation's radius comes from ``planner.stability`` (:func:`mechanics.team_radii`: the
    composite contact, or the paper's per-car bound, which is also the fallback where the
    composite one does not hold; the plan says which). Raises PlanningError when no path exists
    (reason "at_goal" when the start already lies at the goal, since a plan has at least one
    segment) and AllocationError when a segment's twist cannot be realised by the team; both name
    the cause. Where no path turns with ``planner.turn_headroom`` (out of budget or unreachable:
    a tight room) the path is planned at the bare bound, and ``stability_note`` says so.
    """
    t0 = time.perf_counter()
    radii = mechanics.team_radii(scenario)
    try:
        path = planner.plan_object_path(scenario, radii.r_min_object)
    except PlanningError as err:
        bare = dataclasses.replace(scenario.planner, turn_headroom=0.0)
        bare_radii = mechanics.team_radii(dataclasses.replace(scenario, planner=bare))
        if err.reason not in ("budget_exhausted", "unreachable") or (
            bare_radii.r_min_object >= radii.r_min_object
        ):
            raise
        path = planner.plan_object_path(scenario, bare_radii.r_min_object)
        note = f"no path with turn_headroom {scenario.planner.turn_headroom} ({err.reason})"
        radii = dataclasses.replace(bare_radii, note=f"{bare_radii.note}; {note}".lstrip("; "))
    if not path.segments:
        obj = scenario.object
        raise PlanningError(
            "at_goal",
            f"object.start {obj.start} already lies at object.goal {obj.goal}: nothing to push",
        )
    t1 = time.perf_counter()
    segments = allocation.allocate_segments(path.segments, scenario, stability=radii.stability)
    t2 = time.perf_counter()
    return Plan(
        scenario=scenario.name,
        r_min_car=radii.r_min_car,
        r_min_object=radii.r_min_object,
        segments=tuple(segments),
        timing={"plan_s": t1 - t0, "allocate_s": t2 - t1},
        stability=radii.stability,
        stability_note=radii.note,
        r_min_per_car=radii.r_min_per_car,
        r_min_composite=radii.r_min_composite,
        face_changes=path.face_changes,
    )
