"""Problem and solution data of CL-CBS: instances, timed paths, constraints and results.

Frames and units: world poses ``(x, y, theta)`` in m and rad, counter-clockwise, of each car's
rear-axle middle. Time is counted in steps; one step lasts :attr:`ClcbsCarConfig.dt` seconds.
A path's step ``k`` (1-based) is the motion from ``poses[k-1]`` to ``poses[k]``: ``curvature``
(1/m, signed along the signed length) and ``length`` (m, negative backwards, 0 for a wait). After
its last pose a car stays parked there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from carpush_common.clcbs.collision import MotionTuple
from carpush_common.config import Obstacle
from carpush_common.geometry import FloatArray, Pose


@dataclass(frozen=True)
class Instance:
    """A multi-car path finding problem.

    ``starts``/``goals``: one pose per car; ``names``: one per car; ``bounds``: (xmin, ymin,
    xmax, ymax) m; ``discs`` ``(m, 3)`` (x, y, r) and ``boxes`` ``(k, 5)`` (cx, cy, yaw, hx, hy)
    static obstacles; ``touchable`` ``(k,)``: boxes that a car may touch at the very start and end
    of its path (a pushed object that the bumper rests on).
    """

    starts: tuple[Pose, ...]
    goals: tuple[Pose, ...]
    bounds: tuple[float, float, float, float]
    discs: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    boxes: FloatArray = field(default_factory=lambda: np.zeros((0, 5)))
    touchable: FloatArray = field(default_factory=lambda: np.zeros((0,), dtype=bool))
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if len(self.starts) != len(self.goals):
            raise ValueError("starts and goals differ in length")
        if not self.names:
            object.__setattr__(self, "names", tuple(f"agent{i}" for i in range(len(self.starts))))
        if self.touchable.shape[0] != self.boxes.shape[0]:
            object.__setattr__(self, "touchable", np.zeros(self.boxes.shape[0], dtype=bool))

    @property
    def n_agents(self) -> int:
        return len(self.starts)


def obstacles_to_arrays(obstacles: Sequence[Obstacle]) -> tuple[FloatArray, FloatArray]:
    """Scenario obstacles as CL-CBS discs ``(m, 3)`` and boxes ``(k, 5)``."""
    discs = [(o.center[0], o.center[1], o.radius) for o in obstacles if o.kind == "circle"]
    boxes = [
        (o.center[0], o.center[1], o.yaw, 0.5 * o.size[0], 0.5 * o.size[1])
        for o in obstacles
        if o.kind == "box"
    ]
    return (
        np.array(discs, dtype=float).reshape(-1, 3),
        np.array(boxes, dtype=float).reshape(-1, 5),
    )


@dataclass(frozen=True)
class TimedPath:
    """One car's plan: ``poses`` (T+1 poses, steps 0..T), ``curvatures`` and ``lengths`` (T each,
    the motion of each step), ``cost`` (the search objective, m with penalties)."""

    poses: tuple[Pose, ...]
    curvatures: tuple[float, ...]
    lengths: tuple[float, ...]
    cost: float

    @property
    def arrival(self) -> int:
        """Step at which the car reaches its last pose."""
        return len(self.poses) - 1

    def motion(self, k: int) -> MotionTuple:
        """The motion of step ``k`` >= 1; a wait at the last pose once the path has ended."""
        if k <= self.arrival:
            return (self.poses[k - 1], self.curvatures[k - 1], self.lengths[k - 1])
        return (self.poses[-1], 0.0, 0.0)

    def pose_at(self, k: int) -> Pose:
        return self.poses[min(k, self.arrival)]

    @property
    def travelled(self) -> float:
        """Distance (m) driven, waits excluded."""
        return sum(abs(v) for v in self.lengths)

    def directions(self) -> tuple[int, ...]:
        """Per pose: +1 forward, -1 backward into this pose, 0 wait (0 for the first pose)."""
        return (0, *(int(math.copysign(1, v)) if v != 0.0 else 0 for v in self.lengths))


@dataclass(frozen=True)
class AvoidConstraint:
    """Car ``agent`` must keep its footprint clear of another car's ``motions``, one per step
    from step ``first`` on, at every instant (both motions parametrised by the same fraction of
    the step). With ``forever`` the last motion (a parked car) repeats for every later step."""

    agent: int
    first: int
    motions: tuple[MotionTuple, ...]
    forever: bool = False

    @property
    def last(self) -> int:
        """Last step of ``motions``."""
        return self.first + len(self.motions) - 1


@dataclass(frozen=True)
class ForbidConstraint:
    """Car ``agent`` must not be at exactly ``poses`` at the steps ``first``, ``first + 1``, ...
    (``len(poses)`` >= 2): it may not drive that sequence of motions. After its last pose a car
    counts as parked there, so a path that arrives early at a goal equal to the trailing poses
    also follows them."""

    agent: int
    first: int
    poses: tuple[Pose, ...]

    @property
    def last(self) -> int:
        return self.first + len(self.poses) - 1


@dataclass(frozen=True)
class ArrivalConstraint:
    """Car ``agent`` must not be parked at its goal before step ``earliest``: its last motion
    ends at step ``earliest`` or later."""

    agent: int
    earliest: int


Constraint = AvoidConstraint | ForbidConstraint | ArrivalConstraint
"""One high-level constraint on one car's timed path."""


@dataclass(frozen=True)
class Solution:
    """A solved instance: one path per car, in the instance's order, and statistics.

    ``runtime``: seconds of the search (proofs, heuristic tables, both levels), without the
    final validation, as the reference counts its runtime; ``cpu_time``: the CPU seconds of it.

    ``lower_bound``: the sum over batches of the lowest sum of costs of any open high-level node
    when the batch was solved (a lower bound of the batch's optimum at the low level's
    resolution, were the low level exact); the high level guarantees ``cost <= focal_weight *
    lower_bound`` (the low level's own ``heuristic_weight`` comes on top)."""

    paths: tuple[TimedPath, ...]
    runtime: float
    high_level_expanded: int = 0
    low_level_expanded: int = 0
    lower_bound: float = 0.0
    focal_weight: float = 1.0
    cpu_time: float = 0.0

    @property
    def cost(self) -> float:
        """Sum of the paths' costs (m, with the planner's penalties)."""
        return sum(p.cost for p in self.paths)

    def path_time(self, path: TimedPath, step: float) -> float:
        """Length-equivalent duration (m) as the reference counts it: each step counts as
        ``step`` m, except a shortened analytic step which counts as its own length."""
        total = 0.0
        for v in path.lengths:
            a = abs(v)
            total += a if 0.0 < a < step - 1e-9 else step
        return total

    def makespan(self, step: float) -> float:
        return max((self.path_time(p, step) for p in self.paths), default=0.0)

    def flowtime(self, step: float) -> float:
        return sum(self.path_time(p, step) for p in self.paths)
