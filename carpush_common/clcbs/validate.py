"""Independent check of a CL-CBS solution: legal motions, starts, goals, bounds and collisions.

Works on bare pose sequences (as read from a solution file, e.g. the reference implementation's):
each step's motion is reconstructed as the constant-curvature arc (or line, or wait) that joins two
consecutive poses, and must be one a car can drive in one step: no sideways slip, curvature at most
``1 / turning_radius``, length at most ``step``, forwards only when reversing is not allowed.
Collisions are then checked on the swept motion of every step (cars against obstacles, the bounds,
and each other, parked cars included), finding any penetration deeper than ``tol`` m.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from carpush_common.clcbs.collision import Footprint, MotionTuple, Obstacles, motion_overlap
from carpush_common.clcbs.config import ClcbsCarConfig, step_cost
from carpush_common.clcbs.model import Instance
from carpush_common.clcbs.static_map import CONTACT_TOLERANCE
from carpush_common.geometry import Pose, relative, wrap_angle


@dataclass(frozen=True)
class Violation:
    """One problem: ``agent`` (name), ``step`` (the motion into pose ``step``; 0 for the start),
    ``kind`` ("start", "goal", "time", "motion", "bounds", "obstacle", "collision", "missing"),
    and a human-readable ``detail``."""

    agent: str
    step: int
    kind: str
    detail: str

    def __str__(self) -> str:
        return f"{self.agent} step {self.step}: {self.kind}: {self.detail}"


def reconstruct_motion(a: Pose, b: Pose) -> tuple[float, float, float]:
    """The arc joining pose ``a`` to ``b``: ``(curvature, signed length, slip)``; ``slip`` (m)
    is how far ``b`` lies off every arc tangent to ``a``'s heading (0 for a drivable step)."""
    dx, dy, dth = relative(a, b)
    chord = math.hypot(dx, dy)
    if chord < 1e-9:
        return (0.0, 0.0, abs(dth))  # a wait, or a turn on the spot (slip = its angle)
    half = 0.5 * dth
    slip = abs(dy * math.cos(half) - dx * math.sin(half))
    forward = dx * math.cos(half) + dy * math.sin(half)
    sign = 1.0 if forward >= 0.0 else -1.0
    length = sign * chord * (half / math.sin(half) if abs(half) > 1e-12 else 1.0)
    kappa = dth / length
    return (kappa, length, slip)


def path_cost(car: ClcbsCarConfig, poses: Sequence[Pose]) -> float:
    """The cost (m) of a pose sequence under ``car``'s penalties (:func:`step_cost`), each step's
    motion reconstructed from its two poses: the same measure for any solver's schedule."""
    total = 0.0
    last = 0
    for a, b in itertools.pairwise(poses):
        kappa, length, _slip = reconstruct_motion(a, b)
        if abs(kappa) < 1e-4:  # straight (its heading change is rounding)
            kappa = 0.0
        c, last = step_cost(car, kappa, length, last)
        total += c
    return total


def _footprint(car: ClcbsCarConfig) -> Footprint:
    return Footprint(car.length_front, car.length_back, car.width)


@dataclass(frozen=True)
class _Tolerances:
    """What the checks allow: ``pose`` (m and rad) at the start, the goal and as slip, ``turn``
    (rad) of heading change beyond what a step's length allows, ``depth`` (m) of penetration."""

    pose: float
    turn: float
    depth: float


def validate_paths(
    instance: Instance,
    car: ClcbsCarConfig,
    paths: Sequence[Sequence[Pose]],
    times: Sequence[Sequence[int]] | None = None,
    *,
    tol: float = 1e-3,
    pose_tol: float = 1e-3,
    rounding: float = 0.0,
    heading_rounding: float = 0.0,
) -> list[Violation]:
    """Every violation of the solution ``paths`` (one pose sequence per instance car, in order).

    ``times``: the steps listed in the file per pose (must be 0, 1, 2, ...); ``pose_tol`` (m and
    rad) is allowed at the start, at the goal and as slip, to absorb the rounding of the files.

    ``rounding`` (m) and ``heading_rounding`` (rad): how far each written coordinate and heading
    may be from the planned one (half a unit in the last written digit; e.g. 5e-4 m and 5e-6 rad
    for 6 significant digits on a 300 m map). Each pose then lies within ``r = sqrt(2) *
    rounding`` of its planned position, so the tolerances grow by what that can cause and no
    more: ``2 r`` on slip, step length, start and goal; ``2 r / turning_radius + 2 *
    heading_rounding`` on the turn of a step (the arc's heading change beyond what its length
    allows); ``2 (r + reach * heading_rounding)`` on penetration depths.
    """
    fp = _footprint(car)
    r_pos = math.sqrt(2.0) * rounding
    tols = _Tolerances(
        pose=pose_tol + 2.0 * r_pos,
        turn=2.0 * r_pos / car.turning_radius + 2.0 * heading_rounding,
        depth=tol + 2.0 * (r_pos + fp.reach * heading_rounding),
    )
    names = instance.names
    out: list[Violation] = []
    if len(paths) != instance.n_agents:
        out.append(
            Violation("-", 0, "missing", f"{len(paths)} paths for {instance.n_agents} agents")
        )
    n = min(len(paths), instance.n_agents)
    motions: list[list[MotionTuple]] = []
    for i in range(n):
        ps = [(float(p[0]), float(p[1]), float(p[2])) for p in paths[i]]
        if not ps:
            out.append(Violation(names[i], 0, "missing", "empty path"))
            motions.append([])
            continue
        if times is not None:
            ts = list(times[i])
            if ts != list(range(len(ts))):
                out.append(
                    Violation(names[i], 0, "time", f"steps must be 0, 1, 2, ...; got {ts[:6]}...")
                )
        ends = ((0, instance.starts[i], "start"), (len(ps) - 1, instance.goals[i], "goal"))
        out.extend(_end_violations(names[i], ps, ends, tols))
        ms, bad = _step_motions(names[i], ps, car, tols)
        out.extend(bad)
        motions.append(ms)
    out.extend(_static_violations(instance, car, fp, motions, tols.depth))
    out.extend(_car_collisions(fp, names, paths, motions, tols.depth))
    return out


