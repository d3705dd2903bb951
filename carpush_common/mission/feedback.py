"""The feedback law of a push: how a formation's reference is steered back onto the planned path.

:func:`pursue` integrates the formation's reference point along a sampled planned path with a
pure-pursuit law on its lateral and heading errors (curvature = planned curvature
- 2 e_y / L^2 - 2 e_theta / L, L the lookahead: damping ratio 0.7 about the path), clipped at
the leg's curvature bound and braking into the path's end. :func:`push_radius_limits` gives that
bound (the composite contact's stable radius by default), :func:`push_curvatures` what a sent
reference asks of a car and of the formation. Poses are world ``(x m, y m, theta rad)``, twists
in the frame named; pure, no I/O. A leg's push (``carpush_common.mission.push``) calls it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np

from carpush_common.config import Scenario
from carpush_common.geometry import (
    FloatArray,
    Pose,
    compose,
    integrate_twist,
    relative,
)
from carpush_common.planning.mechanics import contacts_face, planned_composite_radius
from carpush_common.planning.plan import Contact, Plan

# the radius the feedback's curvature is clipped at (MissionParams.feedback_stability)
FeedbackStability = Literal["composite", "plan"]

END_ZONE = 0.5  # m of path left: feedback references finish on the end pose's half-plane
STOP_CREEP = 0.02  # m/s, the slowest speed a braking push reference asks for before its end


def path_curvatures(poses: FloatArray, speeds: FloatArray | None = None) -> FloatArray:
    """Curvature dtheta/ds (1/m, positive turning left when driving forwards) at each pose of a
    sampled path (K, 3). ``ds`` is signed by the sign of ``speeds`` (K,) when given, so that a
    car reversing along the path steers with ``atan(wheelbase * curvature)`` as well."""
    n = len(poses)
    if n < 2:
        return np.zeros(n)
    steps = np.hypot(np.diff(poses[:, 0]), np.diff(poses[:, 1]))
    if speeds is not None:
        sign = np.where(np.asarray(speeds, dtype=float)[:-1] < 0.0, -1.0, 1.0)
        steps = steps * sign
    dth = np.diff(np.unwrap(poses[:, 2]))
    k_mid = np.where(np.abs(steps) > 1e-9, dth / np.where(np.abs(steps) > 1e-9, steps, 1.0), 0.0)
    curv = np.empty(n)
    curv[0], curv[-1] = k_mid[0], k_mid[-1]
    curv[1:-1] = 0.5 * (k_mid[1:] + k_mid[:-1])
    return curv


def push_curvatures(
    poses: FloatArray, speeds: FloatArray, car_in_object: Pose, point_in_object: Pose
) -> tuple[FloatArray, FloatArray]:
    """Curvatures (1/m) a push reference asks for: of the car's own rear-axle path ``poses``
    (K, 3) (signed speeds (K,)), and of the path of the formation's point ``point_in_object``
    (the reference point ``(x_axle, 0, 0)`` in the object frame) that rides rigidly with the car
    at ``car_in_object``. Both (K,), from the sampled poses (``path_curvatures``), so they check
    what is sent, whatever law made it."""
    p = np.asarray(poses, dtype=float).reshape(-1, 3)
    offset = relative(car_in_object, point_in_object)
    point = np.array([compose(tuple(q), offset) for q in p]).reshape(-1, 3)
    return path_curvatures(p, speeds), path_curvatures(point, speeds)


def push_radius_limits(
    scenario: Scenario,
    plan: Plan,
    contacts: Sequence[Contact],
    feedback_stability: FeedbackStability = "composite",
) -> tuple[float, float]:
    """The tightest radii (m) a push reference of a leg with ``contacts`` may ask for:
    ``(car, formation)``, the formation's from its reference point (:func:`formation_frame`).

    With ``feedback_stability = "composite"`` (``MissionParams``) the formation's is the composite
    contact's radius of these contacts (``mechanics.planned_composite_radius``: the bound the
    composite planner uses, proved in MuJoCo by benchmarks/bench_composite_push.py) where that is
    tighter than ``plan.r_min_object``, so a feedback push may tighten a turn the paper's per-car
    plan makes at its limit; otherwise, and with ``"plan"``, it is ``plan.r_min_object``. A car's
    own is its stable radius pushing alone (``plan.r_min_car``) where the formation's bound is
    the paper's per-car one; under a composite bound the bumpers push as one contact, so only the
    car's steering limits it (``wheelbase / tan(max_steer)``, eq. 6; the composite radius keeps
    the innermost car at or above it)."""
    car = scenario.robots.car
    steering = car.wheelbase / math.tan(car.max_steer)
    if feedback_stability == "composite":
        face = contacts_face(scenario.object.size, contacts[0].normal)
        tangent = face.tangent
        positions = [
            (c.point[0] - face.middle[0]) * tangent[0] + (c.point[1] - face.middle[1]) * tangent[1]
            for c in contacts
        ]
        r_composite = planned_composite_radius(scenario, face, positions)
        if r_composite < plan.r_min_object:
            return steering, r_composite
    if plan.stability == "per_car":
        return plan.r_min_car, plan.r_min_object
    return steering, plan.r_min_object


def pursue(
    path: FloatArray,
    vxs: FloatArray,
    kappas: FloatArray,
    f: Pose,
    j: int,
    t0: float,
    speed: float,
    kappa_max: float,
    lookahead: float,
    step_dt: float,
    stop_decel: float,
    to_obj: Pose,
    object_twist: Callable[[tuple[float, float, float]], tuple[float, float, float]],
) -> tuple[list[float], list[Pose], list[tuple[float, float, float]]]:
    """The formation's reference point ``f`` (world) driven along ``path`` (M, 3) with planned
    speeds ``vxs`` (M,) and curvatures ``kappas`` (M,) from index ``j`` at time ``t0`` (s),
    ``speed`` (m/s) its typical speed (it bounds the steps): the times (s), object poses
    (``to_obj`` maps the point to the object) and object twists (``object_twist`` of the
    point's body twist), until the end pose's half-plane is crossed near the path's end.
    ``lookahead`` (m) sets the law's gains,
    ``step_dt`` (s) the integration step, ``stop_decel`` (m/s^2) the braking into the end."""
    end = tuple(path[-1])
    times = [t0]
    objects = [compose(f, to_obj)]
    twists: list[tuple[float, float, float]] = []
    total = float(np.sum(np.hypot(np.diff(path[:, 0]), np.diff(path[:, 1]))))
    max_steps = int(3 * total / max(abs(speed) * step_dt, 1e-6)) + 100
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(path[:, 0]), np.diff(path[:, 1])))])
    for _ in range(max_steps):
        lo, hi = j, min(len(path), j + 200)
        j = lo + int(np.argmin(np.hypot(path[lo:hi, 0] - f[0], path[lo:hi, 1] - f[1])))
        # the end pose's half-plane decides the end, once the path is nearly used up (a path
        # may pass behind its own end pose earlier, e.g. in a U-turn)
        near_end = total - arc[j] < END_ZONE
        remaining = -relative(end, f)[0] if near_end else total - arc[j]
        if near_end and remaining <= 1e-4:
            break
        _, e_y, e_th = relative(tuple(path[j]), f)
        kappa = kappas[j] - 2.0 * e_y / lookahead**2 - 2.0 * e_th / lookahead
        kappa = max(-kappa_max, min(kappa_max, kappa))
        # brake into the end (rather than stop dead and let the object coast on)
        v = float(vxs[j])
        v = math.copysign(min(abs(v), max(STOP_CREEP, math.sqrt(2.0 * stop_decel * remaining))), v)
        dt = min(step_dt, remaining / abs(v)) if near_end else step_dt
        twist_f = (v, 0.0, kappa * v)
        twists.append(object_twist(twist_f))
        f = integrate_twist(f, twist_f, dt)
        times.append(times[-1] + max(dt, 1e-3))
        objects.append(compose(f, to_obj))
    return times, objects, twists
