"""Force allocation (paper II-B): contacts and pushing forces that realise one object twist.

For a body twist ``(vx, vy, omega)`` the object needs the limit-surface wrench
``w* = surface.wrench_from_twist(twist)``: by default the exact limit surface of the uniformly
supported footprint (``RectangleLimitSurface``, ``AllocationParams.limit_surface = "rectangle"``),
or the paper's ellipsoid (``LimitSurface``, gradient parallel to the twist, "ellipsoid").
Each car i pushes with its flat bumper centred at lateral position ``s_i`` on a face (inward normal
``n``, tangent ``t`` = ``n`` rotated +90 degrees, middle ``m``) with force ``f_n n + f_t t``:

- friction cone ``|f_t| <= mu_c f_n``, ``0 <= f_n <= max_push_force``;
- ``J F = w*`` exactly (3 equalities);
- eq. 6: the velocity that the twist induces at the car's rear-axle middle has no lateral
  component (within ``kinematic_tolerance`` of its speed) and points forward;
- stability, one of two rules (``stability``): "per_car" (the paper): every car's turning radius
  (its axle's distance from the ICR) is at least the face's stable ``r_min_car``
  (:func:`carpush_common.planning.mechanics.r_min_car` at the face middle); "composite": the ICR lies in the
  stable set of the layout's composite contact (from the outermost bumper edge to the other,
  :func:`carpush_common.planning.mechanics.composite_intervals`), and every car's turning radius is at least
  its steering limit ``L / tan(max_steer)``;
- whole bumpers on the face (``corner_margin`` from the corners), neighbouring cars at least
  ``max(bumper_width, chassis_width) + min_gap`` apart (bumper middles), so their bodies do not
  overlap.

Objective: ``weight_l1 * sum_i (f_n + |f_t|) + weight_linf * max_i f_n``, solved as an LP (with a
tiny Hessian ``regularisation``) by proxsuite's dense ProxQP, one solver object per team size,
warm-started.

Contact enumeration. Candidate bumper middles lie on a grid symmetric about each face's middle,
``{0, +-grid_step, +-2 grid_step, ...}`` within ``+-max_offset`` plus ``+-max_offset`` itself. All
cars of a layout share one face: on a box, cars on two different faces can never all move along
their headings and forward under one rigid twist (the ICR would sit where two perpendicular axle
lines cross, and one car would drive backwards; opposite faces need opposite velocities). Only faces
that pass eq. 6 for the twist are enumerated, and on a face eq. 6's lateral part does not depend on
the position. Per face, the layouts (sorted, non-overlapping index tuples) are built once per
scenario. For each layout the continuous optimum is known in closed form, which ranks all layouts
at numpy speed; proxsuite then solves the LP of the best layout (and of the ``preferred`` one) for
the forces. Closed form: with ``F_n = F . n``, ``F_t = F . t`` (``F = (fx, fy)`` of ``w*``) and
``M' = m x F - m*`` the needed ``sum_i s_i f_n,i``, the L1 part is ``F_n + |F_t|`` for every layout
(tangential forces proportional to the normal ones), and the smallest possible ``max_i f_n,i`` is
``q F_n`` with ``q`` the smallest largest share of a distribution over the ``s_i`` whose mean is
``s* = M' / F_n`` (piecewise linear in the sorted positions). Ties are broken by the widest
spread, which keeps the most moment authority.

Layout persistence: ``allocate(..., preferred=contacts)`` keeps the preferred layout when it is
feasible for the new twist and its cost is within ``keep_tolerance`` (relative) of the optimum;
:func:`allocate_segments` passes each segment's contacts on to the next.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from proxsuite import proxqp

from carpush_common.config import (
    STABILITY_MODES,
    AllocationParams,
    ObjectSpec,
    RobotsSpec,
    Scenario,
    StabilityMode,
)
from carpush_common.errors import AllocationError
from carpush_common.geometry import FloatArray
from carpush_common.planning.mechanics import (
    Face,
    FaceIntervals,
    composite_intervals,
    limit_surface,
    max_lateral_offset,
    object_faces,
    r_min_car,
)
from carpush_common.planning.plan import Contact, Segment

_EPS = 1e-9
_INF = 1e20

BINDINGS = ("kinematics", "friction_cone", "contact_space", "car_radius", "force_limit", "solver")


@dataclass(frozen=True)
class Allocation:
    """The result for one twist.

    ``wrench``: the limit-surface wrench (N, N, N m), object frame about the centre.
    ``contacts``: one per car, robot ids 0..N-1 in order of lateral position along ``face``'s
    tangent (on the rear face: ascending body y). ``objective``: the weighted L1 + L-infinity cost
    (N). ``candidates``: contact layouts evaluated; ``qp_solves``: proxsuite solves.
    """

    wrench: tuple[float, float, float]
    contacts: tuple[Contact, ...]
    face: str
    objective: float
    candidates: int
    qp_solves: int


@dataclass
class _FaceSlots:
    face: Face
    positions: FloatArray  # (P,) grid of bumper middles, ascending
    layouts: NDArray[np.intp]  # (M, N) indices into positions, ascending within a row
    r_min_car: float
    max_offset: float
    # composite-contact stable sets of the spans from bumper i's outer edge to bumper j's, for
    # every pair of positions, flat index i * P + j (None when the face has no slots)
    spans: FaceIntervals | None = None


class _Context:
    """Per (object, team, params): surface, faces, grids, layouts and a reusable solver."""

    def __init__(self, obj: ObjectSpec, team: RobotsSpec, params: AllocationParams) -> None:
        self.obj = obj
        self.team = team
        self.params = params
        self.surface = limit_surface(obj, params.limit_surface)
        car = team.car
        self.spacing = max(car.bumper_width, car.chassis_width) + params.min_gap
        self.faces: list[_FaceSlots] = []
        for face in object_faces(obj.size):
            self.faces.append(self._slots(face))
        self._solver: proxqp.dense.QP | None = None
        n = team.count
        self.nvar = 3 * n + 1
        self.H = params.regularisation * np.eye(self.nvar)
        self.g = np.concatenate(
            [
                np.full(n, params.weight_l1),
                np.zeros(n),
                np.full(n, params.weight_l1),
                np.array([params.weight_linf]),
            ]
        )
        self.C, self.lo, self.hi = self._inequalities()

    def _slots(self, face: Face) -> _FaceSlots:
        car = self.team.car
        n = self.team.count
        if face.length + _EPS < car.bumper_width + 2.0 * self.params.corner_margin:
            empty = np.zeros((0, n), dtype=np.intp)
            return _FaceSlots(face, np.zeros(0), empty, math.inf, -1.0, None)
        off = round(
            max_lateral_offset(face.length, car.bumper_width, self.params.corner_margin), 12
        )
        step = self.params.grid_step
        k = math.floor(off / step + 1e-9)
        grid = set(np.round(np.arange(-k, k + 1) * step, 12).tolist()) | {-off, off}
        positions = np.array(sorted(grid), dtype=float)
        layouts = _layouts(positions, n, self.spacing)
        r_car = r_min_car(
            self.obj.size,
            face,
            0.0,
            car.bumper_width,
            self.team.mu_contact,
            car.bumper_front,
            car.min_turning_radius,
        )
        first, last = np.meshgrid(positions, positions, indexing="ij")
        spans = composite_intervals(
            self.obj.size,
            face,
            first.ravel() - car.bumper_width / 2.0,
            np.maximum(first, last).ravel() + car.bumper_width / 2.0,  # i > j: never used
            self.team.mu_contact,
            -car.bumper_front,
        )
        return _FaceSlots(face, positions, layouts, r_car, off, spans)

    def _inequalities(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        n = self.team.count
        mu = self.team.mu_contact
        rows = 6 * n
        C = np.zeros((rows, self.nvar))
        lo = np.full(rows, -_INF)
        hi = np.full(rows, _INF)
        r = 0
        for i in range(n):
            fn, ft, u, s = i, n + i, 2 * n + i, 3 * n
            C[r, fn] = 1.0
            lo[r], hi[r] = 0.0, self.team.max_push_force
            C[r + 1, ft], C[r + 1, fn], hi[r + 1] = 1.0, -mu, 0.0  # f_t <= mu f_n
            C[r + 2, ft], C[r + 2, fn], lo[r + 2] = 1.0, mu, 0.0  # f_t >= -mu f_n
            C[r + 3, u], C[r + 3, ft], lo[r + 3] = 1.0, -1.0, 0.0  # u >= f_t
            C[r + 4, u], C[r + 4, ft], lo[r + 4] = 1.0, 1.0, 0.0  # u >= -f_t
            C[r + 5, s], C[r + 5, fn], lo[r + 5] = 1.0, -1.0, 0.0  # s >= f_n
            r += 6
        return C, lo, hi

    def jacobian(self, face: Face, positions: FloatArray) -> FloatArray:
        """``J`` (3, 3N+1): wrench of the variables (f_n, f_t, u, s) for cars at ``positions``."""
        n = self.team.count
        J = np.zeros((3, self.nvar))
        nx, ny = face.normal
        tx, ty = face.tangent
        for i, s in enumerate(positions):
            px, py = face.point(float(s))
            J[:, i] = (nx, ny, px * ny - py * nx)
            J[:, n + i] = (tx, ty, px * ty - py * tx)
        return J

    def solve(self, J: FloatArray, wrench: FloatArray) -> FloatArray | None:
        """LP solution ``x`` (3N+1,) or None when proxsuite finds no solution.

        Warm-starts from the previous solve; a failed warm start (e.g. after an infeasible
        problem) is retried once from a fresh solver.
        """
        x = self._solve(J, wrench)
        if x is None and self._solver is not None:
            self._solver = None
            x = self._solve(J, wrench)
        return x

    def _solve(self, J: FloatArray, wrench: FloatArray) -> FloatArray | None:
        qp = self._solver
        if qp is None:
            qp = proxqp.dense.QP(self.nvar, 3, self.C.shape[0])
            qp.settings.eps_abs = 1e-10
            qp.settings.eps_rel = 0.0
            qp.settings.max_iter = 500
            qp.init(self.H, self.g, J, wrench, self.C, self.lo, self.hi)
            qp.solve()
            # Warm starting before a first solve crashes proxsuite 0.8, so switch after it.
            qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            self._solver = qp
        else:
            qp.update(A=J, b=wrench)
            qp.solve()
        if qp.results.info.status != proxqp.QPSolverOutput.PROXQP_SOLVED:
            return None
        return np.array(qp.results.x, dtype=float)


def _layouts(positions: FloatArray, n: int, spacing: float) -> NDArray[np.intp]:
    """All ascending index n-tuples into ``positions`` whose neighbours are >= ``spacing`` apart."""
    p = len(positions)
    rows = np.arange(p, dtype=np.intp)[:, None]
    for _ in range(n - 1):
        last = positions[rows[:, -1]]
        ok = positions[None, :] >= last[:, None] + spacing - 1e-9  # (rows, p)
        r_idx, nxt = np.nonzero(ok)
        rows = np.concatenate([rows[r_idx], nxt[:, None].astype(np.intp)], axis=1)
    return rows.reshape(-1, n)


@functools.lru_cache(maxsize=16)
def _context(obj: ObjectSpec, team: RobotsSpec, params: AllocationParams) -> _Context:
    return _Context(obj, team, params)


def _axle_velocity(twist: FloatArray, face: Face, s: FloatArray, bumper_front: float) -> FloatArray:
    """Object-frame velocity (k, 2) of the rear-axle middles of cars at positions ``s`` (k,)."""
    n = np.array(face.normal)
    t = np.array(face.tangent)
    a = np.array(face.middle)[None, :] + s[:, None] * t[None, :] - bumper_front * n[None, :]
    vx, vy, w = twist
    return np.stack([vx - w * a[:, 1], vy + w * a[:, 0]], axis=1)


@dataclass(frozen=True)
class _FaceCosts:
    """Closed-form costs (M,) of every layout of one face for one twist (inf: infeasible), and
    which constraint stopped them (for the error message)."""

    cost: FloatArray
    any_forward: bool
    any_stable: bool
    any_moment: bool
    best_share: float  # N, the smallest largest normal force among layouts that reach the moment
    candidates: int  # layouts that pass kinematics and stability


def _face_costs(
    ctx: _Context,
    tw: FloatArray,
    wrench: FloatArray,
    slots: _FaceSlots,
    f_n: float,
    f_t: float,
    mode: str,
    p: AllocationParams,
    room: tuple[float, float] = (0.0, 0.0),
) -> _FaceCosts:
    car = ctx.team.car
    m = len(slots.layouts)
    cost = np.full(m, math.inf)
    vel = _axle_velocity(tw, slots.face, slots.positions, car.bumper_front)
    forward = vel @ np.array(slots.face.normal) > 0.0
    fw_layouts = np.all(forward[slots.layouts], axis=1)
    ok = fw_layouts & _stable_layouts(ctx, slots, tw, vel, mode)
    if room != (0.0, 0.0):
        # every bumper middle stays on the face when the bumpers slide by room[0] towards -y
        # (face frame) or room[1] towards +y
        half = slots.face.length / 2.0 + 1e-9
        first = slots.positions[slots.layouts[:, 0]]
        last = slots.positions[slots.layouts[:, -1]]
        ok &= (first - room[0] >= -half) & (last + room[1] <= half)
    if not np.any(ok):
        return _FaceCosts(cost, bool(np.any(fw_layouts)), False, False, math.inf, 0)
    s = slots.positions[slots.layouts[ok]]
    m_face = slots.face.middle
    moment = m_face[0] * wrench[1] - m_face[1] * wrench[0] - wrench[2]
    share, reach = _min_share(s, moment / f_n)
    if not np.any(reach):
        return _FaceCosts(cost, True, True, False, math.inf, len(s))
    fits = reach & (share * f_n <= ctx.team.max_push_force * (1 + 1e-9))
    layout_cost = p.weight_l1 * (f_n + abs(f_t)) + p.weight_linf * share * f_n
    rows = np.nonzero(ok)[0]
    cost[rows[fits]] = layout_cost[fits]
    return _FaceCosts(cost, True, True, True, float(np.min(share[reach])) * f_n, len(s))


def _icr_lateral(tw: FloatArray, face: Face) -> float:
    """Lateral position (m, face frame) of the rotation centre of twist ``tw`` (omega != 0)."""
    vx, vy, w = (float(v) for v in tw)
    icr = np.array([-vy / w, vx / w]) - np.array(face.middle)
    return float(icr @ np.array(face.tangent))


def _stable_layouts(
    ctx: _Context, slots: _FaceSlots, tw: FloatArray, vel: FloatArray, mode: str
) -> NDArray[np.bool_]:
    """(M,) bool: the layouts of ``slots`` that push twist ``tw`` stably under ``mode``;
    ``vel`` (P, 2) are the rear-axle velocities of cars at every grid position."""
    m = len(slots.layouts)
    if abs(tw[2]) <= _EPS:
        return np.ones(m, dtype=bool)
    radius = np.hypot(vel[:, 0], vel[:, 1]) / abs(tw[2])
    if mode == "per_car":
        return np.asarray(np.all((radius >= slots.r_min_car - 1e-9)[slots.layouts], axis=1))
    drivable = np.all((radius >= ctx.team.car.min_turning_radius - 1e-9)[slots.layouts], axis=1)
    if slots.spans is None:
        return np.zeros(m, dtype=bool)
    n_pos = len(slots.positions)
    pair = slots.layouts[:, 0] * n_pos + slots.layouts[:, -1]
    stable = slots.spans.contains(_icr_lateral(tw, slots.face))
    return np.asarray(drivable & stable[pair])


def _min_share(sorted_s: FloatArray, target: float) -> tuple[FloatArray, NDArray[np.bool_]]:
    """For rows of ascending positions (M, N): the smallest largest share q of a distribution on
    the positions with mean ``target``, and whether any distribution reaches that mean."""
    m, n = sorted_s.shape
    feasible = (sorted_s[:, 0] <= target + 1e-12) & (sorted_s[:, -1] >= target - 1e-12)
    q = np.full(m, 1.0 / n)
    for sign in (1.0, -1.0):
        d = (sign * sorted_s)[:, ::-1] if sign > 0 else (sign * sorted_s)  # descending
        tgt = sign * target
        top = np.cumsum(d, axis=1)  # T_k, k = 1..N
        means = top / np.arange(1, n + 1)
        k = np.sum(means >= tgt - 1e-15, axis=1)  # mu_1..mu_k >= target > mu_{k+1}
        need = (k >= 1) & (k < n)
        if np.any(need):
            rows = np.nonzero(need)[0]
            kk = k[rows]
            t_k = top[rows, kk - 1]
            d_next = d[rows, kk]
            denom = t_k - kk * d_next
            q_side = (tgt - d_next) / np.where(denom > 0, denom, 1.0)
            q[rows] = np.maximum(q[rows], q_side)
    return np.clip(q, 1.0 / n, 1.0), feasible


@dataclass(frozen=True)
class _Choice:
    face: _FaceSlots
    positions: FloatArray
    cost: float


def _match_preferred(
    ctx: _Context, preferred: Sequence[Contact]
) -> tuple[_FaceSlots, FloatArray] | None:
    if len(preferred) != ctx.team.count:
        return None
    for slots in ctx.faces:
        nrm = np.array(slots.face.normal)
        if all(float(np.dot(c.normal, nrm)) > 1.0 - 1e-9 for c in preferred):
            mid = np.array(slots.face.middle)
            t = np.array(slots.face.tangent)
            s = np.sort([float((np.array(c.point) - mid) @ t) for c in preferred])
            if np.any(np.abs(s) > slots.max_offset + 1e-9):
                return None
            if np.any(np.diff(s) < ctx.spacing - 1e-9):
                return None
            return slots, s
    return None


def allocate(
    twist: Sequence[float],
    scenario: Scenario,
    params: AllocationParams | None = None,
    preferred: Sequence[Contact] | None = None,
    stability: StabilityMode | None = None,
    room: tuple[float, float] = (0.0, 0.0),
) -> Allocation:
    """Contacts and forces that realise the object body ``twist`` (m/s, m/s, rad/s).

    ``params`` defaults to ``scenario.allocation``. ``preferred``: the previous segment's contacts;
    kept when feasible and within ``keep_tolerance`` of the optimal cost. ``stability``: "per_car"
    or "composite" (module docstring), default ``scenario.planner.stability``; pass the mode the
    path was planned with (:class:`~carpush_common.planning.mechanics.FormationRadii`). ``room``: m the
    bumpers must be able to slide towards -y and +y of the face frame (face tangent) with every
    bumper middle still on the face (:func:`allocate_segments` leaves room for the creep). Raises
    :class:`~carpush_common.errors.AllocationError` whose ``binding`` is one of
    "kinematics", "friction_cone", "contact_space", "car_radius", "force_limit" (checked in this
    order) or "solver", and ValueError for a zero or non-finite twist.

    The contact grid, layouts and proxsuite solver are cached per (object, team, params) and the
    solver is reused, so calls for the same scenario must not run concurrently from threads.
    """
    p = scenario.allocation if params is None else params
    mode = scenario.planner.stability if stability is None else stability
    if mode not in STABILITY_MODES:
        raise ValueError(f"stability must be one of {STABILITY_MODES}, got {mode!r}")
    ctx = _context(scenario.object, scenario.robots, p)
    tw = np.asarray(twist, dtype=float)
    wrench = ctx.surface.wrench_from_twist(twist)  # validates the twist
    pushable = _pushable_faces(ctx, _kinematic_faces(ctx, tw, p), wrench)
    ranking = _rank_layouts(ctx, tw, wrench, pushable, mode, p, room)
    _raise_unranked(ctx, ranking, tw, wrench, pushable, mode)
    order = _choices(ctx, ranking, tw, wrench, preferred, p, mode, room)
    solves = 0
    for choice in order:
        J = ctx.jacobian(choice.face.face, choice.positions)
        x = ctx.solve(J, wrench)
        solves += 1
        if x is None or float(np.max(np.abs(J @ x - wrench))) > 1e-7:
            continue
        return _result(ctx, choice, x, wrench, ranking.candidates, solves)
    raise AllocationError(
        "solver",
        f"proxsuite found no solution for the {len(order)} best layouts of twist {tuple(tw)}",
    )


def _kinematic_faces(ctx: _Context, tw: FloatArray, p: AllocationParams) -> list[_FaceSlots]:
    """The faces whose pushing cars all drive along their headings for body twist ``tw``
    (eq. 6 at the face middle: on a face its lateral part does not depend on the position)."""
    car = ctx.team.car
    kinematic: list[_FaceSlots] = []
    for slots in ctx.faces:
        mid_v = _axle_velocity(tw, slots.face, np.zeros(1), car.bumper_front)[0]
        lateral = float(mid_v @ np.array(slots.face.tangent))
        speed = float(np.hypot(*mid_v))
        if abs(lateral) <= p.kinematic_tolerance * max(speed, 1e-12) and speed > 0.0:
            kinematic.append(slots)
    if not kinematic:
        raise AllocationError(
            "kinematics",
            f"no face of the object lets every car drive along its heading for twist {tuple(tw)} "
            "(eq. 6): the ICR must lie on the rear-axle line of the pushing cars",
        )
    return kinematic


def _pushable_faces(
    ctx: _Context, kinematic: Sequence[_FaceSlots], wrench: FloatArray
) -> list[tuple[_FaceSlots, float, float]]:
    """``(slots, f_n, f_t)`` of the faces of ``kinematic`` whose contact can exert the force of
    ``wrench`` (N, N, N m) inside the friction cone; ``f_n``, ``f_t`` (N) its face components."""
    mu = ctx.team.mu_contact
    force = wrench[:2]
    pushable: list[tuple[_FaceSlots, float, float]] = []
    worst_ratio = math.inf
    for slots in kinematic:
        f_n = float(force @ np.array(slots.face.normal))
        f_t = float(force @ np.array(slots.face.tangent))
        ratio = abs(f_t) / f_n if f_n > 0 else math.inf
        worst_ratio = min(worst_ratio, ratio)
        if f_n > 0 and abs(f_t) <= mu * f_n * (1 + 1e-9) + 1e-12:
            pushable.append((slots, f_n, f_t))
    if not pushable:
        raise AllocationError(
            "friction_cone",
            f"the wrench {tuple(np.round(wrench, 4))} needs |f_t| / f_n = {worst_ratio:.3f} on the "
            f"pushed face, more than mu_contact {mu}; turn wider or raise robots.mu_contact",
        )
    return pushable


@dataclass
class _Ranking:
    """The feasible layouts of every pushable face, as ``(costs (K,), spreads (K,) m, slots,
    positions (K, N) m)`` per face, and what the closed-form costs found on the way: for the
    error message when no layout is feasible."""

    ranked: list[tuple[FloatArray, FloatArray, _FaceSlots, FloatArray]] = field(
        default_factory=list
    )
    candidates: int = 0
    any_layout: bool = False
    any_forward: bool = False
    any_radius: bool = False
    any_moment: bool = False
    best_share: float = math.inf


def _rank_layouts(
    ctx: _Context,
    tw: FloatArray,
    wrench: FloatArray,
    pushable: Sequence[tuple[_FaceSlots, float, float]],
    mode: str,
    p: AllocationParams,
    room: tuple[float, float],
) -> _Ranking:
    """The closed-form cost of every layout of the ``pushable`` faces for twist ``tw``."""
    out = _Ranking()
    for slots, f_n, f_t in pushable:
        if len(slots.layouts) == 0:
            continue
        out.any_layout = True
        fc = _face_costs(ctx, tw, wrench, slots, f_n, f_t, mode, p, room)
        out.any_forward |= fc.any_forward
        out.any_radius |= fc.any_stable
        out.any_moment |= fc.any_moment
        out.best_share = min(out.best_share, fc.best_share)
        out.candidates += fc.candidates
        fits = np.isfinite(fc.cost)
        if np.any(fits):
            s = slots.positions[slots.layouts[fits]]
            out.ranked.append((fc.cost[fits], s[:, -1] - s[:, 0], slots, s))
    return out


def _raise_unranked(
    ctx: _Context,
    ranking: _Ranking,
    tw: FloatArray,
    wrench: FloatArray,
    pushable: Sequence[tuple[_FaceSlots, float, float]],
    mode: str,
) -> None:
    """Raise the AllocationError of the first constraint that left no layout, if none is left."""
    team = ctx.team
    car = team.car
    if not ranking.any_layout:
        raise AllocationError(
            "contact_space",
            f"{team.count} bumpers of {car.bumper_width} m, {ctx.spacing:.3f} m apart, do not fit "
            f"on the pushable face of a {ctx.obj.size[:2]} m object; use a longer object or fewer cars",
        )
    if not ranking.any_forward:
        raise AllocationError(
            "kinematics",
            f"for twist {tuple(tw)} some car would have to drive backwards in every contact layout",
        )
    if not ranking.any_radius:
        if mode == "composite":
            raise AllocationError(
                "car_radius",
                f"twist {tuple(tw)} has its rotation centre outside the stable set of every contact "
                "layout's composite contact (or turns a car tighter than it can steer); plan with a "
                "larger radius (r_min_object)",
            )
        r_need = min(sl.r_min_car for sl, _, _ in pushable)
        raise AllocationError(
            "car_radius",
            f"twist {tuple(tw)} turns some car tighter than its stable radius {r_need:.3f} m in every "
            "contact layout; plan with a larger radius (r_min_object)",
        )
    if not ranking.any_moment:
        raise AllocationError(
            "contact_space",
            f"the moment of wrench {tuple(np.round(wrench, 4))} needs a centre of pressure outside "
            "the positions the bumpers can reach",
        )
    if not ranking.ranked:
        raise AllocationError(
            "force_limit",
            f"the best layout needs {ranking.best_share:.3f} N from one car, more than "
            f"max_push_force {team.max_push_force} N; add cars or raise robots.max_push_force",
        )


def _choices(
    ctx: _Context,
    ranking: _Ranking,
    tw: FloatArray,
    wrench: FloatArray,
    preferred: Sequence[Contact] | None,
    p: AllocationParams,
    mode: str,
    room: tuple[float, float],
) -> list[_Choice]:
    """The layouts to solve in turn: ``preferred`` first when it is feasible and within
    ``keep_tolerance`` of the best cost, then the 8 cheapest (ties: the widest spread)."""
    ranked = ranking.ranked
    costs = np.concatenate([r[0] for r in ranked])
    spreads = np.concatenate([r[1] for r in ranked])
    owner = np.concatenate([np.full(len(r[0]), k) for k, r in enumerate(ranked)])
    row = np.concatenate([np.arange(len(r[0])) for r in ranked])
    best_cost = float(costs.min())
    top = np.lexsort((-spreads, np.round(costs, 9)))[:8]
    order: list[_Choice] = []
    if preferred is not None:
        matched = _match_preferred(ctx, preferred)
        if matched is not None:
            pref = _evaluate(ctx, tw, wrench, matched[0], matched[1], p, mode, room)
            if pref is not None and pref <= best_cost * (1.0 + p.keep_tolerance) + 1e-9:
                order.append(_Choice(matched[0], matched[1], pref))
    for j in top:
        face_slots, rows = ranked[owner[j]][2], ranked[owner[j]][3]
        order.append(_Choice(face_slots, rows[row[j]], float(costs[j])))
    return order


def _evaluate(
    ctx: _Context,
    tw: FloatArray,
    wrench: FloatArray,
    slots: _FaceSlots,
    s: FloatArray,
    p: AllocationParams,
    mode: str,
    room: tuple[float, float] = (0.0, 0.0),
) -> float | None:
    """Closed-form cost of cars at positions ``s`` on ``slots``' face, None if infeasible."""
    car = ctx.team.car
    face = slots.face
    vel = _axle_velocity(tw, face, s, car.bumper_front)
    n = np.array(face.normal)
    t = np.array(face.tangent)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    if np.any(np.abs(vel @ t) > p.kinematic_tolerance * np.maximum(speed, 1e-12)):
        return None
    if np.any(vel @ n <= 0.0):
        return None
    if abs(tw[2]) > _EPS:
        radius = speed / abs(tw[2])
        if mode == "per_car" and np.any(radius < slots.r_min_car - 1e-9):
            return None
        if mode == "composite":
            if np.any(radius < car.min_turning_radius - 1e-9):
                return None
            bw = car.bumper_width
            spans = composite_intervals(
                ctx.obj.size,
                face,
                [s[0] - bw / 2],
                [s[-1] + bw / 2],
                ctx.team.mu_contact,
                -car.bumper_front,
            )
            if not spans.contains(_icr_lateral(tw, face))[0]:
                return None
    half = face.length / 2.0 + 1e-9
    if s[0] - room[0] < -half or s[-1] + room[1] > half:
        return None
    f_n = float(wrench[:2] @ n)
    f_t = float(wrench[:2] @ t)
    if f_n <= 0 or abs(f_t) > ctx.team.mu_contact * f_n * (1 + 1e-9) + 1e-12:
        return None
    moment = face.middle[0] * wrench[1] - face.middle[1] * wrench[0] - wrench[2]
    share, reach = _min_share(s[None, :], moment / f_n)
    if not reach[0] or share[0] * f_n > ctx.team.max_push_force * (1 + 1e-9):
        return None
    return float(p.weight_l1 * (f_n + abs(f_t)) + p.weight_linf * share[0] * f_n)


