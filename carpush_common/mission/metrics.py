"""Trial metrics like the paper's Table I: signed errors of the object's final pose in the goal
frame, success within a stated tolerance, means with standard errors.

Goal frame: origin at the goal's centre, x along the goal heading, y to its left. For a final
object pose ``p`` and goal ``g``:

- ``along_m``: signed distance along the goal heading (positive: the object went past the goal);
- ``lateral_m``: signed distance across it (positive: left of the goal heading);
- ``heading_rad``: ``wrap(theta_p - theta_g)`` (positive: turned further counter-clockwise);
- ``distance_m``: the unsigned centre distance, ``hypot(along, lateral)``.

The paper's sign convention, as we read it. Table I gives one signed "mean error" per case without
defining it. Its text explains case 2's negative mean by the object sliding *outwards* during the
case's left turn; outwards in a left turn is to the right of the path, i.e. negative lateral
error. Case 3, which ends with a right turn, has a positive mean (outwards of a right turn is to
the left), and case 4, which ends with a left turn, a negative one. So the paper's signed error is
read as ``lateral_m`` (left of the goal heading positive), and its "Std Error" as the standard error
of the mean of that signed error over the trials. carpush reports ``along_m`` and ``heading_rad``
beside it, and the unsigned distance, which is not comparable with the paper's signed means.

Success: a trial succeeds when the mission finished (the coordinator reached "done") AND the
object's final pose lies within ``SuccessTolerance`` of the goal; "mission finished" is reported
on its own. Ground truth only: the final pose scored here must be the simulator's, never the
(noisy, delayed) measurement the fleet controlled with.

Pure: no I/O. Angles in rad, lengths in m.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from carpush_common.geometry import relative, wrap_angle
from carpush_common.params import ParamSet, param


@dataclass(frozen=True)
class SuccessTolerance(ParamSet):
    """A trial succeeds when its mission finished and the object's final centre lies within
    ``position`` (m) of the goal's and its heading within ``heading`` (rad). 5 cm is an eighth of
    the 0.8 m object's half length; 0.1 rad turns its ends by 4 cm."""

    position: float = param(0.05, gt=0.0)
    heading: float = param(0.1, gt=0.0, le=math.pi)


@dataclass(frozen=True)
class GoalError:
    """Error of a final object pose against its goal, in the goal frame (see the module)."""

    along_m: float
    lateral_m: float
    heading_rad: float
    distance_m: float

    def within(self, tolerance: SuccessTolerance) -> bool:
        """True when the centre is within ``tolerance.position`` (m) of the goal and the heading
        within ``tolerance.heading`` (rad)."""
        return self.distance_m <= tolerance.position and abs(self.heading_rad) <= tolerance.heading


def off_goal_reason(error: GoalError, tolerance: SuccessTolerance, where: str = "") -> str:
    """The failure reason of a mission that ended ``error`` off its goal, outside ``tolerance``:
    ``off_goal: 19.5 cm and +0.012 rad from the goal (along ..., lateral ...; tolerance ...)``;
    ``where`` (e.g. "on the simulator's truth") follows "from the goal"."""
    place = f" {where}" if where else ""
    return (
        f"off_goal: {100 * error.distance_m:.1f} cm and {error.heading_rad:+.3f} rad from the "
        f"goal{place} (along {100 * error.along_m:+.1f} cm, lateral {100 * error.lateral_m:+.1f} "
        f"cm; tolerance {100 * tolerance.position:.1f} cm, {tolerance.heading:.3f} rad)"
    )


def goal_error(final_pose: Sequence[float], goal: Sequence[float]) -> GoalError:
    """The :class:`GoalError` of object pose ``final_pose`` (x, y, theta) against ``goal``.

    Raises ValueError for a pose that is not three finite numbers."""
    for name, pose in (("final_pose", final_pose), ("goal", goal)):
        if len(pose) != 3 or not all(math.isfinite(float(v)) for v in pose):
            raise ValueError(f"{name} must be three finite numbers (x, y, theta), got {pose!r}")
    along, lateral, _ = relative(goal, final_pose)
    return GoalError(
        along_m=float(along),
        lateral_m=float(lateral),
        heading_rad=wrap_angle(float(final_pose[2]) - float(goal[2])),
        distance_m=math.hypot(along, lateral),
    )


