"""How the cars get to their contact poses before a leg's push: straight in where every car
stands close behind its contact (:func:`straight_approaches`), else along the repositioning
planner's paths (CL-CBS in the coordinator: it backs cars out of contact and drives them
straight in itself), checked (:func:`repositioning_paths`).

A timed path is ``(times (K,) s, poses (K, 3) world rear-axle (x m, y m, theta rad), signed
speeds (K,) m/s)``; pure, no I/O. The mission (``carpush_common.mission.legs``) numbers the
paths as references, judges when the cars have arrived and fails a phase that takes too long.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np

from carpush_common.errors import CarpushError
from carpush_common.geometry import FloatArray, Pose, relative, wrap_angle
from carpush_common.mission.params import MissionParams
from carpush_common.mission.references import straight_reference

# a repositioning planner: (object pose, starts (N, 3), contact goals (N, 3)) -> per car
# (times (K,) from 0, poses (K, 3) ending at the goal, signed speeds (K,) of the motion from each
# sample to the next); raises CarpushError when it cannot
RepositionFn = Callable[
    [Pose, FloatArray, FloatArray], list[tuple[FloatArray, FloatArray, FloatArray]]
]

TimedPath = tuple[FloatArray, FloatArray, FloatArray]  # times (K,), poses (K, 3), speeds (K,)


def pose_error(a: Pose, b: Pose) -> tuple[float, float]:
    """Distance (m) and absolute heading difference (rad) between poses ``a`` and ``b``."""
    return math.dist(a[:2], b[:2]), abs(wrap_angle(a[2] - b[2]))


def approachable(car: Pose, target: Pose, params: MissionParams) -> bool:
    """True when ``car`` can reach ``target`` by a straight forward approach."""
    p = params
    dx, dy, dth = relative(target, car)
    return (
        -p.approach_distance_max <= dx <= p.position_tolerance
        and abs(dy) <= p.approach_lateral_max
        and abs(dth) <= p.approach_heading_max
    )


def straight_approaches(
    cars: FloatArray, targets: FloatArray, params: MissionParams, t0: float
) -> list[TimedPath] | None:
    """Every car's straight drive from its pose ``cars[i]`` to its contact pose ``targets[i]``
    (both (N, 3)) at ``approach_speed`` from sim time ``t0``; None unless every car is
    :func:`approachable`."""
    n = len(cars)
    if not all(approachable(tuple(cars[i]), tuple(targets[i]), params) for i in range(n)):
        return None
    return [
        straight_reference(tuple(cars[i]), tuple(targets[i]), params.approach_speed, t0, params.dt)
        for i in range(n)
    ]


def repositioning_paths(
    reposition: RepositionFn,
    object_pose: Pose,
    cars: FloatArray,
    targets: FloatArray,
    params: MissionParams,
    t0: float,
) -> Iterator[TimedPath]:
    """The repositioning planner's paths from the cars' poses ``cars`` to their contact poses
    ``targets`` (both (N, 3)) around the object at ``object_pose``, re-timed to start at sim
    time ``t0``, car by car: a path that fails its check raises CarpushError when it is reached
    (the cars before it have theirs by then)."""
    n = len(cars)
    paths = reposition(object_pose, cars.copy(), targets.copy())
    if len(paths) != n:
        raise CarpushError(f"repositioning returned {len(paths)} paths for {n} cars")
    for i in range(n):
        times, poses, speeds = (np.asarray(a, dtype=float) for a in paths[i])
        poses = poses.reshape(-1, 3)
        if len(times) < 1 or len(poses) != len(times) or len(speeds) != len(times):
            raise CarpushError(f"repositioning path {i} has inconsistent shapes")
        end = poses[-1]
        if pose_error(tuple(end), tuple(targets[i]))[0] > params.position_tolerance:
            raise CarpushError(f"repositioning path {i} does not end at its contact pose")
        yield t0 + times - times[0], poses, speeds
