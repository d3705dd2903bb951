"""The shared arc kinematics against fine numerical integration, and its vectorised twin."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpush_common.kinematics import advance, advance_many, mod2pi


def _integrate(pose, kappa, s, n=20000):
    x, y, th = pose
    ds = s / n
    for _ in range(n):
        th_mid = th + 0.5 * kappa * ds
        x += ds * math.cos(th_mid)
        y += ds * math.sin(th_mid)
        th += kappa * ds
    return x, y, th


@pytest.mark.parametrize("kappa", [0.0, 1e-9, 0.3, -1.7, 5.0])
@pytest.mark.parametrize("s", [0.0, 0.4, -0.9, 3.0])
def test_advance_matches_integration(kappa, s):
    start = (0.3, -1.2, 2.9)
    got = advance(start, kappa, s, wrap=False)
    want = _integrate(start, kappa, s)
    assert got == pytest.approx(want, abs=1e-7)


def test_quarter_circle_left():
    x, y, th = advance((0.0, 0.0, 0.0), 1.0, math.pi / 2)
    assert (x, y, th) == pytest.approx((1.0, 1.0, math.pi / 2), abs=1e-12)


def test_heading_wrapped_unless_asked():
    assert advance((0.0, 0.0, 3.0), 1.0, 1.0)[2] == pytest.approx(4.0 - 2 * math.pi)
    assert advance((0.0, 0.0, 3.0), 1.0, 1.0, wrap=False)[2] == pytest.approx(4.0)


@given(
    st.floats(-5, 5),
    st.floats(-5, 5),
    st.floats(-math.pi, math.pi),
    st.floats(-3, 3),
    st.floats(-4, 4),
)
def test_reverse_undoes_forward(x, y, th, kappa, s):
    back = advance(advance((x, y, th), kappa, s, wrap=False), kappa, -s, wrap=False)
    assert back == pytest.approx((x, y, th), abs=1e-9)


def test_advance_many_matches_scalar():
    rng = np.random.default_rng(0)
    poses = rng.uniform(-3, 3, (50, 3))
    kappa = rng.uniform(-2, 2, 50)
    kappa[:5] = 0.0
    s = rng.uniform(-2, 2, 50)
    got = advance_many(poses, kappa, s)
    want = np.array([advance(p, k, d) for p, k, d in zip(poses, kappa, s, strict=True)])
    assert got.shape == (50, 3)
    assert np.allclose(got, want, atol=1e-12)


def test_advance_many_broadcasts_one_pose_over_lengths():
    out = advance_many(np.array([1.0, 2.0, 0.5]), 0.7, np.linspace(0, 1, 5), wrap=False)
    assert out.shape == (5, 3)
    assert np.allclose(out[-1], advance((1.0, 2.0, 0.5), 0.7, 1.0, wrap=False))


def test_mod2pi_range_and_snap():
    assert mod2pi(-1e-15) == 0.0
    assert mod2pi(-math.pi / 2) == pytest.approx(1.5 * math.pi)
    assert mod2pi(7.0) == pytest.approx(7.0 - 2 * math.pi)
    assert 0.0 <= mod2pi(-123.4) < 2 * math.pi
