"""Per-car MPPI controller (paper II-C) on pytorch_mppi, with a rollout vectorised over the horizon.

Usage, one controller per car, called every ``params.dt`` seconds::

    torch.set_num_threads(1)  # the caller's job: once per process, before any torch work
    ctl = CarController(car, MppiParams())
    ctl.set_reference(SegmentReference(segment, contact, car), formation_offsets(contacts, car, i))
    speed, steer = ctl.command(pose, t, {j: pose_j})

Several controllers in one process, or one per process on a shared machine, each need a single
torch thread (``torch.set_num_threads(1)``, ``OMP_NUM_THREADS=1``): with torch's default thread
pool they contend for the cores and miss their deadlines.

The stock pytorch_mppi rollout calls the dynamics and running cost once per horizon step; here
:class:`HorizonMPPI` runs the whole update over the horizon at once, with each control and each
state component a contiguous (T, K) plane (:func:`rollout_planar`, :func:`rollout_cost_planar`):
the rate limiter steps only where a sample hits a limit, the cumulative sums are triangular
products, the cost one product of weights and features. That makes K = 1024 samples over T = 30
steps about 2 ms on one core (docs/results.md). ``planar=False`` keeps the previous (K, T)
rollout (:meth:`BicycleModel.rollout_components`, :func:`tracking_cost`,
:func:`smoothness_cost`) inside pytorch_mppi's update, ``stock_rollout=True`` pytorch_mppi's own
per-step loop with the same model and cost, for comparison. ``torch.compile`` does not pay here:
compiling the horizon cost took 34 s and ran 3x slower than eager on one CPU thread (measured).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, cast

import numpy as np
import torch
from pytorch_mppi import MPPI
from torch import Tensor

from carpush_common.config import CarModel
from carpush_common.control.cost import (
    CostTargets,
    build_targets,
    rollout_cost_planar,
    smoothness_cost,
    tracking_cost,
)
from carpush_common.control.dynamics import (
    SPEED,
    STATE_DIM,
    STEER,
    BicycleModel,
    rollout_planar,
)
from carpush_common.control.params import MppiParams
from carpush_common.control.reference import Reference, ReferenceSample
from carpush_common.errors import ControlError
from carpush_common.geometry import Pose

DTYPE = torch.float32

HorizonCost = Callable[[Tensor, Tensor], Tensor]


def interpolation_basis(steps: int, knots: int) -> Tensor | None:
    """Linear interpolation (steps, knots) from ``knots`` evenly spaced support points spanning the
    horizon (the first at step 0, the last at step ``steps - 1``); None for ``knots`` 0 (white)."""
    if knots == 0:
        return None
    if knots < 2 or knots > steps:
        raise ControlError(f"noise_knots must be 0 or 2..{steps}, got {knots}")
    pos = np.linspace(0.0, knots - 1.0, steps)
    basis = np.maximum(0.0, 1.0 - np.abs(pos[:, None] - np.arange(knots)[None, :]))
    return torch.from_numpy(basis.astype(np.float32))


# pytorch_mppi ships no type information: its MPPI is Any to mypy
class HorizonMPPI(MPPI):  # type: ignore[misc]
    """pytorch_mppi's MPPI with four changes.

    - ``horizon_cost(state (nx,), actions (K, T, nu)) -> cost (K,)``, when given, replaces the
      per-step rollout loop with one call over the whole horizon (the sampled states are then not
      kept: ``self.states`` is None).
    - The noise comes from its own seeded ``generator``, so controllers in one process neither
      share nor perturb torch's global random stream.
    - With ``noise_basis`` (T, n) the perturbations are white noise on n knots, linearly
      interpolated over the horizon: smooth control sequences, as in KMPPI.
    - Its control cost ``lambda U^T Sigma^-1 noise`` is scaled by ``control_cost``.
    - ``planar_cost(state (nx,), actions (nu, T, K)) -> cost (K,)``, when given, runs the
      whole update (sampling, bounding, rollout, cost, weighting) on one contiguous (T, K) plane
      per control, the layout the rollout runs fastest in: the same random draws and sums, float
      noise apart (``self.noise`` and ``self.perturbed_action`` are then (nu, T, K); the null-action and
      specific-action samplers are not supported there).
    """

    def __init__(
        self,
        *args: Any,
        generator: torch.Generator,
        horizon_cost: HorizonCost | None = None,
        planar_cost: HorizonCost | None = None,
        noise_basis: Tensor | None = None,
        control_cost: float = 1.0,
        **kwargs: Any,
    ) -> None:
        self._generator = generator
        self.noise_scale = 1.0  # factor on the sampled perturbations (see set_reference)
        self._horizon_cost = horizon_cost
        self._planar_cost = planar_cost
        self._noise_basis = noise_basis
        self._control_cost = control_cost
        super().__init__(*args, **kwargs)

    def _setup_action_cost_fn(self) -> None:
        # pytorch_mppi weights its control cost U^T Sigma^-1 noise by lambda; here by
        # control_cost * lambda, so the softmax temperature and the pull to zero are set apart.
        super()._setup_action_cost_fn()
        inner: Callable[[Tensor], Tensor] = getattr(self, "_compute_action_cost")  # noqa: B009
        factor = self._control_cost
        setattr(self, "_compute_action_cost", lambda noise: factor * inner(noise))  # noqa: B010

    def _sample_noise(self, shape: tuple[int, ...]) -> Tensor:
        basis = self._noise_basis
        if basis is not None and len(shape) == 2 and shape[1] == basis.shape[0]:
            # Smooth perturbations: white noise on knots, linearly interpolated over the horizon
            # (one (K nu, knots) x (knots, T) product; a batched matmul is ten times slower).
            knots = torch.randn(
                shape[0] * self.nu, basis.shape[1], dtype=self.dtype, generator=self._generator
            )
            z = (knots @ basis.T).view(shape[0], self.nu, shape[1]).transpose(1, 2)
        else:
            z = torch.randn(*shape, self.nu, dtype=self.dtype, generator=self._generator)
        if self.noise_scale != 1.0:
            z = z * self.noise_scale
        if self._diagonal_sigma:
            return cast(Tensor, z * self._noise_sigma_sqrt_diag + self.noise_mu)
        return cast(Tensor, z @ self._noise_sigma_chol.T + self.noise_mu)

    def _command(self, state: Tensor) -> Tensor:
        if self._planar_cost is None:
            return cast(Tensor, super()._command(state))
        if self.sample_null_action or self.specific_action_sampler is not None or self.M != 1:
            raise ControlError("planar_cost supports neither action samplers nor M > 1")
        self.state = torch.as_tensor(state).to(dtype=self.dtype, device=self.d)
        nominal_all = cast(Tensor, getattr(self, "U"))  # noqa: B009 (pytorch_mppi is untyped)
        steps, nu = nominal_all.shape
        z = self._sample_planar(steps)
        if self._diagonal_sigma:
            scale = (self._noise_sigma_sqrt_diag * self.noise_scale).tolist()
        else:
            z = torch.einsum("ij,jtk->itk", self._noise_sigma_chol * self.noise_scale, z)
        mu, lo, hi = self.noise_mu.tolist(), self.u_min.tolist(), self.u_max.tolist()
        actions = torch.empty_like(z)
        for n in range(nu):
            zn, nominal = z[n], nominal_all[:, n : n + 1]
            if self._diagonal_sigma:
                zn.mul_(scale[n])
            if mu[n] != 0.0:
                zn.add_(mu[n])
            torch.add(zn, nominal, out=actions[n]).clamp_(lo[n], hi[n])
            torch.sub(actions[n], nominal, out=zn)
        noise = z
        self.perturbed_action, self.noise, self.states = actions, noise, None
        cost = self._planar_cost(self.state, actions)
        if self._control_cost != 0.0:
            inv = self._noise_sigma_inv_diag if self._diagonal_sigma else self.noise_sigma_inv
            weight = nominal_all * (self.lambda_ * self._control_cost)
            weight = weight * inv if self._diagonal_sigma else weight @ inv.T
            cost = cost + weight.T.reshape(-1) @ noise.view(nu * steps, -1)
        self.cost_total = cost
        # pytorch_mppi's weights exp(-(c - min c) / lambda), normalised: a softmax
        omega = self.omega = torch.softmax(cost * (-1.0 / self.lambda_), dim=0)
        self.U = nominal_all + (noise.view(nu * steps, -1) @ omega).view(nu, steps).T
        action = self.U[: self.u_per_command]
        return action[0] if self.u_per_command == 1 else action

    def _sample_planar(self, steps: int) -> Tensor:
        """Unit perturbations (nu, T, K): the draws of :meth:`_sample_noise` for shape (K, T)
        before its scaling, one plane per control."""
        basis = self._noise_basis
        if basis is not None and basis.shape[0] == steps:
            knots = torch.randn(
                self.K * self.nu, basis.shape[1], dtype=self.dtype, generator=self._generator
            )
            # knot j of sample k, control n is knots[k nu + n, j]; per control (knots, K)
            per_control = knots.view(self.K, self.nu, -1).permute(1, 2, 0).contiguous()
            z = torch.empty(self.nu, steps, self.K, dtype=self.dtype)
            for n in range(self.nu):
                torch.mm(basis, per_control[n], out=z[n])
            return z
        z = torch.randn(self.K, steps, self.nu, dtype=self.dtype, generator=self._generator)
        return z.permute(2, 1, 0).contiguous()

    def _compute_rollout_costs(
        self, perturbed_actions: Tensor
    ) -> tuple[Tensor, Tensor | None, Tensor | None]:
        if self._horizon_cost is None:
            return cast(
                "tuple[Tensor, Tensor | None, Tensor | None]",
                super()._compute_rollout_costs(perturbed_actions),
            )
        return self._horizon_cost(self.state, perturbed_actions), None, None


class CarController:
    """MPPI tracking of a timed reference for one car, keeping formation with the other cars.

    ``command`` must be called about every ``params.dt`` seconds on the caller's clock ``t``; the
    nominal control sequence is shifted by the elapsed number of steps. Controls are (speed m/s,
    steering rad) within the car's limits. ``seed`` fixes the sampling noise (deterministic).
    ``stock_rollout`` uses pytorch_mppi's per-step rollout with the same model and cost (slower;
    for benchmarks and checks); ``planar`` False keeps pytorch_mppi's update around the
    horizon-vectorised rollout in (K, T) layout (the previous default; also for benchmarks and
    checks).
    """

    def __init__(
        self,
        car: CarModel,
        params: MppiParams | None = None,
        seed: int = 0,
        stock_rollout: bool = False,
        planar: bool = True,
    ) -> None:
        self.car = car
        self.params = params if params is not None else MppiParams()
        p = self.params
        self.model = BicycleModel(
            car, p.dt, rate_limits=p.model_rate_limits, allow_reverse=p.allow_reverse, dtype=DTYPE
        )
        self._generator = torch.Generator().manual_seed(seed)
        sigma = torch.diag(torch.tensor([p.noise_speed**2, p.noise_steer**2], dtype=DTYPE))
        common: dict[str, Any] = {
            "nx": STATE_DIM,
            "noise_sigma": sigma,
            "num_samples": p.num_samples,
            "horizon": p.horizon,
            "lambda_": p.temperature,
            "u_min": self.model.u_min,
            "u_max": self.model.u_max,
            "U_init": torch.zeros(p.horizon, 2, dtype=DTYPE),
            "generator": self._generator,
            "noise_basis": interpolation_basis(p.horizon, p.noise_knots),
            "control_cost": p.control_cost,
        }
        if stock_rollout:
            self._mppi = HorizonMPPI(
                dynamics=lambda s, u, t: self.model.step(s, u),
                running_cost=self._step_cost,
                terminal_state_cost=self._stock_terminal_cost,
                step_dependent_dynamics=True,
                **common,
            )
        else:
            self._mppi = HorizonMPPI(
                dynamics=self.model.step,
                running_cost=lambda s, u: torch.zeros(s.shape[0], dtype=DTYPE),
                horizon_cost=self._horizon_cost,
                planar_cost=self._planar_cost if planar else None,
                **common,
            )
        self._u_lo = np.array([-car.max_speed if p.allow_reverse else 0.0, -car.max_steer])
        self._u_hi = np.array([car.max_speed, car.max_steer])
        self._reference: Reference | None = None
        self._formation: dict[int, Pose] = {}
        self._targets: CostTargets | None = None
        self._state0 = torch.zeros(STATE_DIM, dtype=DTYPE)
        self._t_last: float | None = None
        self._u_last = np.zeros(2)
        self._actual = np.zeros(2)  # estimated actual (speed, steer) at the last command

    # ---------------------------------------------------------------------------------------
    # configuration

    def set_reference(
        self,
        reference: Reference,
        formation: Mapping[int, Sequence[float]] | None = None,
        noise_scale: float = 1.0,
    ) -> None:
        """Track ``reference`` from now on; ``formation`` maps another car's id to the desired pose
        of this car in that car's rear-axle frame (see :func:`formation_offsets`); empty or None
        for no formation term. ``noise_scale`` scales the sampling noise while this reference is
        tracked (``MppiParams.push_noise_scale`` while pushing). The nominal controls are
        re-seeded on the next command."""
        if not (math.isfinite(noise_scale) and noise_scale > 0.0):
            raise ControlError(f"noise_scale must be a positive number, got {noise_scale}")
        self._mppi.noise_scale = float(noise_scale)
        offsets: dict[int, Pose] = {}
        for j, off in (formation or {}).items():
            o = tuple(float(v) for v in off)
            if len(o) != 3 or not all(math.isfinite(v) for v in o):
                raise ControlError(
                    f"formation[{j}] must be a finite pose (x, y, theta), got {off!r}"
                )
            offsets[int(j)] = (o[0], o[1], o[2])
        self._reference = reference
        self._formation = offsets
        self._t_last = None

    def reset(self) -> None:
        """Forget the nominal controls and the actuator estimate (the car is at rest)."""
        self._t_last = None
        self._u_last = np.zeros(2)
        self._actual = np.zeros(2)

    # ---------------------------------------------------------------------------------------
    # control

    def command(
        self,
        state: Sequence[float],
        t: float,
        other_car_poses: Mapping[int, Sequence[float]] | None = None,
    ) -> tuple[float, float]:
        """The (speed m/s, steering rad) to apply now.

        ``state``: this car's world rear-axle pose (x, y, theta), or (x, y, theta, speed, steer)
        when the actual speed and steering are measured; otherwise they are estimated from the
        previous commands and the car's rate limits. ``t``: time (s) on the reference's clock.
        ``other_car_poses``: latest world poses of the other cars by id (missing or non-finite
        ones are skipped: one NaN would turn every sample's cost, and the command, into NaN).
        With a nonzero ``car.min_speed`` the speed is 0 or at least that (see
        :meth:`BicycleModel.snap_speed`).
        """
        if self._reference is None:
            raise ControlError("command() before set_reference(): no reference to track")
        s = np.asarray(state, dtype=float).reshape(-1)
        if s.shape not in ((3,), (5,)) or not np.all(np.isfinite(s)):
            raise ControlError(f"state must be 3 or 5 finite numbers, got {state!r}")
        if not math.isfinite(t):
            raise ControlError(f"t must be finite, got {t}")
        p = self.params
        sample = self._sample(t)
        if self._t_last is None:
            self._seed_nominal(sample)
        else:
            elapsed = t - self._t_last
            if elapsed < -1e-9:
                raise ControlError(f"time went backwards: t = {t} after {self._t_last}")
            self._shift_nominal(sample, round(elapsed / p.dt))
            limit = np.array([self.car.max_accel, self.car.max_steer_rate]) * max(elapsed, 0.0)
            self._actual = self._actual + np.clip(self._u_last - self._actual, -limit, limit)
        if s.shape == (5,):
            self._actual = s[3:5].copy()
        x0 = np.concatenate([s[:3], self._actual])
        self._state0 = torch.from_numpy(x0.astype(np.float32))
        others = {
            j: pose
            for j, pose in (other_car_poses or {}).items()
            if np.all(np.isfinite(np.asarray(pose, dtype=float)))
        }
        self._targets = build_targets(
            p, self._reference, t, self._formation, others, dtype=DTYPE, sample=sample
        )
        for _ in range(p.iterations):
            self._mppi.command(self._state0, shift_nominal_trajectory=False)
        # float32 limits can round above the float64 ones (0.93 -> 0.9300000072): clip in float64.
        u = np.clip(np.array(self._mppi.U[0].tolist()), self._u_lo, self._u_hi)
        if self.car.min_speed > 0.0:
            u[0] = float(self.model.snap_speed(torch.tensor(u[0])))
        self._t_last = t
        self._u_last = u
        return float(u[0]), float(u[1])

    def nominal_controls(self) -> np.ndarray:
        """The current nominal command sequence (T, 2): (speed, steer) per step from now."""
        return np.asarray(self._mppi.U.detach().numpy(), dtype=float).copy()

    def predicted_trajectory(self) -> np.ndarray:
        """Predicted states (T, 5) under the nominal sequence from the last command's state."""
        states = self.model.rollout(self._state0, self._mppi.U.unsqueeze(0))[0]
        return np.asarray(states.numpy(), dtype=float)

    # ---------------------------------------------------------------------------------------
    # internals

    def _feedforward(self, sample: ReferenceSample) -> Tensor:
        """Reference (speed, steer) (n, 2) of a reference sample: speed and atan(L curvature)."""
        steer = np.clip(
            np.arctan(self.car.wheelbase * sample.curvatures),
            -self.car.max_steer,
            self.car.max_steer,
        )
        ff = np.stack([sample.speeds, steer], axis=-1)
        return self.model.clamp_controls(torch.from_numpy(ff.astype(np.float32)))

    def _sample(self, t: float) -> ReferenceSample:
        """The reference at ``t + k dt``, k = 0..T: what both the nominal controls and the cost
        targets of a command at ``t`` need (sampled once)."""
        if self._reference is None:
            raise ControlError("no reference")
        return self._reference.sample(t + self.params.dt * np.arange(self.params.horizon + 1))

    def _seed_nominal(self, sample: ReferenceSample) -> None:
        horizon = self.params.horizon
        self._mppi.U = self._feedforward(_rows(sample, 0, horizon))

    def _shift_nominal(self, sample: ReferenceSample, steps: int) -> None:
        horizon = self.params.horizon
        if steps <= 0:
            return
        if steps >= horizon:
            self._seed_nominal(sample)
            return
        tail = self._feedforward(_rows(sample, horizon - steps, horizon))
        self._mppi.U = torch.cat([self._mppi.U[steps:], tail], dim=0)

    def _horizon_cost(self, state: Tensor, actions: Tensor) -> Tensor:
        """Cost (K,) of command sequences (K, T, 2), already clamped by pytorch_mppi."""
        targets = self._targets
        if targets is None:
            raise ControlError("no cost targets")
        x, y, theta, v, phi = self.model.rollout_components(state, actions, clamped=True)
        cost = tracking_cost(x, y, theta, v, targets)
        return cost.add_(smoothness_cost(v, phi, state[SPEED], state[STEER], self.params))

    def _planar_cost(self, state: Tensor, actions: Tensor) -> Tensor:
        """Cost (K,) of command sequences (2, T, K), already clamped."""
        targets = self._targets
        if targets is None:
            raise ControlError("no cost targets")
        rollout = rollout_planar(self.model, state, actions, clamped=True)
        return rollout_cost_planar(rollout, targets, self.params)

    def _step_cost(self, state: Tensor, u: Tensor, step: int) -> Tensor:
        targets = self._targets
        if targets is None:
            raise ControlError("no cost targets")
        return tracking_cost(state[:, 0], state[:, 1], state[:, 2], state[:, 3], targets, step)

    def _stock_terminal_cost(self, states: Tensor, actions: Tensor) -> Tensor:
        s = states[0]
        x0 = self._state0
        return smoothness_cost(s[..., SPEED], s[..., STEER], x0[SPEED], x0[STEER], self.params)


def _rows(sample: ReferenceSample, start: int, stop: int) -> ReferenceSample:
    """Samples ``start:stop`` of ``sample``."""
    return ReferenceSample(
        sample.poses[start:stop], sample.speeds[start:stop], sample.curvatures[start:stop]
    )
