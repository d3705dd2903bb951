"""The coordinator's mission as a pure state machine: plan in, per-car timed references out.

A mission runs the plan's segments as *legs*: maximal runs of consecutive segments with the same
contacts (``plan_legs.split_legs``). For each leg the cars first get to their contact poses
(``positioning`` for the first leg, ``repositioning`` between legs: the repositioning planner
(CL-CBS) backs the cars away, drives them to their new contacts and straight in; a car close
behind its contact just drives straight in), then push (``pushing``: every car's reference is its
rear axle riding rigidly with the object along the leg's planned path, open loop or with
feedback: ``carpush_common.mission.push``). After the last leg and a settling time the mission is
``done`` if the object lies within the goal (success) tolerance; anything that goes wrong, a miss
included (``off_goal``), makes it ``failed`` with a reason. A bumper that slides more than
``contact_slip_limit`` along its face while pushing is an event (``mission.contact_watch``): with
feedback the cars re-grasp (the repositioning planner takes them back to the leg's contacts on
the object as it lies, and the push goes on where it was), at most ``max_regrasps`` times; then,
and open loop at once, the mission fails (``slip: car 1 slid 5.2 cm along the face ...``).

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
when :attr:`Mission.estop_reason` becomes set. The mission's parameters and observation
(``mission.params``), the legs (``mission.plan_legs``) and the timed references
(``mission.references``) are importable from here too, where the services and tests take them.
"""

from __future__ import annotations

import math

import numpy as np

from carpush_common.config import CarModel, Scenario
from carpush_common.errors import CarpushError
from carpush_common.fleet.messages import MissionState, Phase, SegmentReference
from carpush_common.fleet.pose_watch import (
    PoseGate,
    PoseWatchParams,
    describe_stale,
    pose_age,
    stale_poses,
)
from carpush_common.geometry import FloatArray, Pose, compose, relative
from carpush_common.mission.contact_watch import ContactWatch, Lost, Slid
from carpush_common.mission.feedback import path_curvatures, push_radius_limits
from carpush_common.mission.metrics import SuccessTolerance, goal_error, off_goal_reason
from carpush_common.mission.params import MissionParams, Observation
from carpush_common.mission.plan_legs import (
    sample_plan_path,
    split_legs,
)
from carpush_common.mission.positioning import (
    RepositionFn,
    pose_error,
    repositioning_paths,
    straight_approaches,
)
from carpush_common.mission.push import CarPath, LegPush, formation_object_pose
from carpush_common.planning.plan import Plan

