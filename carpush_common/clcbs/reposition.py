"""Repositioning the pushing cars between object twists (paper II-C), as a library call.

The cars start with their bumpers on the object and must reach their next contact poses, whose
bumpers touch the object again, without touching each other, the object or the obstacles in
between. The object is a static rectangle; so are the obstacles.

Touching at the ends is handled with standoff poses: a car that starts in contact first backs
straight away by ``standoff`` m, and a car whose goal is a contact pose is planned to the pose
``standoff`` m behind it and then drives straight in. Only those two straight moves may come
closer to the object than the safety margin (they may touch it, within 5 mm); everything else
keeps ``safety_margin`` from the object and obstacles. All moves, the straight ones included, are
part of the conflict-based search, so the cars also avoid each other while backing out and
driving in. A start that presses into the object by more than the 5 mm (a measured contact pose,
a car turned a little on its face) first backs straight off by the least millimetres that bring it
within them (at most 3 cm), one time step of its own before the search's paths.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from carpush_common.clcbs.cbs import solve
from carpush_common.clcbs.config import (
    ClcbsCarConfig,
    ClcbsSearchParams,
    mushr_config,
    mushr_search_params,
)
from carpush_common.clcbs.lowlevel import AgentTask
from carpush_common.clcbs.model import Instance, obstacles_to_arrays
from carpush_common.clcbs.static_map import StaticMap
from carpush_common.config import CarModel, Obstacle
from carpush_common.errors import ClcbsError
from carpush_common.geometry import FloatArray, Pose, wrap_angle

# m: a start pressing into the object beyond the contact tolerance backs off in steps of this,
# at most this far (a measured contact pose is off by millimetres, not centimetres)
BACK_OFF_STEP = 0.001
BACK_OFF_MAX = 0.03


@dataclass(frozen=True)
class CarTimedPath:
    """One car's repositioning path: ``times`` ``(T,)`` s from the start of the manoeuvre,
    ``poses`` ``(T, 3)`` rear-axle poses in the world (m, m, rad), ``direction`` ``(T,)``: +1
    driving forwards into this pose, -1 backwards, 0 waiting (0 for the first pose). Between two
    poses the car follows the constant-curvature arc that joins them at constant speed."""

    times: FloatArray
    poses: FloatArray
    direction: FloatArray

    @property
    def duration(self) -> float:
        return float(self.times[-1])


@dataclass(frozen=True)
class RepositioningPlan:
    """Timed, collision-free paths for every car (in the order given), ``dt`` s per step."""

    paths: tuple[CarTimedPath, ...]
    dt: float
    cost: float
    runtime: float

    @property
    def duration(self) -> float:
        """Time (s) until the last car is back in contact."""
        return max((p.duration for p in self.paths), default=0.0)


def _back(pose: Sequence[float], d: float) -> Pose:
    return (pose[0] - d * math.cos(pose[2]), pose[1] - d * math.sin(pose[2]), wrap_angle(pose[2]))


def plan_repositioning(
    object_pose: Sequence[float],
    object_size: Sequence[float],
    obstacles: Sequence[Obstacle],
    bounds: Sequence[float],
    car_starts: FloatArray | Sequence[Sequence[float]],
    car_goals: FloatArray | Sequence[Sequence[float]],
    car: CarModel | None = None,
    config: ClcbsCarConfig | None = None,
    params: ClcbsSearchParams | None = None,
    time_limit: float = 10.0,
    standoff: float = 0.08,
) -> RepositioningPlan:
    """Plan the cars from their current poses ``car_starts`` ``(N, 3)`` to their next contact
    poses ``car_goals`` ``(N, 3)`` around the object at ``object_pose`` (its centre, world) of
    ``object_size`` (body x, body y[, height]) m, among ``obstacles`` within ``bounds``
    (xmin, ymin, xmax, ymax). A start or goal counts as a contact pose when its footprint is
    within ``safety_margin`` of the object; one pressing into it beyond the contact tolerance
    backs off first (module docstring: every path then starts with one more step, a wait for the
    others). Raises ``ClcbsError`` ("no_solution", also for non-finite inputs, or "time_limit").
    """
    config = config if config is not None else mushr_config(car)
    params = params if params is not None else mushr_search_params(time_limit)
    starts = np.asarray(car_starts, dtype=float).reshape(-1, 3)
    goals = np.asarray(car_goals, dtype=float).reshape(-1, 3)
    if starts.shape != goals.shape:
        raise ClcbsError("no_solution", f"{starts.shape[0]} starts but {goals.shape[0]} goals")
    for what, values in (
        ("car_starts", starts),
        ("car_goals", goals),
        ("object_pose", object_pose),
        ("object_size", object_size),
        ("bounds", bounds),
    ):
        # NaN compares false everywhere: a NaN pose would look collision-free to the search
        if not np.all(np.isfinite(np.asarray(values, dtype=float))):
            raise ClcbsError("no_solution", f"{what} must be finite, got {np.asarray(values)!r}")
    if standoff <= config.safety_margin:
        raise ClcbsError(
            "no_solution",
            f"standoff ({standoff} m) must exceed the safety margin ({config.safety_margin} m)",
        )
    discs, boxes = obstacles_to_arrays(obstacles)
    obj = np.array(
        [
            [
                object_pose[0],
                object_pose[1],
                object_pose[2],
                0.5 * object_size[0],
                0.5 * object_size[1],
            ]
        ]
    )
    all_boxes = np.concatenate([obj, boxes])
    touchable = np.zeros(all_boxes.shape[0], dtype=bool)
    touchable[0] = True
    b = (float(bounds[0]), float(bounds[1]), float(bounds[2]), float(bounds[3]))
    instance = Instance(
        starts=tuple((float(s[0]), float(s[1]), wrap_angle(float(s[2]))) for s in starts),
        goals=tuple((float(g[0]), float(g[1]), wrap_angle(float(g[2]))) for g in goals),
        bounds=b,
        discs=discs,
        boxes=all_boxes,
        touchable=touchable,
        names=tuple(f"car{i}" for i in range(starts.shape[0])),
    )
    smap = StaticMap(config, params, b, discs, all_boxes, touchable)
    # a start pressing into the object deeper than the contact tolerance (a measured pose, a car
    # turned a little on its face) backs straight off first, as little as it takes
    backed = [_backed_off(smap, s) for s in instance.starts]
    if any(d > 0.0 for d, _ in backed):
        instance = dataclasses.replace(instance, starts=tuple(p for _, p in backed))
    tasks = []
    for s, g in zip(instance.starts, instance.goals, strict=True):
        ss = _back(s, standoff) if not smap.pose_free(s) else None
        sg = _back(g, standoff) if not smap.pose_free(g) else None
        tasks.append(AgentTask(s, g, ss, sg))
    t0 = time.monotonic()
    sol = solve(instance, config, params, tasks=tasks, time_limit=time_limit)
    dt = config.dt
    shift = 1 if any(d > 0.0 for d, _ in backed) else 0
    paths = []
    for p, start in zip(sol.paths, starts, strict=True):
        poses = np.array(p.poses, dtype=float)
        direction = np.array(p.directions(), dtype=float)
        if shift:
            # one more step first: the backing off (or a wait, for a car that needs none)
            first = np.array([float(start[0]), float(start[1]), wrap_angle(float(start[2]))])
            moved = not np.allclose(first, poses[0])
            poses = np.vstack([first, poses])
            direction = np.concatenate([[0.0, -1.0 if moved else 0.0], direction[1:]])
        paths.append(
            CarTimedPath(
                times=np.arange(poses.shape[0], dtype=float) * dt,
                poses=poses,
                direction=direction,
            )
        )
    return RepositioningPlan(tuple(paths), dt, sol.cost, time.monotonic() - t0)


def _backed_off(smap: StaticMap, start: Pose) -> tuple[float, Pose]:
    """``(d, pose)``: ``start`` moved ``d`` m straight back, the least multiple of
    :data:`BACK_OFF_STEP` up to :data:`BACK_OFF_MAX` that leaves it within the contact tolerance
    of the object; ``(0, start)`` when it already is, or when backing off does not help (the
    search's start check then says why it refuses)."""
    if smap.pose_free(start, True):
        return 0.0, start
    for k in range(1, round(BACK_OFF_MAX / BACK_OFF_STEP) + 1):
        pose = _back(start, k * BACK_OFF_STEP)
        if smap.pose_free(pose, True):
            return k * BACK_OFF_STEP, pose
    return 0.0, start
