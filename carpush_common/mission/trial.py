"""One trial of a run or a bench, as data: what was seen (:class:`TrialRecord`) and how it scored
(:class:`TrialResult`, one entry of result.json's ``trials``; docs/running.md).

:func:`trial_result` scores a record by :mod:`carpush_common.mission.metrics` on the simulator's
exact object pose at the tick the mission ended (the record holds the exact states; the status
carries the measured pose). Poses are world ``(x m, y m, theta rad)``; times in s. Pure: the
services write the result (``TrialResult.to_dict``) and read it back (``TrialResult.from_dict``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import msgspec
import numpy as np

from carpush_common.config import Scenario
from carpush_common.fleet import messages as msg
from carpush_common.mission import metrics
from carpush_common.mission.metrics import SuccessTolerance


@dataclass
class TrialRecord:
    """What the launcher saw of one trial: ``object_path`` rows (t s, x m, y m, theta rad),
    each car's rear-axle poses (x, y, theta), the planned object path ``(M, 3)`` and the last
    mission status."""

    seed: int
    object_path: list[tuple[float, float, float, float]] = field(default_factory=list)
    car_paths: dict[int, list[tuple[float, float, float]]] = field(default_factory=dict)
    planned_path: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    status: msg.MissionStatus | None = None


class SimStatsSummary(msgspec.Struct, kw_only=True):
    """The simulator's timing over one trial (``messages.SimStats``, as result.json has it)."""

    steps: int
    speed_sim_per_wall: float | None
    missed_commands: int
    on_time_commands: int
    stale_car_steps: int
    latency_p50_ms: float
    latency_p99_ms: float
    overruns: int
    mu_ground: float


class TrialResult(msgspec.Struct, kw_only=True, omit_defaults=True):
    """One trial's outcome. Errors in the goal frame (m, rad; ``metrics.GoalError``): distance,
    signed lateral (left of the goal heading) and longitudinal (past the goal), heading.
    ``reason`` is empty only for a success. ``scored_on``: ``truth`` (the simulator's exact pose)
    or ``measured`` (the mission status's pose, when no exact state was recorded)."""

    seed: int
    success: bool
    reason: str
    final_object_pose: list[float]
    final_error_m: float
    lateral_error_m: float
    heading_error_rad: float
    path_length_m: float
    sim_time_s: float
    wall_time_s: float
    mission_finished: bool
    scored_on: Literal["truth", "measured"]
    measured_final_object_pose: list[float]
    longitudinal_error_m: float
    planned_path_length_m: float
    segments: int
    replans: int
    decode_errors: int
    sim_stats: SimStatsSummary | None = None
    car_starts: list[list[float]] | None = None

    def to_dict(self) -> dict[str, Any]:
        """The result.json entry (fields in declaration order; unset optional ones left out)."""
        out: dict[str, Any] = msgspec.to_builtins(self)
        return out

    @classmethod
    def from_dict(cls, data: Any) -> TrialResult:
        """A result.json entry read back; raises msgspec.ValidationError naming a bad or missing
        field. Entries written before ``mission_finished``, ``scored_on`` and
        ``measured_final_object_pose`` existed read as finished when they succeeded, scored on
        their only pose, the measured one."""
        if isinstance(data, dict) and "mission_finished" not in data and "success" in data:
            data = {
                "mission_finished": data["success"],
                "scored_on": "measured",
                "measured_final_object_pose": data.get("final_object_pose"),
                **data,
            }
        return msgspec.convert(data, cls)


def path_length(poses: np.ndarray | Sequence[Sequence[float]]) -> float:
    """Length (m) of the polyline through the (x, y, ...) rows of ``poses``."""
    p = np.asarray(poses, dtype=float)
    if len(p) < 2:
        return 0.0
    return float(np.sum(np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1]))))


def trial_result(
    scenario: Scenario,
    seed: int,
    st: msg.MissionStatus,
    rec: TrialRecord,
    wall: float,
    stats: msg.SimStats | None,
    tolerance: SuccessTolerance | None = None,
) -> TrialResult:
    """Score the trial of ``seed`` from its record, its final status ``st``, its wall time (s)
    and the simulator's statistics, within ``tolerance`` (default ``SuccessTolerance()``)."""
    tol = SuccessTolerance() if tolerance is None else tolerance
    truth = [p for p in rec.object_path if p[0] <= st.t + 1e-9]
    final = truth[-1][1:] if truth else st.object_pose
    score = metrics.score_trial(final, scenario.object.goal, st.state == "done", tol)
    err = score.error
    driven = np.array([p[1:] for p in rec.object_path]) if rec.object_path else np.zeros((0, 3))
    reason = st.reason
    if not score.success and not reason:
        # the fleet judged "done" on its measured pose; the truth lies outside the tolerance
        reason = (
            metrics.off_goal_reason(err, tol, "on the simulator's truth")
            if st.state == "done"
            else f"not_finished: the mission ended {st.state!r} without a reason"
        )
    summary = None
    if stats is not None:
        summary = SimStatsSummary(
            steps=stats.steps,
            speed_sim_per_wall=stats.sim_s / stats.wall_s if stats.wall_s > 0 else None,
            missed_commands=stats.missed,
            on_time_commands=stats.on_time,
            stale_car_steps=stats.stale_steps,
            latency_p50_ms=stats.latency_p50_ms,
            latency_p99_ms=stats.latency_p99_ms,
            overruns=stats.overruns,
            mu_ground=stats.mu_ground,
        )
    return TrialResult(
        seed=seed,
        success=score.success,
        reason=reason,
        final_object_pose=[float(v) for v in final],
        final_error_m=err.distance_m,
        lateral_error_m=err.lateral_m,
        heading_error_rad=err.heading_rad,
        path_length_m=path_length(driven[:, :2]) if len(driven) else 0.0,
        sim_time_s=st.t,
        wall_time_s=wall,
        mission_finished=score.finished,
        scored_on="truth" if truth else "measured",
        measured_final_object_pose=[float(v) for v in st.object_pose],
        longitudinal_error_m=err.along_m,
        planned_path_length_m=path_length(rec.planned_path),
        segments=st.n_segments,
        replans=st.replans,
        decode_errors=st.decode_errors,
        sim_stats=summary,
    )
