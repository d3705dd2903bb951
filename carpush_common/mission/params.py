"""What a mission runs by: how the coordinator runs it (:class:`MissionParams`, the mission's
parameter set) and what it is told at each tick (:class:`Observation`). Times in s (sim time),
lengths in m, angles in rad, poses world ``(x, y, theta)``; pure, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import get_args

from carpush_common.errors import ScenarioError
from carpush_common.geometry import FloatArray, Pose
from carpush_common.mission.feedback import FeedbackStability
from carpush_common.mission.metrics import SuccessTolerance
from carpush_common.params import ParamSet, param

SUCCESS = SuccessTolerance()  # the default goal tolerance of a mission (MissionParams)


@dataclass(frozen=True)
class MissionParams(ParamSet):
    """How the coordinator runs a mission (``carpush_common.mission.legs``, its pushes and its
    contact watch). Times in s (sim time), lengths in m, angles in rad."""

    dt: float = param(0.05, gt=0.0)  # spacing of reference samples
    # a new reference starts this long after the tick that made it
    lead_time: float = param(0.0, ge=0.0)
    # m/s, backing away and the straight approach to a contact
    approach_speed: float = param(0.15, gt=0.0)
    # a car is at its contact pose within this distance
    position_tolerance: float = param(0.04, gt=0.0)
    heading_tolerance: float = param(0.08, gt=0.0)  # ... and this heading error
    # straight approach allowed up to this lateral offset
    approach_lateral_max: float = param(0.06, ge=0.0)
    approach_heading_max: float = param(0.2, ge=0.0)  # ... this heading error
    # ... and this distance behind the contact pose
    approach_distance_max: float = param(0.6, gt=0.0)
    # after a positioning reference ends, wait this long for the cars
    settle_wait: float = param(0.5, ge=0.0)
    # fail a positioning phase this long after its reference ended
    phase_grace: float = param(4.0, ge=0.0)
    settle_time: float = param(0.5, ge=0.0)  # after the last push, before done
    deviation_limit: float = param(0.35, gt=0.0)  # object this far from its planned pose: fail
    contact_gap_limit: float = param(0.1, gt=0.0)  # bumper this far from its face ...
    contact_loss_time: float = param(1.5, ge=0.0)  # ... for this long: fail (contact lost)
    # a bumper that slides this far along its face from where it sat when the leg's push began
    # re-grasps or fails the mission (slip), naming the car and how far: a composite contact holds its turns
    # with 2 cm of placement and creep (planner.composite_margin), and the contact audit of the
    # default fleet measured slides up to 3 cm (docs/results.md); past 5 cm the contacts the plan
    # allocated no longer hold and a miss (or worse) follows
    contact_slip_limit: float = param(0.05, gt=0.0)
    # with feedback, a slide past contact_slip_limit first re-grasps (the repositioning planner
    # takes the cars back to the leg's contacts on the object as it lies, then the push goes on
    # from there) up to this many times per mission; then, and open loop at once, it fails
    max_regrasps: int = param(2, least=0)
    feedback_interval: float = param(0.5, gt=0.0)  # at most one feedback correction per this long
    # correct when lateral (m) + heading (rad) error exceeds this
    feedback_threshold: float = param(0.01, gt=0.0)
    feedback_lookahead: float = param(0.5, gt=0.0)  # m, length scale L of the feedback steering law
    # feedback turns the formation at most this fraction of 1 / r (r: the leg's bound, below): at
    # most 1, so that no car is ever asked to turn tighter than the stability notion allows
    feedback_curvature_factor: float = param(1.0, gt=0.0, le=1.0)
    # the radius the feedback's curvature is clipped at (push_radius_limits): "composite" (the
    # composite contact's stable radius of the leg's contacts where it is tighter than the plan's
    # r_min_object: a per-car plan's turn at its limit can still be tightened) or "plan" (the
    # plan's r_min_object)
    feedback_stability: FeedbackStability = "composite"
    # s, time constant of the filter on the measured slip
    feedback_slip_time: float = param(0.5, gt=0.0)
    # s, how old the object's measured pose is when it arrives (the sensor's latency plus half its
    # sample period): the feedback compares it with the formation as it was then (or as it was
    # at the pose's stamp, Observation.object_pose_t, where that is older)
    object_latency: float = param(0.0, ge=0.0)
    # m/s^2, push references brake into the end of a leg at this; harder, and the object slides
    # on off the bumpers once its floor friction decelerates it less (measured: 0.9 cm past the
    # goal braking at 1.0, a stop from the push speed at once 1.8 cm)
    stop_decel: float = param(0.3, gt=0.0)
    # the success tolerance (metrics.SuccessTolerance, `carpush run --success-tolerance`): the
    # mission is done only with the object's measured centre within goal_tolerance m of the goal
    # and its heading within goal_heading_tolerance rad; otherwise it fails (off_goal)
    goal_tolerance: float = param(SUCCESS.position, gt=0.0)
    goal_heading_tolerance: float = param(SUCCESS.heading, gt=0.0, le=math.pi)
    # s a push reference holds its end pose (the cars catch up on it)
    push_hold: float = param(1.0, ge=0.0)

    def validate(self) -> None:
        if self.feedback_stability not in get_args(FeedbackStability):
            raise ScenarioError(
                "feedback_stability",
                f"expected 'composite' or 'plan', got {self.feedback_stability!r}",
            )


@dataclass(frozen=True)
class Observation:
    """What the coordinator knows at a tick: ``car_poses`` (N, 3) rear-axle world poses,
    ``car_speeds`` (N,) m/s, ``object_pose`` the object's centre (m, m, rad); the times (s) they
    were measured ``car_pose_t`` (N,) and ``object_pose_t`` (None: at ``t``)."""

    tick: int
    t: float
    car_poses: FloatArray
    car_speeds: FloatArray
    object_pose: Pose
    car_pose_t: Sequence[float | None] | None = None
    object_pose_t: float | None = None