def _result(
    ctx: _Context, choice: _Choice, x: FloatArray, wrench: FloatArray, candidates: int, solves: int
) -> Allocation:
    n = ctx.team.count
    p = ctx.params
    fmax = ctx.team.max_push_force
    mu = ctx.team.mu_contact
    f_n = np.clip(x[:n], 0.0, fmax)
    f_t = np.clip(x[n : 2 * n], -mu * f_n, mu * f_n)
    face = choice.face.face
    contacts = tuple(
        Contact(
            robot=i,
            point=face.point(float(choice.positions[i])),
            normal=face.normal,
            f_normal=float(f_n[i]),
            f_tangent=float(f_t[i]),
        )
        for i in range(n)
    )
    objective = float(p.weight_l1 * (np.sum(f_n) + np.sum(np.abs(f_t))) + p.weight_linf * f_n.max())
    w = (float(wrench[0]), float(wrench[1]), float(wrench[2]))
    return Allocation(w, contacts, face.name, objective, candidates, solves)


def contact_wrench(contacts: Sequence[Contact]) -> tuple[float, float, float]:
    """Total wrench ``J F`` (N, N, N m) of ``contacts``, object frame about the centre."""
    fx = fy = m = 0.0
    for c in contacts:
        nx, ny = c.normal
        tx, ty = -ny, nx
        f = (c.f_normal * nx + c.f_tangent * tx, c.f_normal * ny + c.f_tangent * ty)
        fx += f[0]
        fy += f[1]
        m += c.point[0] * f[1] - c.point[1] * f[0]
    return fx, fy, m


