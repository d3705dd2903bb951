"""MPPI controllers in closed loop with the MuJoCo simulator (wheeled cars, the default world)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from carpush_common.config import ObjectSpec, RobotsSpec, Scenario
from carpush_common.control import (
    CarController,
    SegmentReference,
    circle_reference,
    formation_offsets,
)
from carpush_common.control.params import MppiParams
from carpush_common.geometry import integrate_twist, relative
from carpush_common.planning import mechanics
from carpush_common.planning.plan import Segment
from carpush_common.sim import Simulator, car_poses_for_contacts, rear_face_contacts
from carpush_common.sim.params import SimParams, TrialNoise

torch.set_num_threads(1)

# Lateral slip of a bumper along the face (object frame) accepted over one 2 m arc at the planned
# radius. The controllers hold formation within millimetres; the simulated object creeps sideways
# along the bumpers (3-4 cm measured at r_min_object, under 1 cm straight).
ARC_SLIP_TOLERANCE = 0.06  # m
# Largest bumper-face gap (m) while pushing: 2-4 mm measured.
CONTACT_GAP_TOLERANCE = 0.01


def push_scenario() -> Scenario:
    return Scenario(
        name="mppi-push",
        object=ObjectSpec(start=(0.0, 0.0, 0.0), goal=(4.0, 0.0, 0.0)),
        bounds=(-2.0, -4.0, 6.0, 4.0),
    )


def push_segment(scenario: Scenario, kind: str, length: float, radius: float = 0.0) -> Segment:
    """A segment built by hand: contacts at y = +/-0.2 on the rear face; for arcs the formation's
    reference point (x_axle, 0) turns at ``radius`` (docs/architecture.md)."""
    car = scenario.robots.car
    v = car.push_speed
    x_axle = -scenario.object.size[0] / 2 - car.bumper_front
    if kind == "straight":
        twist = (v, 0.0, 0.0)
    else:
        w = v / radius * (1.0 if kind == "left" else -1.0)
        twist = (v, -w * x_axle, w)
    duration = length / math.hypot(twist[0], twist[1])
    start = scenario.object.start
    return Segment(
        kind,
        start,
        integrate_twist(start, twist, duration),
        length,
        None if kind == "straight" else math.hypot(twist[0], twist[1]) / abs(twist[2]),
        twist,
        None,
        rear_face_contacts(scenario, (0.2, -0.2)),
    )


def run_push(
    scenario: Scenario,
    seg: Segment,
    sim_params: SimParams | None = None,
    seed: int = 0,
    after: float = 0.5,
) -> dict[str, np.ndarray]:
    """Both cars under MPPI, each given the other's simulated pose, for the segment plus
    ``after`` seconds."""
    car = scenario.robots.car
    sim = Simulator(scenario, sim_params or SimParams())
    sim.reset(seed, car_poses_for_contacts(seg.contacts, seg.start_pose, car))
    refs = [SegmentReference(seg, c, car) for c in seg.contacts]
    ctls = [CarController(car, MppiParams(), seed=i) for i in range(2)]
    for i, ctl in enumerate(ctls):
        ctl.set_reference(refs[i], formation_offsets(seg.contacts, car, i))
    in_object, forces, object_err, commands = [], [], [], []
    obj = sim.object_pose()
    start = [
        np.subtract(relative(obj, p), c.car_pose_in_object(car))
        for p, c in zip(sim.car_poses(), seg.contacts, strict=True)
    ]
    while sim.time < seg.duration + after:
        t = sim.time
        poses = sim.car_poses()
        cmds = [ctl.command(poses[i], t, {1 - i: poses[1 - i]}) for i, ctl in enumerate(ctls)]
        commands.append(cmds)
        sim.step(cmds)
        obj = sim.object_pose()
        planned = refs[0].object_poses(np.array([sim.time]))[0]
        object_err.append(
            (
                math.hypot(obj[0] - planned[0], obj[1] - planned[1]),
                abs(math.remainder(obj[2] - planned[2], 2 * math.pi)),
            )
        )
        poses = sim.car_poses()
        in_object.append(
            [
                np.subtract(relative(obj, poses[i]), c.car_pose_in_object(car))
                for i, c in enumerate(seg.contacts)
            ]
        )
        forces.append(sim.bumper_forces())
    return {
        "start_in_object": np.array(start),  # (2, 3) at the start, after the trial noise
        "commands": np.array(commands),  # (steps, 2, 2): speed, steering per car
        "in_object": np.array(in_object),  # (steps, 2, 3): car pose in object minus planned
        "forces": np.array(forces),  # (steps, 2) N
        "object_err": np.array(object_err),  # (steps, 2): m, rad
        "object_final": sim.object_pose(),
    }


def test_one_car_tracks_a_circle_in_the_simulator() -> None:
    scenario = Scenario(
        name="mppi-circle",
        robots=RobotsSpec(count=1),
        object=ObjectSpec(start=(5.0, 1.5, 0.0), goal=(5.0, 1.5, 0.0)),
        bounds=(-3.0, -3.0, 7.0, 3.0),
    )
    sim = Simulator(scenario, SimParams())
    ref = circle_reference((0.0, 0.0), 1.0, 0.3, 60.0)
    sim.reset(0, [ref.sample(np.array([0.0])).poses[0]])
    ctl = CarController(scenario.robots.car, MppiParams())
    ctl.set_reference(ref)
    errors = []
    while sim.time < 12.0:
        sim.step([ctl.command(sim.car_poses()[0], sim.time)])
        r = ref.sample(np.array([sim.time])).poses[0]
        p = sim.car_poses()[0]
        errors.append(math.hypot(p[0] - r[0], p[1] - r[1]))
    settled = np.array(errors[40:])
    assert settled.max() < 0.02, f"max tracking error {settled.max():.3f} m"
    # More than half the circle (pi R = 3.14 m) was driven, not only a start-up transient.
    assert len(errors) * 0.05 * 0.3 > math.pi * 1.0


@pytest.mark.e2e  # seconds of closed-loop work on 2 cores (docs/testing.md)
def test_two_cars_push_straight_keeping_contact() -> None:
    scenario = push_scenario()
    seg = push_segment(scenario, "straight", 2.0)
    out = run_push(scenario, seg)
    gap = out["in_object"]
    push = slice(10, round(seg.duration / 0.05))
    assert np.abs(gap[push, :, 0]).max() < CONTACT_GAP_TOLERANCE, "a bumper left the face"
    assert np.abs(gap[push, :, 1]).max() < 0.02
    assert out["forces"][push].mean(axis=0).min() > 1.0, "both cars push"
    assert out["object_err"][:, 0].max() < 0.03
    assert out["object_err"][:, 1].max() < 0.03
    np.testing.assert_allclose(out["object_final"][:2], seg.end_pose[:2], atol=0.03)


@pytest.mark.e2e  # seconds of closed-loop work on 2 cores (docs/testing.md)
@pytest.mark.parametrize("kind", ["left", "right"])
def test_two_cars_push_an_arc_at_the_planned_radius_keeping_contact(kind: str) -> None:
    scenario = push_scenario()
    _, r_min_object = mechanics.formation_radii(scenario)
    seg = push_segment(scenario, kind, 2.0, radius=r_min_object)
    out = run_push(scenario, seg)
    gap = out["in_object"]
    push = slice(10, round(seg.duration / 0.05))
    assert np.abs(gap[push, :, 0]).max() < CONTACT_GAP_TOLERANCE, "a bumper left the face"
    assert np.abs(gap[push, :, 1]).max() < ARC_SLIP_TOLERANCE
    assert np.abs(gap[push, :, 2]).max() < 0.05
    assert out["forces"][push].mean(axis=0).min() > 1.0, "both cars push"
    # The object turned as planned (about 0.3 rad here) and ended near the planned pose.
    turned = math.remainder(out["object_final"][2] - seg.start_pose[2], 2 * math.pi)
    planned = math.remainder(seg.end_pose[2] - seg.start_pose[2], 2 * math.pi)
    assert abs(planned) > 0.25
    assert turned == pytest.approx(planned, abs=0.03)
    assert out["object_err"][:, 0].max() < ARC_SLIP_TOLERANCE


@pytest.mark.e2e  # seconds of closed-loop work on 2 cores (docs/testing.md)
def test_cars_started_off_their_contacts_close_the_gap_and_push() -> None:
    """Trial noise puts the cars centimetres behind and beside their contacts (seeded): within
    1 s both bumpers are on the face and the push goes on as planned."""
    scenario = push_scenario()
    noise = TrialNoise(car_pose_std=(0.02, 0.02, 0.03), mu_ground_rel=0.2, mu_contact_rel=0.2)
    seg = push_segment(scenario, "straight", 2.0)
    out = run_push(scenario, seg, SimParams(noise=noise), seed=2)
    assert np.abs(out["start_in_object"][:, :2]).max() > 0.03  # really started off
    gap = out["in_object"]
    push = slice(20, round(seg.duration / 0.05))
    assert np.abs(gap[push, :, 0]).max() < CONTACT_GAP_TOLERANCE
    assert out["forces"][push].mean(axis=0).min() > 1.0
    np.testing.assert_allclose(out["object_final"][:2], seg.end_pose[:2], atol=0.04)


@pytest.mark.e2e  # seconds of closed-loop work on 2 cores (docs/testing.md)
def test_minimum_speed_drive_stops_cleanly_at_the_end() -> None:
    """With the VESC's minimum speed (0.26 m/s) in the simulator, commands are 0 or at least that,
    and the team stops at the segment's end instead of lurching back and forth."""
    base = push_scenario()
    car = dataclasses.replace(base.robots.car, min_speed=0.26)
    scenario = dataclasses.replace(base, robots=dataclasses.replace(base.robots, car=car))
    seg = push_segment(scenario, "straight", 1.0)
    out = run_push(scenario, seg, SimParams(), after=2.0)
    speeds = np.abs(out["commands"][..., 0])
    assert np.all((speeds == 0.0) | (speeds >= 0.26 - 1e-9))
    np.testing.assert_allclose(out["object_final"][:2], seg.end_pose[:2], atol=0.02)
    assert np.all(out["commands"][-20:, :, 0] == 0.0)  # at rest for the last second
