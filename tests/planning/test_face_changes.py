"""Pushing from either long face (issue 12): the planner's changes of face, the segments and
twists of front-face pushes, their allocation, and plan.json."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from carpush_common.config import ObjectSpec, PlannerParams, RobotsSpec, Scenario, load_scenario
from carpush_common.errors import AllocationError, PlanningError
from carpush_common.geometry import (
    compose,
    integrate_twist,
    rectangle,
    transform_points,
    wrap_angle,
)
from carpush_common.planning.allocation import allocate, allocate_segments, renumber_like
from carpush_common.planning.mechanics import team_radii
from carpush_common.planning.plan import Contact, Plan
from carpush_common.planning.planner import (
    face_change_cost,
    face_reference,
    footprint_fits,
    formation_footprint,
    plan_object_path,
    random_goals,
    reference_offset,
)

ROOT = Path(__file__).resolve().parents[2]


def bundled_face_change() -> Scenario:
    """scenarios/face_change.toml with a budget in expansions only (about 3000 needed; the
    wall-clock limit would make the test depend on the machine's load)."""
    sc = load_scenario(ROOT / "scenarios" / "face_change.toml")
    return dataclasses.replace(sc, planner=dataclasses.replace(sc.planner, time_limit=120.0))


def three_cars(start, goal, bounds=(-6.0, -6.0, 6.0, 6.0), **planner) -> Scenario:
    return Scenario(
        name="faces",
        object=ObjectSpec(size=(0.12, 1.2, 0.1), mass=2.5, start=start, goal=goal),
        robots=RobotsSpec(count=3),
        bounds=bounds,
        planner=PlannerParams(**planner),
    )


def footprint_world(scenario: Scenario, object_pose, face: str) -> list[np.ndarray]:
    """The formation's footprint (object and the cars' band behind the pushed face), world."""
    turned = compose(object_pose, (0.0, 0.0, math.pi if face == "front" else 0.0))
    return [transform_points(turned, poly) for poly in formation_footprint(scenario)]


def check_chain(scenario: Scenario, segments, changes) -> None:
    """Segments chain from the start to the goal; each integrates to its end; front-face pushes
    move the object along body -x; the changes of face sit between segments of either face,
    where the object waits; the footprint stays in the arena."""
    assert segments[0].start_pose == pytest.approx(scenario.object.start)
    for a, b in itertools.pairwise(segments):
        assert a.end_pose == b.start_pose
    speed = scenario.robots.car.push_speed
    for seg in segments:
        end = integrate_twist(seg.start_pose, seg.twist, seg.duration)
        assert end[:2] == pytest.approx(seg.end_pose[:2], abs=1e-6)
        assert abs(wrap_angle(end[2] - seg.end_pose[2])) < 1e-6
        assert seg.face in ("rear", "front")
        assert seg.twist[0] == pytest.approx(speed if seg.face == "rear" else -speed)
        if seg.kind != "straight":
            assert math.copysign(1.0, seg.twist[2]) == (1.0 if seg.kind == "left" else -1.0)
        xmin, ymin, xmax, ymax = scenario.bounds
        for tau in np.linspace(0.0, seg.duration, 12):
            for poly in footprint_world(
                scenario, integrate_twist(seg.start_pose, seg.twist, tau), seg.face
            ):
                assert poly[:, 0].min() >= xmin - 1e-6 and poly[:, 0].max() <= xmax + 1e-6
                assert poly[:, 1].min() >= ymin - 1e-6 and poly[:, 1].max() <= ymax + 1e-6
    for fc in changes:
        before, after = segments[fc.after_segment], segments[fc.after_segment + 1]
        assert (before.face, after.face) == (fc.from_face, fc.to_face)
        assert before.face != after.face
        assert fc.object_pose == before.end_pose == after.start_pose
        assert fc.estimated_duration > 0.0
    faces_change = [i for i in range(len(segments) - 1) if segments[i].face != segments[i + 1].face]
    assert faces_change == [fc.after_segment for fc in changes]
    goal = scenario.object.goal
    assert math.dist(segments[-1].end_pose[:2], goal[:2]) <= scenario.planner.goal_tolerance_xy


def test_face_reference_is_the_rear_formation_of_the_object_turned_round() -> None:
    sc = three_cars((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    x_axle = reference_offset(sc)
    obj = (1.0, -2.0, 0.4)
    rear = face_reference(obj, 0, x_axle)
    front = face_reference(obj, 1, x_axle)
    assert rear == pytest.approx(compose(obj, (x_axle, 0.0, 0.0)))
    # the front formation's reference point sits behind the front face, heading into it
    assert front[:2] == pytest.approx(compose(obj, (-x_axle, 0.0, 0.0))[:2])
    assert abs(wrap_angle(front[2] - obj[2] - math.pi)) < 1e-12
    # a car on the front face is the rear formation's car of the object turned by pi
    car = sc.robots.car
    c = Contact(0, (0.06, 0.3), (-1.0, 0.0), 0.0, 0.0)
    mirrored = Contact(0, (-0.06, -0.3), (1.0, 0.0), 0.0, 0.0)
    turned = compose(obj, (0.0, 0.0, math.pi))
    assert c.car_pose(obj, car)[:2] == pytest.approx(mirrored.car_pose(turned, car)[:2])


def test_a_goal_behind_the_object_is_pushed_from_its_front_face() -> None:
    # a corridor too narrow to turn in: forward only from the rear face it cannot be reached
    sc = three_cars((2.0, 0.0, 0.0), (-2.0, 0.0, 0.0), bounds=(-4.0, -1.2, 4.0, 1.2))
    path = plan_object_path(sc, team_radii(sc).r_min_object)
    assert [s.face for s in path.segments] == ["front"] and path.segments[0].kind == "straight"
    assert path.length == pytest.approx(4.0, abs=1e-6)
    forward_only = dataclasses.replace(sc, planner=PlannerParams(face_changes=False))
    with pytest.raises(PlanningError):
        plan_object_path(forward_only, team_radii(sc).r_min_object)


def test_the_bundled_face_change_plans_a_cusp_and_allocates_both_faces() -> None:
    sc = bundled_face_change()
    path = plan_object_path(sc, team_radii(sc).r_min_object)
    assert len(path.face_changes) == 1
    check_chain(sc, path.segments, path.face_changes)
    cost, duration = face_change_cost(sc)
    assert path.face_changes[0].estimated_duration == pytest.approx(duration)
    assert cost == pytest.approx(duration * sc.robots.car.push_speed)
    segs = allocate_segments(path.segments, sc)
    for seg in segs:
        x = -0.06 if seg.face == "rear" else 0.06
        assert all(c.point[0] == pytest.approx(x) for c in seg.contacts)
    # each car keeps its side of the object across the change of face (it goes round its end)
    fc = path.face_changes[0].after_segment
    side = {c.robot: math.copysign(1.0, c.point[1]) for c in segs[fc].contacts}
    assert {c.robot: math.copysign(1.0, c.point[1]) for c in segs[fc + 1].contacts} == side


def two_cars_in_a_small_room(**planner) -> Scenario:
    """Two cars, the paper's bar, a 6 x 6 m room: the goal needs a change of face."""
    planner.setdefault("max_expansions", 3000)
    return Scenario(
        name="small-room",
        object=ObjectSpec(start=(0.4, -0.1, 0.0), goal=(-2.1, 0.9, -math.pi / 2)),
        bounds=(-3.0, -3.0, 3.0, 3.0),
        planner=PlannerParams(**planner),
    )


def test_changes_of_face_need_room_round_the_object() -> None:
    sc = two_cars_in_a_small_room()
    path = plan_object_path(sc, team_radii(sc).r_min_object)
    assert len(path.face_changes) >= 1  # 1 at the bare composite radius, 2 with the headroom
    check_chain(sc, path.segments, path.face_changes)
    # the cars need face_change_room m of floor round the object to go round it
    fc = path.face_changes[0].object_pose
    room = sc.planner.face_change_room
    corners = transform_points(fc, rectangle(-0.05 - room, 0.05 + room, -0.4 - room, 0.4 + room))
    assert corners.min() >= -3.0 - 1e-6 and corners.max() <= 3.0 + 1e-6
    cramped = two_cars_in_a_small_room(face_change_room=20.0)
    with pytest.raises(PlanningError):
        plan_object_path(cramped, team_radii(sc).r_min_object)


def test_a_room_too_tight_for_the_headroom_is_planned_at_the_bare_bound() -> None:
    """With turn_headroom 0.2 the small room has no path within 3000 expansions; the plan then
    turns at the composite bound itself (1.456 m) and says why."""
    from carpush_common.planning.pipeline import make_plan

    sc = two_cars_in_a_small_room(turn_headroom=0.2, time_limit=60.0)
    with pytest.raises(PlanningError, match="budget_exhausted"):
        plan_object_path(sc, team_radii(sc).r_min_object)
    plan = make_plan(sc)
    assert plan.stability == "composite"
    assert plan.r_min_object == pytest.approx(plan.r_min_composite)
    assert plan.r_min_object == pytest.approx(1.456, abs=1e-3)
    assert plan.stability_note == "no path with turn_headroom 0.2 (budget_exhausted)"


def test_face_change_cost_is_the_weighted_time_bound() -> None:
    sc = two_cars_in_a_small_room()
    cost, duration = face_change_cost(sc)
    cost2, duration2 = face_change_cost(
        dataclasses.replace(sc, planner=dataclasses.replace(sc.planner, face_change_weight=2.6))
    )
    assert duration2 == pytest.approx(2.0 * duration) and cost2 == pytest.approx(2.0 * cost)
    assert cost == pytest.approx(duration * sc.robots.car.push_speed)


def test_footprint_fits_either_face() -> None:
    sc = three_cars((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    # against the +x wall, heading -x: the rear face is towards the wall, so only the front
    # formation (cars towards -x) fits
    pose = (5.5, 0.0, math.pi)
    assert footprint_fits(sc, pose)
    assert not footprint_fits(sc, pose, faces=(0,))
    assert not footprint_fits(sc, (6.5, 0.0, 0.0))


def test_random_goals_fit_are_seeded_and_fail_clearly_where_nothing_fits() -> None:
    sc = three_cars((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    goals = random_goals(sc, 20, seed=3)
    assert goals == random_goals(sc, 20, seed=3) != random_goals(sc, 20, seed=4)
    xmin, ymin, xmax, ymax = sc.bounds
    for g in goals:
        assert footprint_fits(sc, g) and math.dist(g[:2], sc.object.start[:2]) > 0.3
        assert xmin <= g[0] <= xmax and ymin <= g[1] <= ymax and -math.pi <= g[2] <= math.pi
    tiny = dataclasses.replace(
        three_cars((0.0, 0.0, 0.0), (0.1, 0.0, 0.0)), bounds=(-0.5, -0.5, 0.5, 0.5)
    )
    with pytest.raises(PlanningError, match="found 0 of 2"):
        random_goals(tiny, 2, seed=0, max_draws=200)


def test_allocation_rejects_a_segment_on_the_wrong_face() -> None:
    sc = bundled_face_change()
    path = plan_object_path(sc, team_radii(sc).r_min_object)
    wrong = dataclasses.replace(
        path.segments[0], face="rear" if path.segments[0].face == "front" else "front"
    )
    with pytest.raises(AllocationError, match="face"):
        allocate_segments((wrong,), sc)


def test_renumber_like_keeps_the_order_of_the_cars() -> None:
    rear = [Contact(i, (-0.06, y), (1.0, 0.0), 0.0, 0.0) for i, y in enumerate((-0.5, 0.0, 0.5))]
    front = [Contact(i, (0.06, y), (-1.0, 0.0), 0.0, 0.0) for i, y in enumerate((0.48, 0.1, -0.49))]
    out = renumber_like(rear, front)
    assert [round(c.point[1], 2) for c in out] == [-0.49, 0.1, 0.48]
    assert [c.robot for c in out] == [0, 1, 2]


def test_front_face_twist_uses_the_front_face() -> None:
    sc = three_cars((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    x_axle = reference_offset(sc)
    w = 0.3 / team_radii(sc).r_min_object
    a = allocate((-0.3, w * x_axle, w), sc)  # a left arc of the front formation
    assert a.face == "front"
    assert all(c.normal == (-1.0, 0.0) for c in a.contacts)


def test_plan_json_marks_faces_and_changes_and_reads_older_files(tmp_path: Path) -> None:
    from carpush_common.planning.pipeline import make_plan

    sc = bundled_face_change()
    plan = make_plan(sc)
    d = json.loads(plan.to_json())
    assert d["stability"] == "composite" and d["r_min_composite"] * (
        1.0 + sc.planner.turn_headroom
    ) == pytest.approx(plan.r_min_object)
    assert [s["face"] for s in d["segments"]] == [s.face for s in plan.segments]
    (fc,) = d["face_changes"]
    assert set(fc) == {
        "after_segment",
        "object_pose",
        "from_face",
        "to_face",
        "estimated_duration_s",
    }
    assert Plan.from_dict(d) == plan
    # a plan.json from before issue 12: every segment on the rear face, the per-car bound
    for key in ("stability", "stability_note", "r_min_per_car", "r_min_composite", "face_changes"):
        del d[key]
    for s in d["segments"]:
        del s["face"]
    old = Plan.from_dict(d)
    assert old.stability == "per_car" and old.face_changes == ()
    assert {s.face for s in old.segments} == {"rear"}


def test_rectangle_helper_matches_formation_footprint() -> None:
    # the check above relies on the footprint being symmetric in y (the front formation is the
    # rear one turned by pi about the object's centre)
    sc = three_cars((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    obj, cars = formation_footprint(sc)
    assert obj[:, 1].min() == pytest.approx(-obj[:, 1].max())
    assert cars[:, 1].min() == pytest.approx(-cars[:, 1].max())
    assert np.allclose(np.sort(obj, axis=0), np.sort(rectangle(-0.06, 0.06, -0.6, 0.6), axis=0))