def _run_layout(
    ctx: _Context,
    twists: Sequence[Sequence[float]],
    face: str,
    p: AllocationParams,
    mode: str,
    room: tuple[float, float],
) -> tuple[Contact, ...] | None:
    """One contact layout on ``face`` for every twist of a run of segments, each within
    ``keep_tolerance`` of its own best cost, leaving ``room`` for the creep: the one with the
    least summed relative cost (ties: the widest); None when there is none. Placement only
    (forces zero)."""
    slots = next((sl for sl in ctx.faces if sl.face.name == face), None)
    if slots is None or len(slots.layouts) == 0:
        return None
    mu = ctx.team.mu_contact
    total = np.zeros(len(slots.layouts))
    for twist in twists:
        tw = np.asarray(twist, dtype=float)
        wrench = ctx.surface.wrench_from_twist(twist)
        f_n = float(wrench[:2] @ np.array(slots.face.normal))
        f_t = float(wrench[:2] @ np.array(slots.face.tangent))
        if f_n <= 0 or abs(f_t) > mu * f_n * (1 + 1e-9) + 1e-12:
            return None
        best = float(np.min(_face_costs(ctx, tw, wrench, slots, f_n, f_t, mode, p).cost))
        cost = _face_costs(ctx, tw, wrench, slots, f_n, f_t, mode, p, room).cost
        if not math.isfinite(best):
            return None
        rel = cost / best
        total += np.where(rel <= 1.0 + p.keep_tolerance + 1e-9, rel, math.inf)
    if not np.any(np.isfinite(total)):
        return None
    s = slots.positions[slots.layouts]
    pick = int(np.lexsort((-(s[:, -1] - s[:, 0]), np.round(total, 9)))[0])
    face_obj = slots.face
    return tuple(
        Contact(i, face_obj.point(float(v)), face_obj.normal, 0.0, 0.0)
        for i, v in enumerate(s[pick])
    )