def _end_violations(
    name: str,
    ps: Sequence[Pose],
    ends: Sequence[tuple[int, Pose, str]],
    tols: _Tolerances,
) -> list[Violation]:
    """Where pose ``ps[k]`` is farther than ``tols.pose`` (m, rad) from the wanted pose, for each
    ``(k, wanted, label)`` of ``ends``."""
    out: list[Violation] = []
    for k, q, label in ends:
        p = ps[k]
        err = math.hypot(p[0] - q[0], p[1] - q[1])
        herr = abs(wrap_angle(p[2] - q[2]))
        if err > tols.pose or herr > tols.pose:
            detail = f"pose {_fmt(p)} is {err:.4f} m / {herr:.4f} rad from {_fmt(q)}"
            out.append(Violation(name, k, label, detail))
    return out


def _step_motions(
    name: str, ps: Sequence[Pose], car: ClcbsCarConfig, tols: _Tolerances
) -> tuple[list[MotionTuple], list[Violation]]:
    """The motion of each step of ``ps`` (its start pose, curvature 1/m, signed length m) and
    the steps that no car can drive in one step."""
    kmax = 1.0 / car.turning_radius
    ms: list[MotionTuple] = []
    out: list[Violation] = []
    for k in range(1, len(ps)):
        kappa, length, slip = reconstruct_motion(ps[k - 1], ps[k])
        problems = []
        if slip > tols.pose:
            problems.append(f"slides {slip:.4f} off any arc")
        if abs(kappa * length) > (kmax * (1.0 + 1e-3) + 1e-4) * abs(length) + tols.turn:
            problems.append(f"radius {1.0 / abs(kappa):.3f} m below {car.turning_radius:.3f} m")
        if abs(length) > car.step * (1.0 + 1e-3) + tols.pose:
            problems.append(f"length {abs(length):.4f} m over one step ({car.step:.4f} m)")
        if length < 0 and not car.allow_reverse:
            problems.append("drives backwards")
        if problems:
            out.append(Violation(name, k, "motion", "; ".join(problems)))
        ms.append((ps[k - 1], kappa, length))
    return ms, out


def _static_violations(
    instance: Instance,
    car: ClcbsCarConfig,
    fp: Footprint,
    motions: Sequence[Sequence[MotionTuple]],
    tol: float,
) -> list[Violation]:
    """Every step's swept footprint against the obstacles and bounds (``tol`` m of depth)."""
    tb = instance.touchable
    box_margin = np.where(tb, -CONTACT_TOLERANCE, 0.0) if tb.shape[0] else None
    static = Obstacles(
        instance.discs, instance.boxes, box_margin, (), instance.bounds, car.bounds_mode
    )
    out: list[Violation] = []
    for i, ms in enumerate(motions):
        for k, m in enumerate(ms, start=1):
            hit = motion_overlap(fp, m, static, tol=tol)
            if hit is not None:
                kind = "bounds" if hit.kind == "bounds" else "obstacle"
                out.append(
                    Violation(
                        instance.names[i],
                        k,
                        kind,
                        f"{hit.kind} {hit.index} penetrated {hit.depth:.4f} m at {hit.tau:.2f} of the step",
                    )
                )
    return out


def _car_collisions(
    fp: Footprint,
    names: Sequence[str],
    paths: Sequence[Sequence[Pose]],
    motions: Sequence[Sequence[MotionTuple]],
    tol: float,
) -> list[Violation]:
    """The cars' swept footprints against each other, step by step, parked cars included."""
    n = len(motions)
    horizon = max(1, max((len(m) for m in motions), default=0))
    reach = fp.reach

    def motion_at(i: int, k: int) -> MotionTuple:
        ms = motions[i]
        if k <= len(ms):
            return ms[k - 1]
        last = paths[i][-1]
        return ((float(last[0]), float(last[1]), float(last[2])), 0.0, 0.0)

    present = np.array([bool(paths[i]) for i in range(n)])
    out: list[Violation] = []
    for k in range(1, horizon + 1):
        ms_k = [motion_at(i, k) if present[i] else ((0.0, 0.0, 0.0), 0.0, 0.0) for i in range(n)]
        # two footprints can only meet when their starts are within both lengths and reaches
        xy = np.array([m[0][:2] for m in ms_k]).reshape(-1, 2)
        lens = np.array([abs(m[2]) for m in ms_k])
        d2 = np.sum((xy[:, None, :] - xy[None, :, :]) ** 2, axis=-1)
        lim = lens[:, None] + lens[None, :] + 2.0 * reach
        near = np.triu((d2 <= lim**2) & present[:, None] & present[None, :], k=1)
        for i, j in zip(*np.nonzero(near), strict=True):
            mi, mj = ms_k[int(i)], ms_k[int(j)]
            hit = motion_overlap(
                fp, mi, Obstacles(np.zeros((0, 3)), np.zeros((0, 5)), None, [mj]), tol=tol
            )
            if hit is not None:
                out.append(
                    Violation(
                        names[int(i)],
                        k,
                        "collision",
                        f"with {names[int(j)]}: {hit.depth:.4f} m deep at {hit.tau:.2f} of the step",
                    )
                )
    return out


def _fmt(p: Sequence[float]) -> str:
    return f"({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f})"
