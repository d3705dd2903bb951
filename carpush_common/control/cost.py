"""MPPI cost of one car: timed-reference tracking, formation keeping, smoothness, terminal pose.

For a predicted trajectory of T steps (states after each step, see
:mod:`carpush_common.control.dynamics`) the cost is

- per step k: ``w_p |p_k - r_k|^2 + w_h 2 (1 - cos(theta_k - r_theta_k)) + w_v (v_k - r_v_k)^2``
  towards the timed reference ``r`` at ``t + (k + 1) dt``;
- formation: for each other car j with reported pose ``P_j`` and desired pose ``D_j`` of this car
  in j's frame, the same pose terms (weights ``w_fp``, ``w_fh``) towards ``f_jk = P_j D_j r_0^-1 r_k``:
  where j would put this car if the formation moved as the reference does from now on;
- the last step's pose terms count ``1 + terminal_factor`` times (terminal cost);
- smoothness: ``w_sr ((phi_k - phi_{k-1}) / dt)^2 + w_a ((v_k - v_{k-1}) / dt)^2``, from the
  current steering and speed. The steering rate sets the lateral jerk of the car
  (``v^2 dphi/dt / L``), so this is the jerk penalty.

Quadratic pose terms towards several targets add up to one quadratic towards their weighted mean
plus a constant, and MPPI's weights ignore constants, so :func:`build_targets` folds reference and
formation into one target per step and the batched cost is a handful of (K, T) tensor operations.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from carpush_common.control.dynamics import PlanarRollout
from carpush_common.control.params import MppiParams
from carpush_common.control.reference import Reference, ReferenceSample
from carpush_common.geometry import FloatArray, Pose, compose_many, inverse_many


@dataclass(frozen=True)
class CostTargets:
    """Per-step cost coefficients over the horizon, each a (T,) tensor.

    The pose cost at step k is ``pos_weight[k] |p - (cx[k], cy[k])|^2 - hcos[k] cos(theta) -
    hsin[k] sin(theta)`` (+ constant); the speed cost ``speed_weight[k] (v - speed[k])^2``.
    ``ref_poses`` (T, 3) numpy: the reference alone (for logging and tests). ``centre`` (2, T, 1)
    is (cx, cy) and ``weights`` (7, T) the per-step weights of :func:`rollout_cost_planar`'s
    features.
    """

    pos_weight: Tensor
    cx: Tensor
    cy: Tensor
    hcos: Tensor
    hsin: Tensor
    speed_weight: Tensor
    speed: Tensor
    ref_poses: np.ndarray
    centre: Tensor
    weights: Tensor


def build_targets(
    params: MppiParams,
    reference: Reference,
    t: float,
    formation: Mapping[int, Pose],
    other_poses: Mapping[int, Sequence[float]],
    dtype: torch.dtype = torch.float32,
    sample: ReferenceSample | None = None,
) -> CostTargets:
    """Fold the reference at ``t + (k + 1) dt`` (k < T) and the formation targets of the cars in
    both ``formation`` and ``other_poses`` (world poses) into :class:`CostTargets`. ``sample``:
    the reference already sampled at ``t + k dt``, k = 0..T (else it is sampled here)."""
    steps = params.horizon
    if sample is None:
        times: FloatArray = t + params.dt * np.arange(0, steps + 1, dtype=float)
        sample = reference.sample(times)
    ref0 = sample.poses[0]
    ref = sample.poses[1:]
    scale = np.ones(steps)
    scale[-1] += params.terminal_factor

    wp, wh = params.weight_position, params.weight_heading
    wfp, wfh = params.weight_formation_position, params.weight_formation_heading
    sum_x, sum_y = wp * ref[:, 0], wp * ref[:, 1]
    sum_c, sum_s = wh * np.cos(ref[:, 2]), wh * np.sin(ref[:, 2])
    total = wp
    to_now = inverse_many(ref0)
    for j, offset in formation.items():
        pose = other_poses.get(j)
        if pose is None:
            continue
        shift = compose_many(
            compose_many(np.asarray(pose, dtype=float), np.asarray(offset)), to_now
        )
        target = compose_many(shift, ref)
        sum_x = sum_x + wfp * target[:, 0]
        sum_y = sum_y + wfp * target[:, 1]
        sum_c = sum_c + wfh * np.cos(target[:, 2])
        sum_s = sum_s + wfh * np.sin(target[:, 2])
        total += wfp
    if total > 0.0:
        cx, cy = sum_x / total, sum_y / total
    else:
        cx, cy = ref[:, 0], ref[:, 1]
    smooth = 1.0 / (params.dt * params.dt)
    rows = np.stack(
        [
            scale * total,
            cx,
            cy,
            2.0 * scale * sum_c,
            2.0 * scale * sum_s,
            np.full(steps, params.weight_speed),
            sample.speeds[1:],
            # the features' weights: squared x, y, speed errors, speed, steering changes; cos, sin
            scale * total,
            scale * total,
            np.full(steps, params.weight_speed),
            np.full(steps, params.weight_accel * smooth),
            np.full(steps, params.weight_steer_rate * smooth),
            -2.0 * scale * sum_c,
            -2.0 * scale * sum_s,
        ]
    )
    packed = torch.from_numpy(rows.astype(np.float32)).to(dtype)
    pw, tx, ty, hc, hs, sw, sp = packed[:7].unbind(0)
    centre = packed[1:3].unsqueeze(2)
    weights = packed[7:]
    return CostTargets(pw, tx, ty, hc, hs, sw, sp, ref_poses=ref, centre=centre, weights=weights)


def tracking_cost(
    x: Tensor, y: Tensor, theta: Tensor, v: Tensor, targets: CostTargets, step: int | None = None
) -> Tensor:
    """Pose and speed cost summed over the horizon, components (K, T) to (K,); or of one step
    ``step`` with components (K,)."""
    if step is None:
        d2 = (x - targets.cx).square_().add_((y - targets.cy).square_())
        dv = (v - targets.speed).square_()
        return (
            d2 @ targets.pos_weight
            - torch.cos(theta) @ targets.hcos
            - torch.sin(theta) @ targets.hsin
            + dv @ targets.speed_weight
        )
    k = step
    d2 = (x - targets.cx[k]) ** 2 + (y - targets.cy[k]) ** 2
    return (
        targets.pos_weight[k] * d2
        - targets.hcos[k] * torch.cos(theta)
        - targets.hsin[k] * torch.sin(theta)
        + targets.speed_weight[k] * (v - targets.speed[k]) ** 2
    )


def smoothness_cost(v: Tensor, phi: Tensor, v0: Tensor, phi0: Tensor, params: MppiParams) -> Tensor:
    """Steering-rate and acceleration cost (K,) of actual speeds and steering (K, T), starting
    from the current speed ``v0`` and steering ``phi0`` (scalars)."""
    scale = 1.0 / (params.dt * params.dt)
    k = phi.shape[0]
    cost = torch.diff(phi, dim=1, prepend=phi0.reshape(1, 1).expand(k, 1)).square_().sum(dim=1)
    cost.mul_(params.weight_steer_rate * scale)
    if params.weight_accel > 0.0:
        dv = torch.diff(v, dim=1, prepend=v0.reshape(1, 1).expand(k, 1)).square_().sum(dim=1)
        cost.add_(dv, alpha=params.weight_accel * scale)
    return cost


def rollout_cost_planar(rollout: PlanarRollout, targets: CostTargets, params: MppiParams) -> Tensor:
    """Total cost (K,) of a planar rollout over T steps: :func:`tracking_cost` plus
    :func:`smoothness_cost`, as one (7 T,) x (7 T, K) product of per-step weights and features
    (squared x, y and speed errors, squared speed and steering changes, cos and sin of the
    heading)."""
    xy, theta = rollout.xy, rollout.theta
    steps, _, k = xy.shape
    features = torch.empty(7, steps, k, dtype=xy.dtype)
    torch.sub(xy.permute(1, 0, 2), targets.centre, out=features[0:2])
    torch.sub(rollout.speed, targets.speed.unsqueeze(1), out=features[2])
    features[3:5].copy_(rollout.changes)
    features[0:5].square_()
    torch.cos(theta, out=features[5])
    torch.sin(theta, out=features[6])
    return targets.weights.view(-1) @ features.view(7 * steps, k)
