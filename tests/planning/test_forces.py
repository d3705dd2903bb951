"""Forces: the exact limit surface of the uniform rectangle, the allocation on it, and the contact
forces measured in the simulator (real MuJoCo, real proxsuite)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carpush_common.config import AllocationParams, ObjectSpec, Scenario
from carpush_common.errors import ScenarioError
from carpush_common.planning.allocation import allocate
from carpush_common.planning.mechanics import (
    LimitSurface,
    RectangleLimitSurface,
    limit_surface,
    support_mean_distance,
)
from carpush_common.sim import Simulator, car_poses_for_contacts, rear_face_contacts

BAR = ObjectSpec()  # 0.1 x 0.8 m, 1.5 kg, mu 0.4
X_AXLE = -0.05 - 0.378


def _left_twist(radius: float, v: float = 0.3) -> tuple[float, float, float]:
    w = v / radius
    return (v, -w * X_AXLE, w)


def test_rectangle_matches_the_analytic_pure_motions() -> None:
    exact = RectangleLimitSurface.from_object(BAR)
    f_max = BAR.mu_ground * BAR.mass * 9.81
    np.testing.assert_allclose(exact.wrench_from_twist((0.3, 0.0, 0.0)), (f_max, 0, 0), atol=1e-9)
    np.testing.assert_allclose(exact.wrench_from_twist((0.0, -0.2, 0.0)), (0, -f_max, 0), atol=1e-9)
    m_max = f_max * support_mean_distance(0.1, 0.8)
    spin = exact.wrench_from_twist((0.0, 0.0, 1.0))
    assert spin[2] == pytest.approx(m_max, rel=1e-3) and abs(spin[0]) < 1e-9
    with pytest.raises(ValueError, match="zero twist"):
        exact.wrench_from_twist((0.0, 0.0, 0.0))


def test_the_ellipsoid_asks_ten_times_the_moment_for_a_planned_turn() -> None:
    """Case 2's left turn (reference radius r_min_object = 1.962 m): uniform Coulomb friction
    needs about 0.01 N m, the ellipsoid 0.121 N m."""
    twist = _left_twist(1.9618)
    exact = RectangleLimitSurface.from_object(BAR).wrench_from_twist(twist)
    ellipse = LimitSurface.from_object(BAR).wrench_from_twist(twist)
    assert exact[2] == pytest.approx(0.0098, abs=0.0005)
    assert ellipse[2] == pytest.approx(0.121, abs=0.001)
    # a brute-force integral on a much finer grid agrees with the default grid
    fine = RectangleLimitSurface(0.1, 0.8, exact_f_max(), cells=(80, 640))
    np.testing.assert_allclose(fine.wrench_from_twist(twist), exact, rtol=2e-3, atol=2e-4)


def exact_f_max() -> float:
    return BAR.mu_ground * BAR.mass * 9.81


@settings(max_examples=40, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3, 3))
def test_exact_wrenches_lie_within_the_friction_bounds(vx: float, vy: float, w: float) -> None:
    if math.hypot(vx, vy) + abs(w) < 1e-3:
        return
    exact = RectangleLimitSurface.from_object(BAR)
    f = exact.wrench_from_twist((vx, vy, w))
    assert math.hypot(f[0], f[1]) <= exact.f_max * (1 + 1e-9)
    assert abs(f[2]) <= exact.m_max * (1 + 1e-3)
    # the power is positive: friction always opposes the motion
    assert f[0] * vx + f[1] * vy + f[2] * w > 0


def test_allocation_uses_the_chosen_model() -> None:
    sc = Scenario(name="forces")
    twist = _left_twist(1.9618)
    exact = allocate(twist, sc)  # default: the exact rectangle
    ellipse = allocate(twist, sc, AllocationParams(limit_surface="ellipsoid"))
    assert exact.wrench[2] == pytest.approx(0.0098, abs=0.0005)
    assert ellipse.wrench[2] == pytest.approx(0.121, abs=0.001)
    assert isinstance(limit_surface(BAR, "rectangle"), RectangleLimitSurface)
    with pytest.raises(ScenarioError, match="limit_surface"):
        AllocationParams(limit_surface="sphere")  # type: ignore[arg-type]  # a bad TOML value


def test_simulator_reads_the_bumper_wrenches_of_a_straight_push() -> None:
    """Two cars pushing straight at 0.3 m/s: together they apply f_max along the push, no
    sideways force and no moment; each bumper's normal force is what bumper_forces reports."""
    sc = Scenario(name="forces")
    sim = Simulator(sc)
    contacts = rear_face_contacts(sc, (-0.2, 0.2))
    sim.reset(0, car_poses_for_contacts(contacts, sc.object.start, sc.robots.car))
    wrenches, normals = [], []
    for k in range(50):
        sim.step([[0.3, 0.0], [0.3, 0.0]])
        if k >= 20:
            wrenches.append(sim.bumper_wrenches())
            normals.append(sim.bumper_forces())
    w = np.mean(wrenches, axis=0)
    f_max = exact_f_max()
    assert w[:, 0].sum() == pytest.approx(f_max, rel=0.1)
    assert abs(w[:, 1].sum()) < 0.05 * f_max
    assert abs(w[:, 2].sum()) < 0.05 * f_max * 0.4
    np.testing.assert_allclose(w[:, 0], np.mean(normals, axis=0), rtol=1e-6, atol=1e-9)
    # the moment of each car is its force at its bumper: -y f_x for pushes along body x
    np.testing.assert_allclose(w[:, 2], [0.2 * w[0, 0], -0.2 * w[1, 0]], atol=0.05)
