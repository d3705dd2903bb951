"""Composite-contact stability (issue 12): the bumpers of a formation on one face as one line
contact from the outermost bumper edge to the other, checked against the scalar Lynch & Mason
conditions, the closed form where F binds, and the per-car bound."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carpush_common.config import CarModel, ObjectSpec, PlannerParams, RobotsSpec, Scenario
from carpush_common.errors import AllocationError
from carpush_common.planning.allocation import allocate
from carpush_common.planning.mechanics import (
    composite_contact,
    composite_holds,
    composite_intervals,
    composite_radius,
    is_stable_icr,
    line_contact_on_face,
    object_faces,
    spread_positions,
    stable_icrs_on_line,
    team_radii,
)

CAR = CarModel()


def closed_form(face_length: float, depth: float, mu: float, axle: float) -> float:
    """mechanics.md: R_min = w/2 + (d_ax + D)/mu_c when F binds, from the contact's middle."""
    return face_length / 2 + (axle + depth) / mu


@pytest.mark.parametrize(
    ("size", "count"), [((0.1, 0.8, 0.1), 2), ((0.12, 1.2, 0.1), 3), ((0.2, 1.8, 0.1), 4)]
)
def test_the_widest_layout_turns_at_the_closed_form_radius(size, count) -> None:
    rear = object_faces(size)[0]
    off = size[1] / 2 - CAR.bumper_width / 2
    pos = spread_positions(size[1], count, CAR.bumper_width, off)
    left, right = composite_radius(size, rear, pos, CAR.bumper_width, 0.5, CAR.bumper_front)
    expected = closed_form(size[1], size[0], 0.5, CAR.bumper_front)
    assert left == pytest.approx(expected) and right == pytest.approx(expected)
    # the paper's case: 1.356 m (the project's docstring said "about 1.36 m"), against 1.672 m for
    # one centred bumper alone and 1.962 m from eq. 2
    if count == 2:
        assert left == pytest.approx(1.356)
    sc = Scenario(
        "r",
        object=ObjectSpec(size=size, mass=1.0),
        robots=RobotsSpec(count=count),
        bounds=(-9.0, -9.0, 9.0, 9.0),
    )
    radii = team_radii(sc)
    assert radii.stability == "composite" and radii.note == ""
    # F still holds with the formation shifted by the placement margin plus a quarter turn's creep
    p = sc.planner
    creep = sc.allocation.creep * p.composite_creep_turn * radii.r_min_composite
    assert radii.r_min_composite - creep - p.composite_margin == pytest.approx(expected)
    assert radii.r_min_per_car == pytest.approx(radii.r_min_car + off)
    assert radii.r_min_composite < radii.r_min_per_car
    # planned with the feedback's headroom, never above the per-car bound
    planned = min(radii.r_min_per_car, radii.r_min_composite * (1.0 + p.turn_headroom))
    assert radii.r_min_object == pytest.approx(planned)


def test_the_issues_teams() -> None:
    """3 cars, 1.2 x 0.12 m: 4.03 m per car (the issue) -> 1.71 m; 4 cars, 1.8 x 0.2 m: 8.68 m ->
    2.20 m."""
    for size, count, per_car, composite in (
        ((0.12, 1.2, 0.1), 3, 4.034, 1.710),
        ((0.2, 1.8, 0.1), 4, 8.679, 2.197),
    ):
        sc = Scenario("t", object=ObjectSpec(size=size), robots=RobotsSpec(count=count))
        radii = team_radii(sc)
        assert radii.r_min_per_car == pytest.approx(per_car, abs=1e-3)
        assert radii.r_min_composite == pytest.approx(composite, abs=1e-3)
        paper = team_radii(sc, "per_car")
        assert paper.stability == "per_car" and paper.r_min_object == pytest.approx(
            per_car, abs=1e-3
        )


