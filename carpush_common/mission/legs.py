"""The coordinator's mission as a pure state machine: plan in, per-car timed references out.

A mission runs the plan's segments as *legs*: maximal runs of consecutive segments with the same
contacts. For each leg the cars first get to their contact poses (``positioning`` for the first
leg, ``repositioning`` between legs: the repositioning planner (CL-CBS) backs the cars away,
drives them to their new contacts and straight in; a car close behind its contact just drives
straight in), then push (``pushing``: every car's reference is its rear
axle riding rigidly with the object along the leg's planned path). After the last leg and a
settling time the mission is ``done`` if the object lies within the goal (success) tolerance;
anything that goes wrong, a miss included (``off_goal``), makes it ``failed`` with a reason.
A bumper that slides more than ``contact_slip_limit`` along its face while pushing is an event:
with feedback the cars re-grasp (the repositioning planner takes them back to the leg's contacts
on the object as it lies, and the push goes on where it was), at most ``max_regrasps`` times;
then, and open loop at once, the mission fails (``slip: car 1 slid 5.2 cm along the face ...``).

Two ways to drive a leg:
- open loop (the paper): references follow the plan's object poses; the measured object pose is
  only watched (deviation and contact loss fail the mission).
- feedback: the object's measured pose closes the loop. The formation is a car whose reference
  point is the middle of the cars' rear-axle line behind the pushed face, heading along the
  push: ``(x_axle, 0, 0)`` in the object frame for the rear face, ``(-x_axle, 0, pi)`` for the
  front face (:func:`formation_frame`, docs/architecture.md). Whenever the object is
  off its planned path (at most every ``feedback_interval`` seconds) the formation's path is
  re-generated from where the cars are, towards the planned path shifted by the object's
  measured slip relative to the formation (so that the *object* converges), steering with the
  planned curvature ``- 2 e_y / L^2 - 2 e_theta / L``, clipped at
  ``feedback_curvature_factor / r`` (factor at most 1) with ``r`` the leg's formation limit of
  :func:`push_radius_limits`: by default the composite contact's stable radius of the leg's
  contacts (``MissionParams.feedback_stability = "composite"``), so where the paper's per-car
  plan turns at its own limit (1.962 m on its cases) the feedback may still tighten the turn
  down to the composite bound (1.456 m) to pull back an object sliding outwards; with
  ``"plan"`` it never turns tighter than the plan's r_min_object (no car tighter than its
  stable-push radius r_min_car, paper eq. 2) and can only loosen a turn planned at the limit.
  It brakes into the leg's end; the contacts are kept (see docs/results.md, "Feedback inside
  the stable-push limits").

Stale and contradicted poses (``carpush_common.fleet.pose_watch``): while any pose is older than
``stale_after`` the mission holds (no new reference, timers frozen, ``reason`` says
``holding: object pose stale``); when the poses return it re-sends the references it held on,
shifted by the hold, or, if the object moved more than ``resume_tolerance`` meanwhile,
re-plans the push from the measured poses (positioning: the phase from the measured poses);
after ``stale_limit`` s it fails (``pose_stale``). A pose that jumps, or two cars that swap
identities, fail it at once (``pose_jump``, ``pose_swap``), naming the car.

In both modes the cars position (and reposition) around the object's *measured* pose. A change
of pushed face is a leg boundary like any other: the repositioning planner takes the cars round
the object (the coordinator's plans it in waves, carpush_common.planning.repositioning).

Everything is sim time (s) and world poses (m, m, rad). No I/O: :meth:`Mission.update` takes one
:class:`Observation` per tick and returns the references to send (``messages.SegmentReference``:
one type on both sides of the wire); the caller encodes, publishes, and sends an emergency stop
when :attr:`Mission.estop_reason` becomes set.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import get_args

import numpy as np

from carpush_common.config import CarModel, Scenario
from carpush_common.errors import CarpushError, ScenarioError
from carpush_common.fleet.messages import MissionState, Phase, SegmentReference
from carpush_common.fleet.pose_watch import (
    PoseGate,
    PoseWatchParams,
    describe_stale,
    pose_age,
    stale_poses,
)
from carpush_common.geometry import (
    FloatArray,
    Pose,
    compose,
    integrate_twist,
    inverse,
    relative,
    wrap_angle,
)
from carpush_common.mission.feedback import (
    STOP_CREEP,
    FeedbackStability,
    path_curvatures,
    pursue,
    push_radius_limits,
)
from carpush_common.mission.metrics import SuccessTolerance, goal_error, off_goal_reason
from carpush_common.params import ParamSet, param
from carpush_common.planning.plan import Contact, Plan, Segment

# a repositioning planner: (object pose, starts (N, 3), contact goals (N, 3)) -> per car
# (times (K,) from 0, poses (K, 3) ending at the goal, signed speeds (K,) of the motion from each
# sample to the next); raises CarpushError when it cannot
RepositionFn = Callable[
    [Pose, FloatArray, FloatArray], list[tuple[FloatArray, FloatArray, FloatArray]]
]


FINISHED: tuple[MissionState, ...] = ("done", "failed")  # nothing happens after these
SUCCESS = SuccessTolerance()  # the default goal tolerance of a mission (MissionParams)
MIN_SEGMENT_DURATION = 1e-3  # s; shorter plan segments are skipped


@dataclass(frozen=True)
class MissionParams(ParamSet):
    """How the coordinator runs a mission (``carpush_common.mission.legs``). Times in s (sim time),
    lengths in m, angles in rad."""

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


@dataclass(frozen=True)
class Leg:
    """Consecutive plan segments ``first .. first + len(segments) - 1`` sharing ``contacts``."""

    first: int
    segments: tuple[Segment, ...]
    contacts: tuple[Contact, ...]
    indices: tuple[int, ...] = ()  # plan index of each of ``segments``

    @property
    def duration(self) -> float:
        return sum(s.duration for s in self.segments)


def formation_frame(contacts: Sequence[Contact], size: Sequence[float], car: CarModel) -> Pose:
    """The formation's reference pose in the object frame for cars pushing with ``contacts`` (all
    on one face of a box of body extents ``size``): the middle of their rear-axle line behind the
    face, heading along the face's inward normal. ``(x_axle, 0, 0)`` on the rear face."""
    nx, ny = contacts[0].normal
    # the face middle lies on the object's boundary along -normal from its centre
    depth = 0.5 * (abs(nx) * float(size[0]) + abs(ny) * float(size[1])) + car.bumper_front
    return (-depth * nx, -depth * ny, math.atan2(ny, nx))


