"""The moving side of CL-CBS's low level: the other cars' motions at each step, as obstacles.

:class:`DynamicContext` answers, for one car's search under one high-level node, whether a
motion at step ``k`` keeps clear of every other car's motion of that step and of the constraints
(vectorised over the primitives of one expansion and the samples of each motion, with the exact
swept test only where the sampled bound cannot decide), and from which step a car parked at its
goal stays untouched. At most ``_MAX_STEPS`` steps are cached.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from carpush_common.clcbs.collision import (
    Footprint,
    MotionTuple,
    Obstacles,
    motion_free,
    rect_rect_gap,
)
from carpush_common.clcbs.model import (
    ArrivalConstraint,
    AvoidConstraint,
    Constraint,
    ForbidConstraint,
    TimedPath,
)
from carpush_common.clcbs.static_map import (
    NO_BOXES,
    NO_DISCS,
    StaticMap,
    certify_clear,
    sample_motions,
)
from carpush_common.geometry import FloatArray, Pose
from carpush_common.kinematics import advance, advance_many


class _Step:
    """The moving obstacles of one step: motions, their bounding circles, and their footprints
    (centres, heading cosines and sines ``(S, M)``) at the fractions ``_TAUS``."""

    __slots__ = ("bc", "bs", "bx", "by", "mid_x", "mid_y", "motions", "rad", "v")

    def __init__(self, fp: Footprint, motions: list[MotionTuple], margin: float) -> None:
        self.motions = motions
        starts = np.array([m[0] for m in motions], dtype=float)
        kap = np.array([m[1] for m in motions], dtype=float)
        lens = np.array([m[2] for m in motions], dtype=float)
        mids = advance_many(starts, kap, 0.5 * lens, wrap=False)
        self.mid_x = mids[:, 0]
        self.mid_y = mids[:, 1]
        # the rear axle stays within half the arc length of the arc's middle
        self.rad = 0.5 * np.abs(lens) + fp.reach + margin
        self.v = np.array([abs(m[2]) * fp.speed_factor(m[1]) for m in motions])
        world = sample_motions(starts, kap, lens)  # (M, S, 3)
        c, s = np.cos(world[..., 2]).T, np.sin(world[..., 2]).T
        self.bx = world[..., 0].T + fp.offset * c
        self.by = world[..., 1].T + fp.offset * s
        self.bc, self.bs = c, s


_STEPS: dict[tuple[Footprint, float, tuple[MotionTuple, ...]], _Step] = {}
_MAX_STEPS = 20_000  # cached steps of moving obstacles (a few kB each)


class DynamicContext:
    """Everything that changes with time for one car's search: its constraints, and the timed
    paths of cars planned earlier (moving during their paths, parked afterwards).

    Per step the other cars' motions that the car must keep clear of (the motions of
    :class:`AvoidConstraint` and of ``others``) are checked synchronously: at fraction ``tau`` of
    the step both footprints are where their motions put them at ``tau``. :class:`ForbidConstraint`
    and :class:`ArrivalConstraint` are applied by the planner (:attr:`forbids`,
    :attr:`earliest_arrival`)."""

    def __init__(
        self,
        fp: Footprint,
        constraints: Sequence[Constraint],
        others: Sequence[TimedPath],
        margin: float,
        tol: float,
        spacing: float = 0.25,
    ) -> None:
        self.fp = fp
        self.spacing = spacing
        self.margin = margin
        self.tol = tol
        self.constraints = list(constraints)
        self.others = list(others)
        timed: dict[int, list[MotionTuple]] = {}
        forever: list[tuple[int, MotionTuple]] = []  # (from this step on, a parked car)
        self.forbids: list[tuple[int, tuple[Pose, ...]]] = []
        self.earliest_arrival = 0
        last = 0
        for c in self.constraints:
            if isinstance(c, AvoidConstraint):
                for o, m in enumerate(c.motions):
                    timed.setdefault(c.first + o, []).append(m)
                last = max(last, c.last)
                if c.forever:
                    forever.append((c.last + 1, c.motions[-1]))
            elif isinstance(c, ForbidConstraint):
                if len(c.poses) < 2:
                    raise ValueError("a forbidden sequence needs at least two poses")
                self.forbids.append((c.first, c.poses))
                last = max(last, c.last)
            elif isinstance(c, ArrivalConstraint):
                self.earliest_arrival = max(self.earliest_arrival, c.earliest)
                last = max(last, c.earliest)
        for p in self.others:
            for k in range(1, p.arrival + 1):
                timed.setdefault(k, []).append(p.motion(k))
            forever.append((p.arrival + 1, p.motion(p.arrival + 1)))
            last = max(last, p.arrival)
        self._timed = timed
        self._forever = forever
        self.horizon = last
        self._cache: dict[int, _Step | None] = {}
        self.empty = not timed and not forever

    def _step(self, k: int) -> _Step | None:
        kk = min(k, self.horizon + 1)
        if kk in self._cache:
            return self._cache[kk]
        motions = list(self._timed.get(kk, ()))
        motions += [m for s, m in self._forever if s <= kk]
        entry = None
        if motions:
            # searches under related constraints meet the same steps again: share them
            key = (self.fp, self.margin, tuple(motions))
            entry = _STEPS.get(key)
            if entry is None:
                if len(_STEPS) > _MAX_STEPS:
                    _STEPS.clear()
                entry = _STEPS[key] = _Step(self.fp, motions, self.margin)
        self._cache[kk] = entry
        return entry

    def _decide(
        self,
        entry: _Step,
        sel: np.ndarray,
        cx: FloatArray,
        cy: FloatArray,
        ca: FloatArray,
        sa: FloatArray,
        v: FloatArray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sampled first pass for own footprints ``(n, S)`` (Lipschitz constants ``v`` ``(n,)``)
        against the movers ``sel``: (clear at every sample, certified clear throughout)."""
        g = rect_rect_gap(
            cx[:, :, None],
            cy[:, :, None],
            ca[:, :, None],
            sa[:, :, None],
            entry.bx[None, :, sel],
            entry.by[None, :, sel],
            entry.bc[None, :, sel],
            entry.bs[None, :, sel],
            self.fp.half_length,
            self.fp.half_width,
        )
        if self.margin:
            g = g - self.margin
        return certify_clear(g, v[:, None] + entry.v[sel][None, :])

    def _exact(self, motion: MotionTuple, entry: _Step, sel: np.ndarray) -> bool:
        movers = [entry.motions[i] for i in sel.tolist()]
        obs = Obstacles(NO_DISCS, NO_BOXES, None, movers, None)
        return motion_free(self.fp, motion, obs, self.margin, self.tol, self.spacing)

    def free(self, motion: MotionTuple, k: int) -> bool:
        """True when ``motion`` in step ``k`` keeps clear of every moving obstacle (exact)."""
        entry = self._step(k)
        if entry is None:
            return True
        start, kappa, length = motion
        mid = advance(start, kappa, 0.5 * length, wrap=False) if length else start
        r = 0.5 * abs(length) + self.fp.reach
        near = (entry.mid_x - mid[0]) ** 2 + (entry.mid_y - mid[1]) ** 2 <= (entry.rad + r) ** 2
        if not near.any():
            return True
        sel = np.flatnonzero(near)
        world = sample_motions(
            np.asarray(start, dtype=float), np.array([kappa]), np.array([length])
        )
        ca, sa = np.cos(world[..., 2]), np.sin(world[..., 2])
        off = self.fp.offset
        v = np.array([abs(length) * self.fp.speed_factor(kappa)])
        ok, sure = self._decide(
            entry, sel, world[..., 0] + off * ca, world[..., 1] + off * sa, ca, sa, v
        )
        if not ok[0]:
            return False
        return bool(sure[0]) or self._exact(motion, entry, sel)

    def free_moves(self, pose: Pose, k: int, smap: StaticMap, moves: Sequence[int]) -> list[bool]:
        """:meth:`free` for several of ``smap.moves`` (indices ``moves``) from one ``pose`` in
        step ``k`` at once: a vectorised pass over the moves, the samples and the near obstacles
        decides most; the rest go through the exact test."""
        entry = self._step(k)
        if entry is None or not moves:
            return [True] * len(moves)
        reach = smap.car.step + self.fp.reach
        near = (entry.mid_x - pose[0]) ** 2 + (entry.mid_y - pose[1]) ** 2 <= (
            entry.rad + reach
        ) ** 2
        if not near.any():
            return [True] * len(moves)
        sel = np.flatnonzero(near)
        idx = np.asarray(moves)
        cx, cy, ca, sa = smap.own_samples(pose, idx)
        ok, sure = self._decide(entry, sel, cx, cy, ca, sa, smap.move_v[idx])
        out = []
        for q, i in enumerate(moves):
            if not ok[q]:
                out.append(False)
            elif sure[q]:
                out.append(True)
            else:
                kk, ll = smap.moves[i]
                out.append(self._exact((pose, kk, ll), entry, sel))
        return out

    def goal_ready(self, goal: Pose) -> int | None:
        """First step from which the car may park at ``goal`` for ever (its last motion must
        end at that step or later); None if never."""
        parked = (goal, 0.0, 0.0)
        ready = self.earliest_arrival
        for k in range(1, self.horizon + 1):
            if not self.free(parked, k):
                ready = max(ready, k)
        if not self.free(parked, self.horizon + 1):
            return None
        return ready