def creep_room(
    segments: Sequence[Segment], scenario: Scenario, params: AllocationParams | None = None
) -> tuple[float, float]:
    """Room (m) the bumpers need towards -y and +y of the face frame for the object's outward
    creep along them over ``segments`` (one run on one face, composite stability): in each turn
    the cars drift towards the turn's centre relative to the object, ``creep`` m per m that the
    formation's reference point travels on the arc; the drifts add up along the run."""
    p = scenario.allocation if params is None else params
    if not segments:
        return (0.0, 0.0)
    face = next(
        f
        for f in _context(scenario.object, scenario.robots, p).faces
        if f.face.name == segments[0].face
    ).face
    drift = lo = hi = 0.0
    speed = scenario.robots.car.push_speed
    for seg in segments:
        if abs(seg.twist[2]) > _EPS:
            side = math.copysign(1.0, _icr_lateral(np.asarray(seg.twist, dtype=float), face))
            drift += side * p.creep * seg.duration * speed
            lo, hi = min(lo, drift), max(hi, drift)
    return (max(0.0, -lo), max(0.0, hi))


def renumber_like(previous: Sequence[Contact], contacts: Sequence[Contact]) -> tuple[Contact, ...]:
    """``contacts`` with their robot ids reassigned so that the cars keep their order, also across
    a change of face: sorted by position along ``previous``'s face tangent, the k-th new contact
    gets the robot of the k-th previous one. Each car then goes round the object's nearer end,
    and no two cars cross (the cheapest repositioning, docs/architecture.md)."""
    if len(previous) != len(contacts) or not previous:
        return tuple(contacts)
    tx, ty = -previous[0].normal[1], previous[0].normal[0]
    old = sorted(previous, key=lambda c: c.point[0] * tx + c.point[1] * ty)
    new = sorted(contacts, key=lambda c: c.point[0] * tx + c.point[1] * ty)
    out = [dataclasses.replace(c, robot=o.robot) for o, c in zip(old, new, strict=True)]
    return tuple(sorted(out, key=lambda c: c.robot))