def formation_speed(twist: Sequence[float], frame: Pose) -> float:
    """Speed (m/s) of the formation's reference point ``frame`` (object frame) along its heading
    for the object's body ``twist``: positive when the cars drive forwards."""
    vx, vy, w = (float(v) for v in twist)
    px, py, th = frame
    return (vx - w * py) * math.cos(th) + (vy + w * px) * math.sin(th)


def _same_contacts(a: Sequence[Contact], b: Sequence[Contact], tol: float = 1e-6) -> bool:
    if len(a) != len(b):
        return False
    ka = sorted(a, key=lambda c: c.robot)
    kb = sorted(b, key=lambda c: c.robot)
    return all(
        x.robot == y.robot
        and math.dist(x.point, y.point) <= tol
        and math.dist(x.normal, y.normal) <= tol
        for x, y in zip(ka, kb, strict=True)
    )


def split_legs(plan: Plan) -> list[Leg]:
    """The plan's segments grouped into legs of unchanged contacts; raises CarpushError when a
    segment has no contacts (the plan was not allocated)."""
    legs: list[Leg] = []
    for i, seg in enumerate(plan.segments):
        if not seg.contacts:
            raise CarpushError(f"segment {i} has no contacts: the plan was not allocated")
        if seg.duration < MIN_SEGMENT_DURATION and len(plan.segments) > 1:
            continue  # a zero-length piece of a Dubins word: nothing to push
        if legs and _same_contacts(legs[-1].contacts, seg.contacts):
            last = legs[-1]
            legs[-1] = Leg(last.first, (*last.segments, seg), last.contacts, (*last.indices, i))
        else:
            contacts = tuple(sorted(seg.contacts, key=lambda c: c.robot))
            legs.append(Leg(i, (seg,), contacts, (i,)))
    return legs


def sample_plan_path(plan: Plan, step: float = 0.05) -> FloatArray:
    """The planned object poses (K, 3) along every segment, about every ``step`` m of path."""
    out: list[Pose] = []
    for seg in plan.segments:
        n = max(1, math.ceil(seg.length / step))
        dur = seg.duration
        for k in range(n):
            out.append(integrate_twist(seg.start_pose, seg.twist, dur * k / n))
    if plan.segments:
        out.append(plan.segments[-1].end_pose)
    return np.array(out, dtype=float).reshape(-1, 3)


def initial_car_poses(plan: Plan, car: CarModel, gap: float = 0.02) -> FloatArray:
    """Rear-axle start poses (N, 3): each car ``gap`` m behind its first contact (bumper not
    touching), for the object at the plan's start."""
    legs = split_legs(plan)
    first = legs[0]
    start = first.segments[0].start_pose
    out = np.empty((len(first.contacts), 3))
    for c in first.contacts:
        x, y, th = c.car_pose(start, car)
        out[c.robot] = (x - gap * math.cos(th), y - gap * math.sin(th), th)
    return out


def sample_reference(
    times: FloatArray, poses: FloatArray, speeds: FloatArray, t: float
) -> tuple[Pose, float]:
    """A timed reference at time ``t``: linearly interpolated pose and speed; outside its span,
    the first or last pose at zero speed."""
    if t <= times[0]:
        p = poses[0]
        return (float(p[0]), float(p[1]), float(p[2])), 0.0
    if t >= times[-1]:
        p = poses[-1]
        return (float(p[0]), float(p[1]), float(p[2])), 0.0
    j = int(np.searchsorted(times, t)) - 1
    a = (t - times[j]) / (times[j + 1] - times[j])
    p0, p1 = poses[j], poses[j + 1]
    th = p0[2] + a * wrap_angle(float(p1[2] - p0[2]))
    pose = (
        float(p0[0] + a * (p1[0] - p0[0])),
        float(p0[1] + a * (p1[1] - p0[1])),
        wrap_angle(float(th)),
    )
    return pose, float(speeds[j] + a * (speeds[j + 1] - speeds[j]))


def _car_speed(twist: Sequence[float], car_in_object: Pose) -> float:
    """Rear-axle speed along the car's heading for a car riding rigidly with the object."""
    vx, vy, w = twist
    px, py, pth = car_in_object
    return (vx - w * py) * math.cos(pth) + (vy + w * px) * math.sin(pth)


