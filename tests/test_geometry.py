"""SE(2) helpers: composition, twists as arcs, polygon overlap."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from carpush_common.geometry import (
    centered_rectangle,
    circle_polygon_overlap,
    compose,
    integrate_twist,
    inverse,
    polygons_overlap,
    relative,
    transform_points,
    twist_between,
)

coord = st.floats(-5, 5)
angle = st.floats(-3.1, 3.1)


@given(coord, coord, angle, coord, coord, angle)
def test_compose_inverse(x: float, y: float, t: float, x2: float, y2: float, t2: float) -> None:
    a, b = (x, y, t), (x2, y2, t2)
    back = compose(a, relative(a, b))
    assert np.allclose(back[:2], b[:2], atol=1e-9)
    assert math.isclose(math.cos(back[2] - b[2]), 1.0, abs_tol=1e-9)
    ident = compose(a, inverse(a))
    assert np.allclose(ident, (0, 0, 0), atol=1e-9)


def test_arc_example_from_mechanics_reference() -> None:
    # Twist (0.2, 0, 0.2) from the origin turns about (0, 1); a quarter turn ends at (1, 1, pi/2).
    end = integrate_twist((0.0, 0.0, 0.0), (0.2, 0.0, 0.2), math.pi / 2 / 0.2)
    assert np.allclose(end, (1.0, 1.0, math.pi / 2), atol=1e-9)


@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1.5, 1.5), st.floats(0.1, 2.0))
def test_twist_between_inverts_integrate(vx: float, vy: float, w: float, duration: float) -> None:
    start = (0.3, -0.2, 0.7)
    end = integrate_twist(start, (vx, vy, w), duration)
    twist = twist_between(start, end, duration)
    if abs(w * duration) < math.pi - 1e-3:
        assert np.allclose(twist, (vx, vy, w), atol=1e-6)


def test_polygon_overlap() -> None:
    box = centered_rectangle(1.0, 1.0)
    assert polygons_overlap(box, transform_points((0.9, 0.0, 0.0), box))
    assert not polygons_overlap(box, transform_points((1.1, 0.0, 0.0), box))
    # A rotated square reaches sqrt(2)/2 along x.
    assert polygons_overlap(box, transform_points((1.2, 0.0, math.pi / 4), box))
    assert not polygons_overlap(box, transform_points((1.25, 0.0, math.pi / 4), box))
    assert polygons_overlap(box, transform_points((1.15, 0.0, 0.0), box), margin=0.2)
    assert circle_polygon_overlap((0.7, 0.0), 0.25, box)
    assert not circle_polygon_overlap((0.8, 0.0), 0.25, box)
    assert circle_polygon_overlap((0.0, 0.0), 0.01, box)