spans = st.tuples(st.floats(-0.45, 0.3), st.floats(0.05, 0.9))
# stable radii compared as curvatures (1/m): where a span's edge lies within 1e-12 m of the face's
# middle the stable radii on one side start near 1e11-1e14 m, a straight push only, and the scalar
# and vectorised conditions, both ill-conditioned there, disagree on that radius in its fifth
# digit or on whether the side is empty at all (a fresh Hypothesis draw found it)
CURVATURE_TOL = 1e-9


def curvatures(radii: tuple[float, float] | None) -> tuple[float, float]:
    """The curvatures (1/m) of a stable radius interval (lo, hi) m; (0, 0) when it is empty."""
    if radii is None or radii[0] > radii[1]:
        return (0.0, 0.0)
    lo, hi = radii
    return (1.0 / hi if hi > 0 else math.inf, 1.0 / lo if lo > 0 else math.inf)


@settings(max_examples=150, deadline=None)
@given(span=spans, mu=st.floats(0.2, 1.2), axle=st.floats(0.0, 0.6))
def test_vectorised_intervals_match_the_scalar_conditions(span, mu, axle) -> None:
    size = (0.1, 0.8, 0.1)
    face = object_faces(size)[0]
    lo, width = span
    hi = lo + width
    lo_c, hi_c = max(lo, -0.4), min(hi, 0.4)
    if hi_c - lo_c < 1e-6:
        return
    iv = composite_intervals(size, face, [lo], [hi], mu, -axle)
    mid = (lo_c + hi_c) / 2
    contact = line_contact_on_face(size, face, mid, hi_c - lo_c, mu)
    ref = stable_icrs_on_line(contact, -axle)
    for side, got in (
        (ref.left, (iv.left_lo[0] - mid, iv.left_hi[0] - mid)),
        (ref.right, (mid - iv.right_hi[0], mid - iv.right_lo[0])),
    ):
        assert curvatures(got) == pytest.approx(curvatures(side), abs=CURVATURE_TOL)
    # and membership agrees with the scalar test at sampled ICRs
    for y in np.linspace(-6.0, 6.0, 41):
        assert bool(iv.contains(y)[0]) == is_stable_icr((-axle, y - mid), contact, tol=1e-9) or (
            abs(abs(y - mid) - min(abs(v) for v in (iv.left_lo[0] - mid, mid - iv.right_hi[0])))
            < 1e-6
        )


@settings(max_examples=100, deadline=None)
@given(outer=spans, shrink=st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0)), y=st.floats(-5, 5))
def test_a_wider_composite_contact_is_stable_wherever_a_narrower_one_is(outer, shrink, y) -> None:
    """The union of friction cones only grows: a sub-span (one bumper inside the formation's
    span) is never stable where the whole span is not."""
    size = (0.12, 1.2, 0.1)
    face = object_faces(size)[0]
    lo, width = outer
    hi = lo + width
    a = lo + shrink[0] * width * 0.5
    b = hi - shrink[1] * width * 0.5
    if min(b, 0.6) - max(a, -0.6) < 1e-3:
        return
    wide = composite_intervals(size, face, [lo], [hi], 0.5, -CAR.bumper_front)
    narrow = composite_intervals(size, face, [a], [b], 0.5, -CAR.bumper_front)
    # a left turn for the narrow span (ICR beyond its middle) is one for the wide span too, if
    # beyond the wide span's middle; compare where both classify the same side
    if (y > narrow.middle[0]) == (y > wide.middle[0]):
        assert not (narrow.contains(y)[0] and not wide.contains(y)[0])


def test_composite_contact_spans_the_outermost_bumper_edges() -> None:
    face = object_faces((0.1, 0.8, 0.1))[0]
    c = composite_contact((0.1, 0.8, 0.1), face, [-0.2, 0.29], 0.22, 0.5)
    assert c.half_width == pytest.approx((0.4 - (-0.31)) / 2)  # clipped at the face's end


def test_composite_holds_needs_every_bumper_middle_on_the_face_and_the_icr_stable() -> None:
    size = (0.1, 0.8, 0.1)
    face = object_faces(size)[0]
    args = (size, face)
    assert composite_holds(*args, [-0.29, 0.29], 0.22, 0.5, 0.378, 1.4)
    assert composite_holds(*args, [-0.29, 0.29], 0.22, 0.5, 0.378, None)  # straight
    assert not composite_holds(*args, [-0.29, 0.29], 0.22, 0.5, 0.378, 1.2)  # inside F's limit
    assert not composite_holds(*args, [-0.29, 0.45], 0.22, 0.5, 0.378, 1.4)  # a middle off