def allocate_segments(
    segments: Sequence[Segment],
    scenario: Scenario,
    params: AllocationParams | None = None,
    stability: StabilityMode | None = None,
) -> tuple[Segment, ...]:
    """Copies of ``segments`` with ``wrench`` and ``contacts`` filled in, with as few layout
    changes (repositionings) as the costs allow: each run of segments on one face keeps one layout
    when one is within ``keep_tolerance`` of every segment's best; otherwise each segment prefers
    the previous segment's layout. With composite stability the layouts leave room for the
    object's outward creep along the bumpers (:func:`creep_room`), where some layout can. The cars keep their order throughout, also across a change of
    face (:func:`renumber_like`). ``stability`` as for :func:`allocate`. Raises AllocationError
    naming the segment that fails, also when a segment's twist is not pushed from the face the
    planner gave it (``Segment.face``)."""
    p = scenario.allocation if params is None else params
    mode = scenario.planner.stability if stability is None else stability
    ctx = _context(scenario.object, scenario.robots, p)
    out: list[Segment] = []
    previous: tuple[Contact, ...] | None = None
    run_layout: tuple[Contact, ...] | None = None
    room = (0.0, 0.0)
    for i, seg in enumerate(segments):
        if i == 0 or seg.face != segments[i - 1].face:
            j = i
            while j < len(segments) and segments[j].face == seg.face:
                j += 1
            run = segments[i:j]
            try:
                room = creep_room(run, scenario, p) if mode == "composite" else (0.0, 0.0)
                run_layout = _run_layout(ctx, [s.twist for s in run], seg.face, p, mode, room)
                if run_layout is None and room != (0.0, 0.0):
                    room = (0.0, 0.0)
                    run_layout = _run_layout(ctx, [s.twist for s in run], seg.face, p, mode, room)
            except ValueError:
                run_layout = None  # a bad twist: allocate names it below
        preferred = run_layout if run_layout is not None else previous
        own = creep_room([seg], scenario, p) if mode == "composite" else (0.0, 0.0)
        try:
            try:
                a = allocate(
                    seg.twist,
                    scenario,
                    params,
                    preferred=preferred,
                    stability=stability,
                    room=room if run_layout is not None else own,
                )
            except AllocationError:
                # no layout leaves the room: the best one without it
                a = allocate(seg.twist, scenario, params, preferred=preferred, stability=stability)
        except AllocationError as err:
            raise AllocationError(
                err.binding, f"segment {i} ({seg.kind}): {str(err).split(': ', 1)[-1]}"
            ) from err
        if a.face != seg.face:
            raise AllocationError(
                "kinematics",
                f"segment {i} ({seg.kind}): planned from the {seg.face} face, but its twist "
                f"{seg.twist} is pushed from the {a.face} face",
            )
        contacts = a.contacts
        if previous is not None:
            contacts = renumber_like(previous, contacts)
        previous = contacts
        out.append(dataclasses.replace(seg, wrench=a.wrench, contacts=contacts))
    return tuple(out)
