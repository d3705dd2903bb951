"""One leg's push: the references that carry the cars with the object along the leg's planned path.

Two ways to drive a leg:
- open loop (the paper, :meth:`LegPush.open_loop`): references follow the plan's object poses;
  the mission only watches the measured object pose (deviation and contact loss fail it).
- feedback (:meth:`LegPush.pursuit`): the object's measured pose closes the loop. The formation
  is a car whose reference point is the middle of the cars' rear-axle line behind the pushed
  face, heading along the push: ``(x_axle, 0, 0)`` in the object frame for the rear face,
  ``(-x_axle, 0, pi)`` for the front face (``plan_legs.formation_frame``, docs/architecture.md).
  Whenever the object is off its planned path (at most every ``feedback_interval`` seconds,
  :meth:`LegPush.correction_due`) the formation's path is re-generated from where the cars
  are, towards the planned path shifted by the object's measured slip relative to the formation
  (:meth:`LegPush.track_slip`, so that the *object* converges), steering with the planned
  curvature ``- 2 e_y / L^2 - 2 e_theta / L``, clipped at ``feedback_curvature_factor / r``
  (factor at most 1) with ``r`` the leg's formation limit of ``feedback.push_radius_limits``:
  by default the composite contact's stable radius of the leg's contacts
  (``MissionParams.feedback_stability = "composite"``), so where the paper's per-car plan turns
  at its own limit (1.962 m on its cases) the feedback may still tighten the turn down to the
  composite bound (1.456 m) to pull back an object sliding outwards; with ``"plan"`` it never
  turns tighter than the plan's r_min_object (no car tighter than its stable-push radius
  r_min_car, paper eq. 2) and can only loosen a turn planned at the limit. It brakes into the
  leg's end; the contacts are kept (see docs/results.md, "Feedback inside the stable-push
  limits"). The law itself is ``feedback.pursue``.

Either way the push keeps the reference it sent last (times, the formation's and the object's
poses it implies), which the mission reads for the object's planned pose at a time. Sim time
(s), world poses (m, m, rad), body twists (m/s, m/s, rad/s); pure, no I/O: the mission
(``carpush_common.mission.legs``) numbers the car paths as references and sends them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from carpush_common.config import CarModel, Scenario
from carpush_common.geometry import (
    FloatArray,
    Pose,
    compose,
    integrate_twist,
    inverse,
    relative,
    wrap_angle,
)
from carpush_common.mission.feedback import STOP_CREEP, pursue
from carpush_common.mission.params import MissionParams, Observation
from carpush_common.mission.plan_legs import Leg, car_speed, formation_frame, formation_speed
from carpush_common.mission.references import sample_reference
from carpush_common.planning.plan import Contact


class CarPath(NamedTuple):
    """One car's push reference before the mission numbers it: times (K,) s, rear-axle poses
    (K, 3), signed speeds (K,) m/s, and the other cars' rear axles in this car's frame while it
    sits on its contact, ``formation`` (N - 1, 4) rows ``(car, x, y, theta)``."""

    car: int
    times: FloatArray
    poses: FloatArray
    speeds: FloatArray
    formation: FloatArray


def formation_object_pose(contacts: Sequence[Contact], cars: FloatArray, car: CarModel) -> Pose:
    """Where the object would be if every car's bumper sat exactly on its contact: the mean over
    ``contacts`` of ``car_pose * inverse(car_pose_in_object)``, ``cars`` (N, 3) rear-axle poses."""
    implied = np.array(
        [compose(tuple(cars[c.robot]), inverse(c.car_pose_in_object(car))) for c in contacts]
    )
    th = math.atan2(float(np.sin(implied[:, 2]).mean()), float(np.cos(implied[:, 2]).mean()))
    return (float(implied[:, 0].mean()), float(implied[:, 1].mean()), th)


class LegPush:
    """The push of ``leg`` that starts at sim time ``t0`` (s): its references, the object's slip
    in the commanded formation (feedback) and the progress along the leg's planned path.

    ``r_min``: the leg's formation radius limit (m, ``feedback.push_radius_limits``);
    ``progress``: where along the leg's dense planned path an earlier push of the same leg got
    to (the push after a re-grasp goes on there). ``times`` (K,), ``objects`` and ``formation``
    (K, 3): the current reference's sample times and the object's and the formation's object
    poses it implies (empty before the first); ``motion_end`` the sim time it stops moving.
    """

    def __init__(
        self,
        leg: Leg,
        scenario: Scenario,
        params: MissionParams,
        r_min: float,
        t0: float,
        progress: int = 0,
    ) -> None:
        self.leg = leg
        self.scenario = scenario
        self.car: CarModel = scenario.robots.car
        self.n_cars = scenario.robots.count
        self.params = params
        self.r_min = r_min
        self.frame = formation_frame(leg.contacts, scenario.object.size, self.car)
        self.t0 = t0
        self.times = np.zeros(0)
        self.objects = np.zeros((0, 3))  # object poses the current push reference implies
        self.formation = np.zeros((0, 3))  # ... and the formation's (its cars' contacts)
        self.motion_end = 0.0
        self.slip: Pose | None = None  # filtered object pose in the commanded formation's frame
        self._slip_rate = np.zeros(3)  # ... and its rate (per s)
        self._slip_t = 0.0
        self.last_feedback = -math.inf  # sim time of the last feedback reference
        self.progress = progress  # index along the leg's dense planned path reached so far

    # ---------------------------------------------------------------------------------------
    # the current reference

    def shift(self, shift: float) -> None:
        """The mission held ``shift`` s: the push's times move on by as much."""
        self.t0 += shift
        self.times = self.times + shift
        self.motion_end += shift
        self._slip_t += shift
        self.last_feedback += shift

    @property
    def end(self) -> float:
        """Sim time (s) the current reference ends (its end pose held)."""
        return float(self.times[-1])

    def planned_object_at(self, t: float) -> Pose:
        """The object's pose the current reference has at sim time ``t`` (its first or last
        outside it)."""
        times, objects = self.times, self.objects
        if t <= times[0]:
            o = objects[0]
        elif t >= times[-1]:
            o = objects[-1]
        else:
            pose, _ = sample_reference(times, objects, np.zeros(len(times)), t)
            return pose
        return (float(o[0]), float(o[1]), float(o[2]))

    def commanded_formation(self, t: float) -> Pose | None:
        """Where the current push reference has the formation's object pose at ``t`` (None
        outside it)."""
        times = self.times
        if len(times) == 0 or not times[0] <= t <= times[-1]:
            return None
        pose, _ = sample_reference(times, self.formation, np.zeros(len(times)), t)
        return pose

    # ---------------------------------------------------------------------------------------
    # feedback

    def track_slip(self, obs: Observation) -> None:
        """Filter of the object's measured pose in the commanded formation's frame: the slip the
        feedback corrects, with the measurement noise averaged out. A critically damped g-h
        (alpha-beta) filter with time constant ``feedback_slip_time`` per component: it follows a
        steadily growing slip (an object sliding out of a turn) without lag."""
        # compare the measurement with the formation of the time it was taken: object_latency
        # old, or older where its stamp says so (a latency nobody told the coordinator of)
        age = self.params.object_latency
        if obs.object_pose_t is not None:
            age = max(age, obs.t - obs.object_pose_t)
        formation = self.commanded_formation(obs.t - age)
        if formation is None:
            return
        measured = np.array(relative(formation, obs.object_pose))
        if self.slip is None:
            self.slip = (float(measured[0]), float(measured[1]), float(measured[2]))
            self._slip_t = obs.t
            self._slip_rate = np.zeros(3)
            return
        dt = max(obs.t - self._slip_t, 0.0)
        theta = math.exp(-dt / self.params.feedback_slip_time)
        g, h = 1.0 - theta * theta, (1.0 - theta) ** 2
        predicted = np.array(self.slip) + self._slip_rate * dt
        residual = measured - predicted
        residual[2] = wrap_angle(float(residual[2]))
        estimate = predicted + g * residual
        if dt > 0.0:
            self._slip_rate = self._slip_rate + (h / dt) * residual
        self.slip = (float(estimate[0]), float(estimate[1]), wrap_angle(float(estimate[2])))
        self._slip_t = obs.t

    def estimated_object(self, obs: Observation) -> Pose:
        """The object's pose for the feedback: the commanded formation with the filtered slip
        (the measured pose before there is one)."""
        formation = self.commanded_formation(obs.t)
        if formation is None or self.slip is None:
            return obs.object_pose
        return compose(formation, self.slip)

    def correction_due(self, obs: Observation) -> bool:
        """True when the feedback corrects at ``obs``: the reference still moves (not while the
        cars catch up on its end pose), ``feedback_interval`` has passed since the last, and the
        estimated object is ``feedback_threshold`` off the leg's planned path."""
        p = self.params
        return (
            obs.t < self.motion_end
            and obs.t - self.last_feedback >= p.feedback_interval
            and self.path_error(self.estimated_object(obs)) > p.feedback_threshold
        )

    def path_error(self, object_pose: Pose) -> float:
        """Lateral distance (m) plus heading error (rad) of the object from the leg's planned path."""
        path, _, _ = self._planned_reference_path()
        f = compose(object_pose, self.frame)
        j = self._nearest(path, f)
        _, dy, dth = relative(tuple(path[j]), f)
        return abs(dy) + abs(dth)

    def replan(self, obs: Observation) -> list[CarPath]:
        """Back onto the leg's planned path from where the cars and the object are now (after a
        hold that saw the object move): the slip is measured afresh."""
        self.slip = None
        return self.pursuit(obs, obs.t)

    def pursuit(self, obs: Observation, t0: float) -> list[CarPath]:
        """Feedback references from ``t0``, made at ``obs.t`` (the last feedback from then on):
        the formation follows the planned path, corrected for the object's slip relative to the
        formation so that the *object* converges to its planned path. A new reference continues
        the current one (from where it has the formation now, not from where the cars are
        measured: replanning from the cars every interval would add their tracking lag and the
        measurement noise to the path each time, and where the plan turns at the curvature limit
        none of that can be steered back); the slip is the object's filtered pose in that
        commanded formation, so it also holds the cars' tracking errors. The first reference of a
        leg starts from the cars. Steering law on the reference point's path: curvature =
        planned curvature - 2 e_y / L^2 - 2 e_theta / L (lateral and heading error e_y,
        e_theta; L the lookahead), damping ratio 0.7 about the path."""
        self.last_feedback = obs.t
        p = self.params
        commanded = self.commanded_formation(obs.t)
        if commanded is None or self.slip is None:
            cars = np.asarray(obs.car_poses, dtype=float).reshape(self.n_cars, 3)
            formation = formation_object_pose(self.leg.contacts, cars, self.car)
            slip = relative(formation, obs.object_pose)
        else:
            formation, slip = commanded, self.slip
        path, vxs, kappas = self._planned_reference_path(slip)
        frame = self.frame
        r_min = self.r_min
        kappa_max = p.feedback_curvature_factor / (r_min if r_min > 0 else 0.1)
        lookahead = p.feedback_lookahead
        ref_in_obj = frame
        to_obj = inverse(frame)
        f = compose(formation, ref_in_obj)
        j = self.progress = self._nearest(path, f)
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
        return self._car_paths(np.array(times), np.array(objects), twists, slip)

    def _planned_reference_path(
        self, slip: Pose = (0.0, 0.0, 0.0)
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The path the formation's reference point must follow for the object, slipped by
        ``slip`` (its pose in the frame the cars' contacts imply), to follow the leg's planned
        path, every ~1 cm: poses (M, 3), the object's body speed vx (M,) and the path's
        curvature (M,) 1/m at each; the speed is the formation frame's forward speed (the body
        speed vx on the rear face)."""
        pts: list[Pose] = []
        vxs: list[float] = []
        kappas: list[float] = []
        frame = self.frame
        ref = compose(inverse(slip), frame)
        for seg in self.leg.segments:
            n = max(2, math.ceil(seg.length / 0.01))
            v = formation_speed(seg.twist, frame)
            kappa = seg.twist[2] / v if abs(v) > 1e-9 else 0.0
            for j in range(n):
                o = integrate_twist(seg.start_pose, seg.twist, seg.duration * j / n)
                pts.append(compose(o, ref))
                vxs.append(v)
                kappas.append(kappa)
        pts.append(compose(self.leg.segments[-1].end_pose, ref))
        vxs.append(vxs[-1])
        kappas.append(kappas[-1])
        return np.array(pts), np.array(vxs), np.array(kappas)

    def _nearest(self, path: FloatArray, f: Pose) -> int:
        """Index of the point of ``path`` (M, 3) nearest to ``f`` within a window around the
        progress so far (a path that passes near itself must not make progress jump)."""
        lo = max(0, self.progress - 100)
        hi = min(len(path), self.progress + 600)
        d = np.hypot(path[lo:hi, 0] - f[0], path[lo:hi, 1] - f[1])
        return lo + int(np.argmin(d))

    def _object_twist(self, twist_f: tuple[float, float, float]) -> tuple[float, float, float]:
        """Object body twist whose formation frame (``(x_axle, 0, 0)`` on the rear face) moves
        with body twist ``twist_f = (v, 0, w)``."""
        v, _, w = twist_f
        fx, fy, fth = self.frame
        # the object's centre seen from the formation frame, and its velocity there
        px, py, _ = inverse((fx, fy, fth))
        ux, uy = v - w * py, w * px
        c, s = math.cos(fth), math.sin(fth)
        return (c * ux - s * uy, s * ux + c * uy, w)

    # ---------------------------------------------------------------------------------------
    # open loop

    def open_loop(self, t0: float) -> list[CarPath]:
        """Every car rides with the object along the leg's planned segments from ``t0``, braking
        into the leg's end at ``stop_decel`` (the planned path, re-timed: a dead stop from the
        push speed leaves the object coasting on, off the bumpers)."""
        dt = self.params.dt
        taus: list[float] = []
        obj_l: list[Pose] = []
        twists: list[tuple[float, float, float]] = []
        tau0 = 0.0
        for k, seg in enumerate(self.leg.segments):
            n = max(1, math.ceil(seg.duration / dt))
            last = k == len(self.leg.segments) - 1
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
        return self._car_paths(times, np.array(obj_l), scaled)

    # ---------------------------------------------------------------------------------------
    # the cars' references

    def _car_paths(
        self,
        times: FloatArray,
        objects: FloatArray,
        twists: Sequence[Sequence[float]],
        slip: Pose = (0.0, 0.0, 0.0),
    ) -> list[CarPath]:
        """Car references riding with the formation's object poses ``objects`` (K, 3); the
        object itself is expected at ``objects[k] * slip``. The last pose is held for
        ``push_hold`` s more: the cars lag their reference a little while braking (about 1 cm
        measured) and catch up on the held pose before the leg ends. This is the push's current
        reference from now on."""
        hold = self.params.push_hold
        self.motion_end = float(times[-1]) if len(times) else 0.0
        if hold > 0.0 and len(times):
            times = np.append(times, times[-1] + hold)
            objects = np.vstack([objects, np.asarray(objects)[-1:]])
            twists = [*twists, (0.0, 0.0, 0.0)]
        leg = self.leg
        self.times = times
        self.formation = np.asarray(objects, dtype=float)
        self.objects = (
            objects if slip == (0.0, 0.0, 0.0) else np.array([compose(o, slip) for o in objects])
        )
        paths = []
        for c in leg.contacts:
            in_obj = c.car_pose_in_object(self.car)
            poses = np.array([compose(o, in_obj) for o in objects])
            speeds = np.array([car_speed(tw, in_obj) for tw in twists])
            speeds[-2 if hold > 0.0 and len(speeds) > 1 else -1 :] = 0.0
            formation = []
            for other in leg.contacts:
                if other.robot != c.robot:
                    off = relative(other.car_pose_in_object(self.car), in_obj)
                    formation.append((float(other.robot), *off))
            paths.append(CarPath(c.robot, times, poses, speeds, np.array(formation).reshape(-1, 4)))
        return paths