def test_the_composite_bound_falls_back_to_the_per_car_one_where_it_is_not_smaller() -> None:
    # a face narrower than a bumper: the composite contact is the whole face, as for one bumper,
    # and with its margin it is no smaller than the per-car bound (no offsets to add there)
    sc = Scenario("narrow", object=ObjectSpec(size=(0.1, 0.05, 0.1)))
    radii = team_radii(sc)
    assert radii.stability == "per_car" and "no smaller" in radii.note
    assert radii.r_min_object == pytest.approx(radii.r_min_per_car)
    # asked for the paper's bound: no note
    paper = dataclasses.replace(sc, planner=PlannerParams(stability="per_car"))
    assert team_radii(paper).note == "" and team_radii(paper).stability == "per_car"


def test_composite_turns_are_planned_with_the_feedbacks_headroom() -> None:
    """planner.turn_headroom widens the planned radius above the composite bound the feedback
    may tighten to, up to the per-car bound; "per_car" plans keep the paper's radius."""
    obj = ObjectSpec(size=(0.12, 1.2, 0.1), mass=2.5)
    for headroom, expected in ((0.0, 1.710), (0.1, 1.881), (0.25, 2.1375), (5.0 / 3.0, 4.034)):
        sc = Scenario(
            "h",
            object=obj,
            robots=RobotsSpec(count=3),
            planner=PlannerParams(turn_headroom=headroom),
        )
        radii = team_radii(sc)
        assert radii.stability == "composite"
        assert radii.r_min_composite == pytest.approx(1.710, abs=1e-3)
        assert radii.r_min_object == pytest.approx(expected, abs=2e-3)
        paper = team_radii(sc, "per_car")
        assert paper.r_min_object == pytest.approx(4.034, abs=1e-3)


def test_every_car_can_steer_its_own_arc() -> None:
    """eq. 6: with a weak steering limit the innermost car, not the contact, sets the radius."""
    car = dataclasses.replace(CAR, max_steer=0.2)  # L / tan(0.2) = 1.43 m
    sc = Scenario(
        "steer",
        object=ObjectSpec(size=(0.12, 1.2, 0.1), mass=2.5),
        robots=RobotsSpec(count=3, car=car),
        bounds=(-9.0, -9.0, 9.0, 9.0),
    )
    radii = team_radii(sc)
    offset = 0.6 - car.bumper_width / 2
    assert radii.r_min_composite == pytest.approx(offset + car.min_turning_radius)


def test_composite_allocation_rejects_a_contact_too_narrow_for_the_turn() -> None:
    """One car on a 1.2 m plank pushes through its own 0.22 m bumper: W2 binds at 3.54 m, so a
    turn at the team's composite radius is not stable for it (it is for three cars)."""
    obj = ObjectSpec(size=(0.12, 1.2, 0.1), mass=1.0)
    three = Scenario("three", object=obj, robots=RobotsSpec(count=3))
    one = Scenario("one", object=obj, robots=RobotsSpec(count=1, max_push_force=10.0))
    r = team_radii(three).r_min_object
    x_axle = -0.06 - CAR.bumper_front
    w = 0.3 / r
    twist = (0.3, -w * x_axle, w)
    assert len(allocate(twist, three, stability="composite").contacts) == 3
    face = object_faces(obj.size)[0]
    assert not composite_holds(obj.size, face, [0.0], 0.22, 0.5, CAR.bumper_front, r)
    with pytest.raises(AllocationError) as err:
        allocate(twist, one, stability="composite")
    # off the middle towards the turn's centre a lone bumper can be stable, but then it cannot
    # put the centre of pressure where the turn needs it
    assert err.value.binding in ("car_radius", "contact_space")
    assert math.isfinite(r)
