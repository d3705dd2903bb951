"""Pushes at the composite-contact radius in MuJoCo, for 2, 3 and 4 cars (issue 12).

Each car runs its own MPPI controller with the parameters and formation term of ``carpush run``
(``carpush_common.control.CarController``, ``MppiParams()``), in the wheeled MuJoCo world of
``carpush sim`` (``SimParams()``), on a 90-degree arc of the formation at ``r_min_object`` from
the composite bound, with the contacts allocation picks for it. The bounds, per tick while pushing:

- slip along the face: every bumper middle stays on the face (so at least half of each bumper
  presses on it), and the rotation centre, which rides with the cars, stays in the stable set of
  the composite contact of the bumpers where they actually are
  (:func:`carpush_common.planning.mechanics.composite_holds`). Measured: the object creeps outwards along
  the bumpers, 2.5-3.1 cm per metre of arc (its inner end towards the centre of the turn, so
  condition F gains margin), 6.6 cm over a quarter turn for 2 cars; allocation leaves room for
  it (``AllocationParams.creep``);
- gap: a bumper is on its face when its middle is within 5 mm of it (MuJoCo's soft contact
  leaves 1-2 mm, and a car 0.02 rad off the face's normal, the most measured, 0.11 * 0.02 = 2 mm
  at its middle with a corner touching). It may bounce off for at most 0.5 s (a third of the
  mission's contact-loss time, 1.5 s) and by at most 1.5 cm: a bumper that has left the face
  drifts away at the push's speed differences and does not come back. Measured: 2 cars never
  above 2 mm; 4 cars, pushing 3.92 N of their 4 N limit, bounce up to 1.1 cm for up to 0.3 s;
- every car pushes: its mean bumper force is at least 0.5 N.

The full measurement (more arcs, seeds, and the fleet over Zenoh) is
``benchmarks/bench_composite_push.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from carpush_common.config import ObjectSpec, RobotsSpec, Scenario
from carpush_common.planning.mechanics import team_radii
from carpush_common.sim.params import SimParams
from carpush_common.sim.pushes import arc_segment, push_segment

torch.set_num_threads(1)

# (object size (m), mass (kg)) per team size: the paper's bar and the plank and beam
TEAMS = {2: ((0.1, 0.8, 0.1), 1.5), 3: ((0.12, 1.2, 0.1), 2.5), 4: ((0.2, 1.8, 0.1), 4.0)}
GAP_BOUND = 0.015  # m, largest gap of any bumper at any tick
GAP_ON_FACE = 0.005  # m: a bumper counts as on its face ...
GAP_RUN_BOUND = 0.5  # s ... and may bounce off it for at most this long
MIN_MEAN_FORCE = 0.5  # N


def team_scenario(count: int) -> Scenario:
    size, mass = TEAMS[count]
    return Scenario(
        name=f"composite-{count}",
        object=ObjectSpec(size=size, mass=mass, start=(0.0, 0.0, 0.0), goal=(1.0, 0.0, 0.0)),
        robots=RobotsSpec(count=count),
        bounds=(-8.0, -8.0, 8.0, 8.0),
    )


@pytest.mark.parametrize(
    ("count", "turn"),
    [
        pytest.param(2, 90, marks=pytest.mark.slow),  # about 10 s of MuJoCo on 2 cores
        pytest.param(3, 90, marks=pytest.mark.slow),
        pytest.param(4, 90, marks=pytest.mark.slow),
        pytest.param(4, 180, marks=pytest.mark.slow),
    ],
)
def test_a_turn_at_the_composite_radius_keeps_every_bumper_on_its_face(
    count: int, turn: int
) -> None:
    """A quarter turn; and a half turn of four cars, whose layout must leave room for 23 cm of
    creep (``AllocationParams.creep``: with the outermost bumper at the face's end, its middle
    left the face after about 105 degrees)."""
    scenario = team_scenario(count)
    radii = team_radii(scenario)
    assert radii.stability == "composite"
    assert radii.r_min_object < radii.r_min_per_car  # the composite bound is the smaller one
    seg = arc_segment(scenario, radii.r_min_object, 1.0, math.radians(turn))
    out = push_segment(scenario, seg)
    assert out.holds.all(), f"composite contact broken at tick {int(np.argmin(out.holds))}"
    assert out.gap.max() <= GAP_BOUND, f"largest gap {out.gap.max():.4f} m"
    dt = SimParams().control_period
    assert out.longest_gap_run(GAP_ON_FACE, dt) <= GAP_RUN_BOUND
    assert out.forces.mean(axis=0).min() >= MIN_MEAN_FORCE, "every car pushes"
    # the object creeps outwards (its inner end towards the centre of the turn: on the rear face
    # of a left turn the cars move to +y along it), it does not slip inwards
    assert out.slip[-1].min() > 0.0
    turned = math.remainder(float(out.object_final[2] - seg.start_pose[2]), 2 * math.pi)
    planned = math.remainder(math.radians(turn), 2 * math.pi)
    assert abs(math.remainder(turned - planned, 2 * math.pi)) < 0.05