def straight_reference(
    start: Pose, goal: Pose, speed: float, t0: float, dt: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """From ``start`` to ``goal`` along the straight line at ``|speed|`` (signed by ``speed``),
    pose and heading interpolated linearly: times (K,), poses (K, 3), speeds (K,)."""
    dist = math.dist(start[:2], goal[:2])
    duration = max(dist / abs(speed), dt)
    n = max(2, math.ceil(duration / dt) + 1)
    a = np.linspace(0.0, 1.0, n)
    dth = wrap_angle(goal[2] - start[2])
    poses = np.stack(
        [
            start[0] + a * (goal[0] - start[0]),
            start[1] + a * (goal[1] - start[1]),
            (start[2] + a * dth + math.pi) % (2 * math.pi) - math.pi,
        ],
        axis=1,
    )
    speeds = np.full(n, speed if dist > 1e-9 else 0.0)
    speeds[-1] = 0.0
    return t0 + a * duration, poses, speeds


class Mission:
    """One mission's state machine (see the module docstring).

    ``plan``: allocated plan from the object's start pose (the coordinator plans from the
    scenario's start, or from the measured pose when the object lies far from it).
    ``reposition``: the repositioning planner (CL-CBS in the coordinator; a fake in tests).
    ``feedback``: close the loop on the object's measured pose.
    """

    def __init__(
        self,
        mission_id: str,
        scenario: Scenario,
        plan: Plan,
        reposition: RepositionFn,
        params: MissionParams | None = None,
        feedback: bool = False,
        pose_watch: PoseWatchParams | None = None,
    ) -> None:
        self.mission_id = mission_id
        self.scenario = scenario
        self.plan = plan
        self.car: CarModel = scenario.robots.car
        self.n_cars = scenario.robots.count
        self.params = params or MissionParams()
        self.feedback = feedback
        self.legs = split_legs(plan)
        for leg in self.legs:
            if sorted(c.robot for c in leg.contacts) != list(range(self.n_cars)):
                raise CarpushError(
                    f"segment {leg.first}: contacts name robots "
                    f"{sorted(c.robot for c in leg.contacts)}, the team is 0..{self.n_cars - 1}"
                )
        # per leg: the tightest radii (car, formation) the feedback may steer at
        self.radius_limits = [
            push_radius_limits(scenario, plan, leg.contacts, self.params.feedback_stability)
            for leg in self.legs
        ]
        self._reposition = reposition
        self.planned_path = sample_plan_path(plan)
        self.x_axle = -scenario.object.size[0] / 2 - self.car.bumper_front
        self.state: MissionState = "positioning"
        self.reason = ""
        self.estop_reason: str | None = None
        self.replans = 0
        self.ref_ids: list[int] = [-1] * self.n_cars
        self._next_ref = 0
        self._leg = 0
        self._phase_started = False
        self._phase_end = 0.0  # sim time the current phase's references end
        self._targets = np.zeros((self.n_cars, 3))
        self._push_t0 = 0.0
        self._push_times = np.zeros(0)
        self._push_object = np.zeros((0, 3))  # object poses the current push reference implies
        self._push_formation = np.zeros((0, 3))  # ... and the formation's (its cars' contacts)
        self._push_motion_end = 0.0  # sim time the current push reference stops moving
        self._slip: Pose | None = None  # filtered object pose in the commanded formation's frame
        self._slip_rate = np.zeros(3)  # ... and its rate (per s)
        self._slip_t = 0.0
        self._last_feedback = -math.inf
        self._progress = 0  # index along the leg's dense planned path reached so far
        self._gap_since: list[float | None] = [None] * self.n_cars
        # each bumper's place along its face (m, Contact.bumper_offset) when the leg's push began
        self._slide_from: list[float | None] = [None] * self.n_cars
        self.max_slide = 0.0  # m, the largest slide along a face so far (any car, any leg)
        self.regrasps: list[str] = []  # why each re-grasp was made ("car 1 slid 5.2 cm ...")
        self._regrasping = False  # the push that follows a re-grasp goes on where it was
        self._t = 0.0
        self.last_object_pose: Pose = plan.segments[0].start_pose
        self.max_deviation = 0.0
        self.pose_watch = pose_watch or PoseWatchParams()
        self.gate = PoseGate(self.pose_watch)
        self.holding = ""  # which poses are stale while the mission holds ("" when it does not)
        self.holds = 0  # holds so far
        self._hold_since: float | None = None
        self._hold_object: Pose = self.last_object_pose
        self._last_refs: dict[int, SegmentReference] = {}

    # ---------------------------------------------------------------------------------------
    # status

    @property
    def finished(self) -> bool:
        return self.state in FINISHED

    @property
    def n_segments(self) -> int:
        return len(self.plan.segments)

    @property
    def segment(self) -> int:
        """Plan segment in progress (the next leg's first while positioning)."""
        if self._leg >= len(self.legs) or self.state == "done":
            return self.n_segments - 1
        leg = self.legs[self._leg]
        if self.state != "pushing":
            return leg.first
        tau = self._t - self._push_t0
        for i, seg in enumerate(leg.segments):
            if tau < seg.duration or i == len(leg.segments) - 1:
                return leg.indices[i]
            tau -= seg.duration
        return leg.first

    def fail(self, reason: str) -> None:
        """End the mission as failed; the caller must stop the fleet (``estop_reason``)."""
        if self.finished:
            return
        self.state = "failed"
        self.reason = reason
        self.estop_reason = reason

    # ---------------------------------------------------------------------------------------
    # the tick

    def update(self, obs: Observation) -> list[SegmentReference]:
        """Advance the state machine with one observation; the references to send now."""
        if self.finished:
            return []
        self._t = obs.t
        cars = np.asarray(obs.car_poses, dtype=float).reshape(self.n_cars, 3)
        if not self._poses_usable(obs, cars):
            return []
        self.last_object_pose = obs.object_pose
        try:
            if self._hold_since is not None:
                resumed = self._resume(obs, cars)
                if resumed is not None:
                    return resumed
            if self.state in ("positioning", "repositioning"):
                return self._update_positioning(obs, cars)
            return self._update_pushing(obs, cars)
        except CarpushError as err:
            self.fail(f"{self.state}_failed: {err}")
            return []

    # ---------------------------------------------------------------------------------------
    # stale and contradicted poses

    def _poses_usable(self, obs: Observation, cars: FloatArray) -> bool:
        """Judge the observation's poses: False (hold, or fail) when the mission must not act."""
        w = self.pose_watch
        stamps = (
            [obs.t] * self.n_cars
            if obs.car_pose_t is None
            else [obs.t if s is None else float(s) for s in obs.car_pose_t]
        )
        object_t = obs.t if obs.object_pose_t is None else obs.object_pose_t
        fault = self.gate.check(cars.tolist(), stamps, obs.object_pose, object_t)
        if fault is not None:
            self.fail(fault.describe())
            return False
        stale = stale_poses([pose_age(obs.t, s) for s in stamps], pose_age(obs.t, object_t), w)
        if not stale:
            return True
        if self._hold_since is None:
            self._hold_since = obs.t
            self._hold_object = obs.object_pose
            if self.state == "pushing" and len(self._push_times):
                # where the object should be once the cars hold: pushed on from where it was last
                # seen, along the current reference, until now
                seen = relative(self._planned_object_at(object_t), obs.object_pose)
                self._hold_object = compose(self._planned_object_at(obs.t), seen)
            self.holds += 1
        self.holding = describe_stale(stale)
        self.reason = f"holding: {self.holding}"
        held = obs.t - self._hold_since
        if held >= w.stale_limit:
            self.fail(
                f"pose_stale: {self.holding} for {held:.1f} s (the limit is {w.stale_limit:g} s)"
            )
        return False

    def _resume(self, obs: Observation, cars: FloatArray) -> list[SegmentReference] | None:
        """Poses are back after a hold: the references to send now, None to go on as usual."""
        assert self._hold_since is not None
        shift = obs.t - self._hold_since
        moved = math.dist(self._hold_object[:2], obs.object_pose[:2])
        self._hold_since = None
        self.holding = ""
        self.reason = ""
        off_plan = moved > self.pose_watch.resume_tolerance
        if self.state in ("positioning", "repositioning"):
            if not self._phase_started:
                return None
            if off_plan:
                return self._start_positioning(obs, cars)
            self._phase_end += shift
            return self._shifted_refs(shift)
        self._push_t0 += shift
        self._push_times = self._push_times + shift
        self._push_motion_end += shift
        self._slip_t += shift
        self._last_feedback += shift
        self._gap_since = [None] * self.n_cars
        if off_plan:
            # from where the cars and the object are now, back onto the leg's planned path
            self.replans += 1
            self._slip = None
            self._last_feedback = obs.t
            return self._pursuit_refs(obs, obs.t)
        return self._shifted_refs(shift)

    def _shifted_refs(self, shift: float) -> list[SegmentReference]:
        """Every car's last reference again, ``shift`` s later (new ids)."""
        return [
            self._new_ref(car, r.phase, r.times + shift, r.poses, r.speeds, r.formation)
            for car, r in sorted(self._last_refs.items())
        ]

    def _new_ref(
        self,
        car: int,
        phase: Phase,
        times: FloatArray,
        poses: FloatArray,
        speeds: FloatArray,
        formation: FloatArray | None = None,
    ) -> SegmentReference:
        ref_id = self._next_ref
        self._next_ref += 1
        self.ref_ids[car] = ref_id
        ref = SegmentReference(
            car=car,
            mission=self.mission_id,
            ref_id=ref_id,
            phase=phase,
            segment=self.segment,
            times=np.asarray(times, dtype=float),
            poses=np.asarray(poses, dtype=float),
            speeds=np.asarray(speeds, dtype=float),
            curvatures=path_curvatures(np.asarray(poses, dtype=float), np.asarray(speeds)),
            formation=np.zeros((0, 4)) if formation is None else formation,
        )
        self._last_refs[car] = ref
        return ref

    # ---------------------------------------------------------------------------------------
    # positioning and repositioning

    def _leg_anchor(self, obs: Observation) -> Pose:
        """Object pose around which the current leg's contacts are placed: the measured one,
        in both modes (a car cannot drive into the object). Open loop, the push references
        still follow the planned poses."""
        return obs.object_pose

    def _start_positioning(self, obs: Observation, cars: FloatArray) -> list[SegmentReference]:
        p = self.params
        leg = self.legs[self._leg]
        anchor = self._leg_anchor(obs)
        t0 = obs.t + p.lead_time
        targets = np.array([c.car_pose(anchor, self.car) for c in leg.contacts])
        self._targets = targets
        phase: Phase = "position" if self._leg == 0 else "reposition"
        approachable = all(
            self._approachable(tuple(cars[i]), tuple(targets[i])) for i in range(self.n_cars)
        )
        refs: list[SegmentReference] = []
        if approachable:
            for i in range(self.n_cars):
                times, poses, speeds = straight_reference(
                    tuple(cars[i]), tuple(targets[i]), p.approach_speed, t0, p.dt
                )
                refs.append(self._new_ref(i, phase, times, poses, speeds))
        else:
            refs = self._planned_reposition(obs, cars, targets, t0, phase)
        self._phase_end = max(float(r.times[-1]) for r in refs)
        self._phase_started = True
        return refs

    def _approachable(self, car: Pose, target: Pose) -> bool:
        """True when ``car`` can reach ``target`` by a straight forward approach."""
        p = self.params
        dx, dy, dth = relative(target, car)
        return (
            -p.approach_distance_max <= dx <= p.position_tolerance
            and abs(dy) <= p.approach_lateral_max
            and abs(dth) <= p.approach_heading_max
        )

    def _planned_reposition(
        self, obs: Observation, cars: FloatArray, targets: FloatArray, t0: float, phase: Phase
    ) -> list[SegmentReference]:
        """The repositioning planner's paths from the cars' poses to their contact poses (it
        backs cars out of contact and drives them straight in itself)."""
        paths = self._reposition(obs.object_pose, cars.copy(), targets.copy())
        if len(paths) != self.n_cars:
            raise CarpushError(f"repositioning returned {len(paths)} paths for {self.n_cars} cars")
        refs = []
        for i in range(self.n_cars):
            times, poses, speeds = (np.asarray(a, dtype=float) for a in paths[i])
            poses = poses.reshape(-1, 3)
            if len(times) < 1 or len(poses) != len(times) or len(speeds) != len(times):
                raise CarpushError(f"repositioning path {i} has inconsistent shapes")
            end = poses[-1]
            if self._pose_error(tuple(end), tuple(targets[i]))[0] > self.params.position_tolerance:
                raise CarpushError(f"repositioning path {i} does not end at its contact pose")
            refs.append(self._new_ref(i, phase, t0 + times - times[0], poses, speeds))
        return refs

    def _update_positioning(self, obs: Observation, cars: FloatArray) -> list[SegmentReference]:
        if not self._phase_started:
            return self._start_positioning(obs, cars)
        p = self.params
        errors = [
            self._pose_error(tuple(cars[i]), tuple(self._targets[i])) for i in range(self.n_cars)
        ]
        at_goal = all(d <= p.position_tolerance and h <= p.heading_tolerance for d, h in errors)
        near = all(
            d <= 3 * p.position_tolerance and h <= 3 * p.heading_tolerance for d, h in errors
        )
        ended = obs.t >= self._phase_end
        if (at_goal and ended) or (near and obs.t >= self._phase_end + p.settle_wait):
            return self._start_push(obs)
        if obs.t >= self._phase_end + p.phase_grace:
            worst = int(np.argmax([d + h for d, h in errors]))
            d, h = errors[worst]
            self.fail(
                f"{self.state}_timeout: car {worst} is {d:.3f} m and {h:.3f} rad from its "
                f"contact pose {p.phase_grace:.1f} s after its reference ended"
            )
        return []

    @staticmethod
    def _pose_error(a: Pose, b: Pose) -> tuple[float, float]:
        return math.dist(a[:2], b[:2]), abs(wrap_angle(a[2] - b[2]))

    # ---------------------------------------------------------------------------------------
    # pushing

    def _start_push(self, obs: Observation) -> list[SegmentReference]:
        self.state = "pushing"
        if not self._regrasping:
            self._progress = 0
        self._regrasping = False
        self._push_t0 = obs.t + self.params.lead_time
        self._gap_since = [None] * self.n_cars
        self._slide_from = [None] * self.n_cars
        self._push_times = np.zeros(0)
        self._slip = None
        if self.feedback:
            self._last_feedback = obs.t
            return self._pursuit_refs(obs, self._push_t0)
        return self._open_loop_refs(self._push_t0)

    def _open_loop_refs(self, t0: float) -> list[SegmentReference]:
        """Every car rides with the object along the leg's planned segments from ``t0``, braking
        into the leg's end at ``stop_decel`` (the planned path, re-timed: a dead stop from the
        push speed leaves the object coasting on, off the bumpers)."""
        leg = self.legs[self._leg]
        dt = self.params.dt
        taus: list[float] = []
        obj_l: list[Pose] = []
        twists: list[tuple[float, float, float]] = []
        tau0 = 0.0
        for k, seg in enumerate(leg.segments):
            n = max(1, math.ceil(seg.duration / dt))
            last = k == len(leg.segments) - 1
            for j in range(n + 1 if last else n):
                tau = seg.duration * j / n
                taus.append(tau0 + tau)
                obj_l.append(integrate_twist(seg.start_pose, seg.twist, tau))
                twists.append(seg.twist)
            tau0 += seg.duration
        # the formation's reference point moves at |vx| along the leg: brake on what is left
        tau_k = np.array(taus)
        v_ref = np.array([abs(tw[0]) for tw in twists])
        remaining = np.concatenate([np.cumsum((np.diff(tau_k) * v_ref[:-1])[::-1])[::-1], [0.0]])
        factor = np.clip(
            np.sqrt(2.0 * self.params.stop_decel * remaining) / np.maximum(v_ref, 1e-9),
            np.minimum(1.0, STOP_CREEP / np.maximum(v_ref, 1e-9)),
            1.0,
        )
        step = np.diff(tau_k) * 2.0 / (factor[:-1] + factor[1:])
        times = t0 + np.concatenate([[0.0], np.cumsum(step)])
        scaled = [
            (float(f) * tw[0], float(f) * tw[1], float(f) * tw[2])
            for f, tw in zip(factor, twists, strict=True)
        ]
        return self._push_refs(times, np.array(obj_l), scaled)

    def _push_refs(
        self,
        times: FloatArray,
        objects: FloatArray,
        twists: Sequence[Sequence[float]],
        slip: Pose = (0.0, 0.0, 0.0),
    ) -> list[SegmentReference]:
        """Car references riding with the formation's object poses ``objects`` (K, 3); the
        object itself is expected at ``objects[k] * slip``. The last pose is held for
        ``push_hold`` s more: the cars lag their reference a little while braking (about 1 cm
        measured) and catch up on the held pose before the leg ends."""
        hold = self.params.push_hold
        self._push_motion_end = float(times[-1]) if len(times) else 0.0
        if hold > 0.0 and len(times):
            times = np.append(times, times[-1] + hold)
            objects = np.vstack([objects, np.asarray(objects)[-1:]])
            twists = [*twists, (0.0, 0.0, 0.0)]
        leg = self.legs[self._leg]
        self._push_times = times
        self._push_formation = np.asarray(objects, dtype=float)
        self._push_object = (
            objects if slip == (0.0, 0.0, 0.0) else np.array([compose(o, slip) for o in objects])
        )
        refs = []
        for c in leg.contacts:
            in_obj = c.car_pose_in_object(self.car)
            poses = np.array([compose(o, in_obj) for o in objects])
            speeds = np.array([_car_speed(tw, in_obj) for tw in twists])
            speeds[-2 if hold > 0.0 and len(speeds) > 1 else -1 :] = 0.0
            formation = []
            for other in leg.contacts:
                if other.robot != c.robot:
                    off = relative(other.car_pose_in_object(self.car), in_obj)
                    formation.append((float(other.robot), *off))
            refs.append(
                self._new_ref(
                    c.robot, "push", times, poses, speeds, np.array(formation).reshape(-1, 4)
                )
            )
        return refs

    def _leg_planned_reference_path(
        self, slip: Pose = (0.0, 0.0, 0.0)
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The path the formation's reference point must follow for the object, slipped by
        ``slip`` (its pose in the frame the cars' contacts imply), to follow the leg's planned
        path, every ~1 cm: poses (M, 3), the object's body speed vx (M,) and the path's
        curvature (M,) 1/m at each; the speed is the formation frame's forward speed (the body
        speed vx on the rear face)."""
        leg = self.legs[self._leg]
        pts: list[Pose] = []
        vxs: list[float] = []
        kappas: list[float] = []
        frame = formation_frame(leg.contacts, self.scenario.object.size, self.car)
        ref = compose(inverse(slip), frame)
        for seg in leg.segments:
            n = max(2, math.ceil(seg.length / 0.01))
            v = formation_speed(seg.twist, frame)
            kappa = seg.twist[2] / v if abs(v) > 1e-9 else 0.0
            for j in range(n):
                o = integrate_twist(seg.start_pose, seg.twist, seg.duration * j / n)
                pts.append(compose(o, ref))
                vxs.append(v)
                kappas.append(kappa)
        pts.append(compose(leg.segments[-1].end_pose, ref))
        vxs.append(vxs[-1])
        kappas.append(kappas[-1])
        return np.array(pts), np.array(vxs), np.array(kappas)

    def formation_object_pose(self, cars: FloatArray) -> Pose:
        """Where the object would be if every car's bumper sat exactly on its contact: the mean
        over cars of ``car_pose * inverse(car_pose_in_object)``."""
        leg = self.legs[min(self._leg, len(self.legs) - 1)]
        implied = np.array(
            [
                compose(tuple(cars[c.robot]), inverse(c.car_pose_in_object(self.car)))
                for c in leg.contacts
            ]
        )
        th = math.atan2(float(np.sin(implied[:, 2]).mean()), float(np.cos(implied[:, 2]).mean()))
        return (float(implied[:, 0].mean()), float(implied[:, 1].mean()), th)

    def _commanded_formation(self, t: float) -> Pose | None:
        """Where the current push reference has the formation's object pose at ``t`` (None
        outside it)."""
        times = self._push_times
        if len(times) == 0 or not times[0] <= t <= times[-1]:
            return None
        pose, _ = sample_reference(times, self._push_formation, np.zeros(len(times)), t)
        return pose

    def _track_slip(self, obs: Observation) -> None:
        """Filter of the object's measured pose in the commanded formation's frame: the slip the
        feedback corrects, with the measurement noise averaged out. A critically damped g-h
        (alpha-beta) filter with time constant ``feedback_slip_time`` per component: it follows a
        steadily growing slip (an object sliding out of a turn) without lag."""
        # compare the measurement with the formation of the time it was taken: object_latency
        # old, or older where its stamp says so (a latency nobody told the coordinator of)
        age = self.params.object_latency
        if obs.object_pose_t is not None:
            age = max(age, obs.t - obs.object_pose_t)
        formation = self._commanded_formation(obs.t - age)
        if formation is None:
            return
        measured = np.array(relative(formation, obs.object_pose))
        if self._slip is None:
            self._slip = (float(measured[0]), float(measured[1]), float(measured[2]))
            self._slip_t = obs.t
            self._slip_rate = np.zeros(3)
            return
        dt = max(obs.t - self._slip_t, 0.0)
        theta = math.exp(-dt / self.params.feedback_slip_time)
        g, h = 1.0 - theta * theta, (1.0 - theta) ** 2
        predicted = np.array(self._slip) + self._slip_rate * dt
        residual = measured - predicted
        residual[2] = wrap_angle(float(residual[2]))
        estimate = predicted + g * residual
        if dt > 0.0:
            self._slip_rate = self._slip_rate + (h / dt) * residual
        self._slip = (float(estimate[0]), float(estimate[1]), wrap_angle(float(estimate[2])))
        self._slip_t = obs.t

    def _estimated_object(self, obs: Observation) -> Pose:
        """The object's pose for the feedback: the commanded formation with the filtered slip
        (the measured pose before there is one)."""
        formation = self._commanded_formation(obs.t)
        if formation is None or self._slip is None:
            return obs.object_pose
        return compose(formation, self._slip)

    def _pursuit_refs(self, obs: Observation, t0: float) -> list[SegmentReference]:
        """Feedback references: the formation follows the planned path, corrected for the
        object's slip relative to the formation so that the *object* converges to its planned
        path. A new reference continues the current one (from where it has the formation now,
        not from where the cars are measured: replanning from the cars every interval would add
        their tracking lag and the measurement noise to the path each time, and where the plan
        turns at the curvature limit none of that can be steered back); the slip is the object's
        filtered pose in that commanded formation, so it also holds the cars' tracking errors.
        The first reference of a leg starts from the cars. Steering law on the reference point's
        path: curvature = planned curvature - 2 e_y / L^2 - 2 e_theta / L (lateral and heading
        error e_y, e_theta; L the lookahead), damping ratio 0.7 about the path."""
        p = self.params
        commanded = self._commanded_formation(obs.t)
        if commanded is None or self._slip is None:
            cars = np.asarray(obs.car_poses, dtype=float).reshape(self.n_cars, 3)
            formation = self.formation_object_pose(cars)
            slip = relative(formation, obs.object_pose)
        else:
            formation, slip = commanded, self._slip
        path, vxs, kappas = self._leg_planned_reference_path(slip)
        frame = self._frame()
        r_min = self.radius_limits[self._leg][1]
        kappa_max = p.feedback_curvature_factor / (r_min if r_min > 0 else 0.1)
        lookahead = p.feedback_lookahead
        ref_in_obj = frame
        to_obj = inverse(frame)
        f = compose(formation, ref_in_obj)
        j = self._progress = self._nearest(path, f)
        speed = float(np.median(vxs)) if len(vxs) else self.car.push_speed
        times, objects, twists = pursue(
            path,
            vxs,
            kappas,
            f,
            j,
            t0,
            speed,
            kappa_max,
            lookahead,
            p.dt,
            p.stop_decel,
            to_obj,
            self._object_twist,
        )
        twists.append(twists[-1] if twists else (speed, 0.0, 0.0))
        return self._push_refs(np.array(times), np.array(objects), twists, slip)

    def _nearest(self, path: FloatArray, f: Pose) -> int:
        """Index of the point of ``path`` (M, 3) nearest to ``f`` within a window around the
        progress so far (a path that passes near itself must not make progress jump)."""
        lo = max(0, self._progress - 100)
        hi = min(len(path), self._progress + 600)
        d = np.hypot(path[lo:hi, 0] - f[0], path[lo:hi, 1] - f[1])
        return lo + int(np.argmin(d))

    def _frame(self) -> Pose:
        """The current leg's formation frame (object frame, :func:`formation_frame`)."""
        leg = self.legs[min(self._leg, len(self.legs) - 1)]
        return formation_frame(leg.contacts, self.scenario.object.size, self.car)

    def _object_twist(self, twist_f: tuple[float, float, float]) -> tuple[float, float, float]:
        """Object body twist whose formation frame (``(x_axle, 0, 0)`` on the rear face) moves
        with body twist ``twist_f = (v, 0, w)``."""
        v, _, w = twist_f
        fx, fy, fth = self._frame()
        # the object's centre seen from the formation frame, and its velocity there
        px, py, _ = inverse((fx, fy, fth))
        ux, uy = v - w * py, w * px
        c, s = math.cos(fth), math.sin(fth)
        return (c * ux - s * uy, s * ux + c * uy, w)

    def _planned_object_at(self, t: float) -> Pose:
        times, objects = self._push_times, self._push_object
        if t <= times[0]:
            o = objects[0]
        elif t >= times[-1]:
            o = objects[-1]
        else:
            pose, _ = sample_reference(times, objects, np.zeros(len(times)), t)
            return pose
        return (float(o[0]), float(o[1]), float(o[2]))

    def _update_pushing(self, obs: Observation, cars: FloatArray) -> list[SegmentReference]:
        p = self.params
        leg = self.legs[self._leg]
        # deviation from the path the current references imply
        planned = self._planned_object_at(obs.t)
        deviation = math.dist(planned[:2], obs.object_pose[:2])
        self.max_deviation = max(self.max_deviation, deviation)
        if deviation > p.deviation_limit:
            self.fail(
                f"object_deviation: object {deviation:.3f} m from its planned pose at "
                f"t = {obs.t:.2f} s (limit {p.deviation_limit} m)"
            )
            return []
        end = float(self._push_times[-1])
        if obs.t < end:
            for c in leg.contacts:
                slide = self._slide(c, tuple(cars[c.robot]), obs.object_pose)
                if abs(slide) > p.contact_slip_limit:
                    return self._slid(obs, cars, c.robot, slide)
                gap = self._contact_gap(c, tuple(cars[c.robot]), obs.object_pose)
                if gap > p.contact_gap_limit:
                    since = self._gap_since[c.robot]
                    if since is None:
                        self._gap_since[c.robot] = obs.t
                    elif obs.t - since >= p.contact_loss_time:
                        self.fail(
                            f"contact_lost: car {c.robot} bumper {gap:.3f} m off the object "
                            f"for {obs.t - since:.1f} s"
                        )
                        return []
                else:
                    self._gap_since[c.robot] = None
        if obs.t >= end:
            if self._leg == len(self.legs) - 1:
                if obs.t >= end + p.settle_time:
                    self._judge_goal(obs.object_pose)
                return []
            self._leg += 1
            self.state = "repositioning"
            self._phase_started = False
            return self._start_positioning(obs, cars)
        if self.feedback:
            self._track_slip(obs)
        if (
            self.feedback
            and obs.t < self._push_motion_end  # not while the cars catch up on the end pose
            and obs.t - self._last_feedback >= p.feedback_interval
            and self._path_error(self._estimated_object(obs)) > p.feedback_threshold
        ):
            self._last_feedback = obs.t
            self.replans += 1
            # starts at the observation's time, not after the lead: the cars are moving, and a
            # reference that starts later would hold them back by the lead's worth of path
            return self._pursuit_refs(obs, obs.t)
        return []

    def _judge_goal(self, object_pose: Pose) -> None:
        """Done when the measured ``object_pose`` lies within the goal tolerance of the plan's
        end, else failed with the miss as its reason (``off_goal: 19.5 cm, ...``)."""
        p = self.params
        err = goal_error(object_pose, self.plan.segments[-1].end_pose)
        tol = SuccessTolerance(p.goal_tolerance, p.goal_heading_tolerance)
        if err.within(tol):
            self.state = "done"
            return
        self.fail(off_goal_reason(err, tol))

    def _path_error(self, object_pose: Pose) -> float:
        """Lateral distance (m) plus heading error (rad) of the object from the leg's planned path."""
        path, _, _ = self._leg_planned_reference_path()
        f = compose(object_pose, self._frame())
        j = self._nearest(path, f)
        _, dy, dth = relative(tuple(path[j]), f)
        return abs(dy) + abs(dth)

    def _slide(self, contact: Contact, car_pose: Pose, object_pose: Pose) -> float:
        """How far (m, signed as ``Contact.bumper_offset``) the car's bumper has slid along its
        face since the push began (its first pushing tick, or the last re-grasp)."""
        along, _ = contact.bumper_offset(object_pose, car_pose, self.car)
        start = self._slide_from[contact.robot]
        if start is None:
            self._slide_from[contact.robot] = along
            return 0.0
        self.max_slide = max(self.max_slide, abs(along - start))
        return along - start

    def _slid(
        self, obs: Observation, cars: FloatArray, car: int, slide: float
    ) -> list[SegmentReference]:
        """Car ``car``'s bumper slid ``slide`` m, past ``contact_slip_limit``: re-grasp (with
        feedback, ``max_regrasps`` times at most) or fail, naming the car and how far it slid."""
        p = self.params
        what = (
            f"car {car} slid {abs(slide) * 100:.1f} cm along the face "
            f"(limit {p.contact_slip_limit * 100:.1f} cm) in leg {self._leg}"
        )
        if not self.feedback or len(self.regrasps) >= p.max_regrasps:
            done = f"; {len(self.regrasps)} re-grasps before" if self.regrasps else ""
            self.fail(f"slip: {what}{done}")
            return []
        self.regrasps.append(what)
        self.state = "repositioning"
        self._regrasping = True
        leg = self.legs[self._leg]
        targets = np.array([c.car_pose(obs.object_pose, self.car) for c in leg.contacts])
        self._targets = targets
        refs = self._planned_reposition(obs, cars, targets, obs.t + p.lead_time, "reposition")
        self._phase_end = max(float(r.times[-1]) for r in refs)
        self._phase_started = True
        return refs

    def _contact_gap(self, contact: Contact, car_pose: Pose, object_pose: Pose) -> float:
        """Distance (m) from the car's bumper face to its contact face along the face normal
        (positive: the bumper is off the face)."""
        q = relative(object_pose, car_pose)
        bx = q[0] + self.car.bumper_front * math.cos(q[2])
        by = q[1] + self.car.bumper_front * math.sin(q[2])
        nx, ny = contact.normal
        return (contact.point[0] - bx) * nx + (contact.point[1] - by) * ny
