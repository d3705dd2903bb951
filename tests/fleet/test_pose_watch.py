"""Stale and contradicted poses (carpush_common/fleet/pose_watch.py): which poses are stale, and the
innovation gate that tells a jump or two swapped cars from motion."""

from __future__ import annotations

import pytest

from carpush_common.errors import ScenarioError
from carpush_common.fleet.pose_watch import (
    PoseGate,
    PoseWatchParams,
    describe_stale,
    pose_age,
    stale_poses,
)

P = PoseWatchParams()


def test_stale_poses_are_named_by_their_own_age() -> None:
    assert pose_age(5.0, None) == 0.0 and pose_age(5.0, 4.2) == pytest.approx(0.8)
    assert pose_age(5.0, 5.5) == 0.0  # a stamp ahead of the clock is fresh, not negative
    assert stale_poses([0.01, 0.02], 0.05, P) == ()
    assert stale_poses([0.01, 0.2], 0.3, P) == ("object", "car 1")
    assert stale_poses([0.2, 0.0], None, P) == ("car 0",)  # object not watched
    assert describe_stale(("object",)) == "object pose stale"
    assert describe_stale(("object", "car 0", "car 1")) == "object, car 0 and car 1 poses stale"
    with pytest.raises(ScenarioError, match="stale_after"):
        PoseWatchParams(stale_after=0.0)


def _cars(t: float, v: float = 0.3) -> list[tuple[float, float, float]]:
    return [(v * t, 0.2, 0.0), (v * t, -0.2, 0.0)]


def test_motion_passes_the_gate_and_a_held_sample_is_not_judged() -> None:
    g = PoseGate()
    for k in range(40):
        t = 0.05 * k
        assert g.check(_cars(t, v=0.9), [t, t], (0.9 * t + 0.5, 0.0, 0.0), t) is None
    # a stream that paused for 5 s and returns 1 m on: within what could be driven meanwhile
    assert g.check(_cars(7.0, v=0.3), [7.0, 7.0]) is None
    # the same stamp again (a held sample), even with another pose, is not a new measurement
    assert g.check([(9.0, 9.0, 0.0), (0.0, 0.0, 0.0)], [7.0, 7.0]) is None


def test_a_jump_names_the_body_and_a_swap_names_both_cars() -> None:
    g = PoseGate()
    g.check(_cars(1.0), [1.0, 1.0], (0.8, 0.0, 0.0), 1.0)
    cars = _cars(1.05)
    cars[1] = (cars[1][0] + 0.3, cars[1][1], 0.0)
    fault = g.check(cars, [1.05, 1.05], (0.8, 0.0, 0.0), 1.05)
    assert fault is not None and fault.kind == "jump" and fault.bodies == ("car 1",)
    assert fault.describe().startswith("pose_jump: car 1 pose jumped 0.3")
    g = PoseGate()
    g.check(_cars(1.0), [1.0, 1.0], (0.8, 0.0, 0.0), 1.0)
    fault = g.check(_cars(1.0), [1.05, 1.05], (0.8, 0.0, 2.0), 1.05)
    assert fault is not None and fault.bodies == ("object",) and "turned 2.000 rad" in fault.detail
    g = PoseGate()
    g.check(_cars(1.0), [1.0, 1.0])
    fault = g.check(_cars(1.05)[::-1], [1.05, 1.05])
    assert fault is not None and fault.kind == "swap" and fault.bodies == ("car 0", "car 1")
    assert fault.describe() == (
        "pose_swap: car 0 and car 1 swapped identities (each measured where the other was)"
    )
    # after a fault the gate starts afresh
    assert g.check(_cars(1.1)[::-1], [1.1, 1.1]) is None