@dataclass(frozen=True)
class TrialOutcome:
    """One trial's score: ``error`` of the ground-truth final pose, whether the mission
    ``finished`` (state "done"), and ``success`` (finished and within the tolerance)."""

    error: GoalError
    finished: bool
    success: bool


def score_trial(
    final_pose: Sequence[float],
    goal: Sequence[float],
    finished: bool,
    tolerance: SuccessTolerance,
) -> TrialOutcome:
    """Score one trial from its ground-truth final object pose."""
    err = goal_error(final_pose, goal)
    return TrialOutcome(err, bool(finished), bool(finished) and err.within(tolerance))


def longest_run_above(values: Any, threshold: float, dt: float) -> float:
    """Longest time (s) any column of ``values`` ((K, N): K samples ``dt`` s apart, e.g. each
    bumper's gap to its face, m) stayed above ``threshold``."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return 0.0
    above = v.reshape(len(v), -1) > threshold
    best = 0
    for column in above.T:
        run = 0
        for a in column:
            run = run + 1 if a else 0
            best = max(best, run)
    return best * dt


def mean_and_sem(values: Sequence[float]) -> tuple[float | None, float | None]:
    """Mean and standard error of the mean (sample standard deviation / sqrt(n)); the standard
    error is None for one value (one trial says nothing of the spread), both None for none."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return None, None
    sem = float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else None
    return float(v.mean()), sem


@dataclass(frozen=True)
class AccuracySummary:
    """Means and standard errors over trials (m, rad), rates in [0, 1]; None without trials."""

    trials: int
    success_rate: float
    finished_rate: float
    mean_along_m: float | None
    sem_along_m: float | None
    mean_lateral_m: float | None
    sem_lateral_m: float | None
    mean_heading_rad: float | None
    sem_heading_rad: float | None
    mean_distance_m: float | None
    sem_distance_m: float | None
    tolerance: SuccessTolerance

    def to_dict(self) -> dict[str, Any]:
        """The summary fields of result.json (docs/running.md, "`carpush run`: its output and result.json") that come from
        here; the older names (``mean_error_m``, ``std_error_m``, ...) are kept by the caller."""
        return {
            "success_rate": self.success_rate,
            "mission_finished_rate": self.finished_rate,
            "mean_along_error_m": self.mean_along_m,
            "sem_along_error_m": self.sem_along_m,
            "mean_lateral_error_m": self.mean_lateral_m,
            "sem_lateral_error_m": self.sem_lateral_m,
            "mean_heading_error_rad": self.mean_heading_rad,
            "sem_heading_error_rad": self.sem_heading_rad,
            "mean_distance_m": self.mean_distance_m,
            "sem_distance_m": self.sem_distance_m,
            "success_tolerance_m": self.tolerance.position,
            "success_tolerance_rad": self.tolerance.heading,
        }


def summarise(outcomes: Sequence[TrialOutcome], tolerance: SuccessTolerance) -> AccuracySummary:
    """Mean and standard error of every signed error, and the rates, over ``outcomes``."""
    n = len(outcomes)
    along = mean_and_sem([o.error.along_m for o in outcomes])
    lateral = mean_and_sem([o.error.lateral_m for o in outcomes])
    heading = mean_and_sem([o.error.heading_rad for o in outcomes])
    distance = mean_and_sem([o.error.distance_m for o in outcomes])
    return AccuracySummary(
        trials=n,
        success_rate=float(np.mean([o.success for o in outcomes])) if n else 0.0,
        finished_rate=float(np.mean([o.finished for o in outcomes])) if n else 0.0,
        mean_along_m=along[0],
        sem_along_m=along[1],
        mean_lateral_m=lateral[0],
        sem_lateral_m=lateral[1],
        mean_heading_rad=heading[0],
        sem_heading_rad=heading[1],
        mean_distance_m=distance[0],
        sem_distance_m=distance[1],
        tolerance=tolerance,
    )