FINISHED: tuple[MissionState, ...] = ("done", "failed")  # nothing happens after these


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
        self._last_push: LegPush | None = None  # the current (or last) leg's push
        self._contacts = ContactWatch(self.car, self.n_cars, self.params)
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
    def max_slide(self) -> float:
        """m, the largest slide of a bumper along its face so far (any car, any leg)."""
        return self._contacts.max_slide

    @property
    def regrasps(self) -> list[str]:
        """Why each re-grasp was made (``"car 1 slid 5.2 cm ..."``)."""
        return self._contacts.regrasps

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
        tau = self._t - self._push.t0
        for i, seg in enumerate(leg.segments):
            if tau < seg.duration or i == len(leg.segments) - 1:
                return leg.indices[i]
            tau -= seg.duration
        return leg.first

    @property
    def _push(self) -> LegPush:
        """The current (or last) leg's push: the mission is only ever pushing after one began."""
        if self._last_push is None:
            raise CarpushError("no push has begun")
        return self._last_push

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
            if self.state == "pushing" and len(self._push.times):
                # where the object should be once the cars hold: pushed on from where it was last
                # seen, along the current reference, until now
                seen = relative(self._push.planned_object_at(object_t), obs.object_pose)
                self._hold_object = compose(self._push.planned_object_at(obs.t), seen)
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
        self._push.shift(shift)
        self._contacts.forget_gaps()
        if off_plan:
            # from where the cars and the object are now, back onto the leg's planned path
            self.replans += 1
            return self._push_refs(self._push.replan(obs))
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
        straight = straight_approaches(cars, targets, p, t0)
        if straight is not None:
            refs = [self._new_ref(i, phase, *path) for i, path in enumerate(straight)]
        else:
            refs = self._planned_reposition(obs, cars, targets, t0, phase)
        self._phase_end = max(float(r.times[-1]) for r in refs)
        self._phase_started = True
        return refs

    def _planned_reposition(
        self, obs: Observation, cars: FloatArray, targets: FloatArray, t0: float, phase: Phase
    ) -> list[SegmentReference]:
        """The repositioning planner's paths from the cars' poses to their contact poses, as
        references numbered car by car (``positioning.repositioning_paths``)."""
        paths = repositioning_paths(
            self._reposition, obs.object_pose, cars, targets, self.params, t0
        )
        return [self._new_ref(i, phase, *path) for i, path in enumerate(paths)]

    def _update_positioning(self, obs: Observation, cars: FloatArray) -> list[SegmentReference]:
        if not self._phase_started:
            return self._start_positioning(obs, cars)
        p = self.params
        errors = [pose_error(tuple(cars[i]), tuple(self._targets[i])) for i in range(self.n_cars)]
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

    # ---------------------------------------------------------------------------------------
    # pushing

    def _start_push(self, obs: Observation) -> list[SegmentReference]:
        self.state = "pushing"
        # the push after a re-grasp goes on along the leg's path where the last one got to
        progress = self._push.progress if self._regrasping else 0
        self._regrasping = False
        t0 = obs.t + self.params.lead_time
        r_min = self.radius_limits[self._leg][1]
        push = LegPush(self.legs[self._leg], self.scenario, self.params, r_min, t0, progress)
        self._last_push = push
        self._contacts.begin_push()
        if self.feedback:
            return self._push_refs(push.pursuit(obs, t0))
        return self._push_refs(push.open_loop(t0))

    def _push_refs(self, paths: list[CarPath]) -> list[SegmentReference]:
        """The push's car paths as references, numbered in order."""
        return [
            self._new_ref(c.car, "push", c.times, c.poses, c.speeds, c.formation) for c in paths
        ]

    def formation_object_pose(self, cars: FloatArray) -> Pose:
        """Where the object would be if every car's bumper sat exactly on the current leg's
        contact (``push.formation_object_pose``), ``cars`` (N, 3) rear-axle poses."""
        leg = self.legs[min(self._leg, len(self.legs) - 1)]
        return formation_object_pose(leg.contacts, cars, self.car)

    def _update_pushing(self, obs: Observation, cars: FloatArray) -> list[SegmentReference]:
        p = self.params
        leg = self.legs[self._leg]
        # deviation from the path the current references imply
        planned = self._push.planned_object_at(obs.t)
        deviation = math.dist(planned[:2], obs.object_pose[:2])
        self.max_deviation = max(self.max_deviation, deviation)
        if deviation > p.deviation_limit:
            self.fail(
                f"object_deviation: object {deviation:.3f} m from its planned pose at "
                f"t = {obs.t:.2f} s (limit {p.deviation_limit} m)"
            )
            return []
        end = self._push.end
        if obs.t < end:
            event = self._contacts.check(leg.contacts, cars, obs.object_pose, obs.t)
            if isinstance(event, Slid):
                return self._slid(obs, cars, event)
            if isinstance(event, Lost):
                self.fail(
                    f"contact_lost: car {event.car} bumper {event.gap:.3f} m off the object "
                    f"for {event.duration:.1f} s"
                )
                return []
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
            self._push.track_slip(obs)
        if self.feedback and self._push.correction_due(obs):
            self.replans += 1
            # starts at the observation's time, not after the lead: the cars are moving, and a
            # reference that starts later would hold them back by the lead's worth of path
            return self._push_refs(self._push.pursuit(obs, obs.t))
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

    def _slid(self, obs: Observation, cars: FloatArray, slid: Slid) -> list[SegmentReference]:
        """A bumper slid past ``contact_slip_limit``: re-grasp (with feedback, ``max_regrasps``
        times at most) or fail, naming the car and how far it slid."""
        p = self.params
        reason = self._contacts.slip_verdict(slid, self._leg, self.feedback)
        if reason is not None:
            self.fail(reason)
            return []
        self.state = "repositioning"
        self._regrasping = True
        leg = self.legs[self._leg]
        targets = np.array([c.car_pose(obs.object_pose, self.car) for c in leg.contacts])
        self._targets = targets
        refs = self._planned_reposition(obs, cars, targets, obs.t + p.lead_time, "reposition")
        self._phase_end = max(float(r.times[-1]) for r in refs)
        self._phase_started = True
        return refs
