"""A pose sensor: what the fleet measures of the simulated world (noise, latency, rate, dropouts).

The simulator knows the exact poses; a real fleet measures them with motion capture, onboard vision
or a particle filter. :class:`PoseSensor` sits between the two: the simulator feeds it the true
poses of every tracked body (the cars' rear axles and the object's centre) at its own times, and it
answers with what a consumer has at that time:

- samples are taken every ``params.period`` s of sim time, on a fixed grid ``k * period``
  (``rate = 0``: one sample at every query), of the true pose at the sample time (linear
  interpolation between the poses fed in; before the first one the world is taken as at rest);
- each sample gets Gaussian noise (``position_std`` per axis, ``heading_std``), white or, with a
  ``correlation_time``, a first-order Gauss-Markov process of that time constant with the same
  standard deviation;
- each body's sample is lost with probability ``dropout`` (its consumer keeps the last one);
- a sample reaches the consumer ``latency`` s after its sample time: :meth:`PoseSensor.observe` at
  time ``t`` returns, per body, the newest sample taken at or before ``t - latency``.

- faults of a real stream (``SensingParams``: pauses, jumps, swapped identities) are drawn per
  trial at :meth:`PoseSensor.reset` from its seed (a separate stream: the noise of a trial is the
  same with or without them) and listed in :attr:`PoseSensor.events`; the bodies are the cars
  ``0 .. n-2`` and the object last (the simulator's order). A paused body gets no sample (its
  consumer keeps the last one, whose stamp, :meth:`PoseSensor.stamps`, stops advancing).

All times are the simulator's (sim time), so latency holds in lockstep exactly as in real time.
Deterministic for a seed and a sequence of observation times (asking again at the same time gives
the same answer and draws nothing). Pure: no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from carpush_common.config import SensingParams
from carpush_common.errors import CarpushError
from carpush_common.geometry import FloatArray, twist_between, wrap_angles

_HISTORY_MARGIN = 0.2  # s of true poses kept beyond the oldest one a sample may still need


class SensingError(CarpushError):
    """Bad input to the sensor (wrong shape, non-finite pose, time going backwards)."""


@dataclass(frozen=True)
class SensingEvent:
    """One fault of a trial's pose stream: ``kind`` "pause", "jump" or "swap" over the sample
    times [``start``, ``end``) s, of ``bodies``; a jump's ``offset`` (dx, dy) m."""

    kind: str
    start: float
    end: float
    bodies: tuple[int, ...]
    offset: tuple[float, float] = (0.0, 0.0)


PAUSE_GAP = 2.0  # s a body's stream is back between two of its pauses


def draw_events(params: SensingParams, n_bodies: int, seed: int) -> tuple[SensingEvent, ...]:
    """The faults of one trial (see the module docstring), sorted by start; pure in ``seed``."""
    p = params
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xFA17])
    lo, hi = p.events_from, p.events_until
    span = hi - lo
    n_cars = max(n_bodies - 1, 1)
    events: list[SensingEvent] = []

    def starts(rate: float, count: int = 0) -> list[float]:
        out = [float(v) for v in rng.uniform(lo, hi, count)] if span > 0 else [lo] * count
        n = int(rng.poisson(rate * span)) if rate > 0.0 and span > 0 else 0
        return out + [float(v) for v in rng.uniform(lo, hi, n)]

    pauses: list[SensingEvent] = []
    for t0 in starts(p.pause_rate, p.pause_count):
        duration = float(rng.uniform(p.pause_min, p.pause_max))
        if p.pause_target == "all":
            bodies = tuple(range(n_bodies))
        elif p.pause_target == "object":
            bodies = (n_bodies - 1,)
        elif p.pause_target == "car":
            bodies = (int(rng.integers(n_cars)),)
        else:
            bodies = (int(rng.integers(n_bodies)),)
        pauses.append(SensingEvent("pause", t0, t0 + duration, bodies))
    # the motion capture comes back before it pauses again: pauses never overlap, the later one
    # starts PAUSE_GAP s after the earlier ends (two drawn close together, of one body or of
    # two, would otherwise make one blackout of the fleet longer than any measured)
    free_from = -math.inf
    for e in sorted(pauses, key=lambda e: e.start):
        start = max(e.start, free_from)
        end = start + (e.end - e.start)
        free_from = end + PAUSE_GAP
        events.append(SensingEvent("pause", start, end, e.bodies))
    for body in range(n_bodies):
        for t0 in starts(p.jump_rate):
            a = float(rng.uniform(-math.pi, math.pi))
            off = (p.jump_size * math.cos(a), p.jump_size * math.sin(a))
            end = t0 + max(p.jump_duration, p.period, 1e-6)
            events.append(SensingEvent("jump", t0, end, (body,), off))
    if n_bodies >= 3:
        for t0 in starts(p.swap_rate):
            i, j = (int(v) for v in rng.choice(n_bodies - 1, 2, replace=False))
            events.append(SensingEvent("swap", t0, t0 + max(p.swap_duration, 1e-6), (i, j)))
    return tuple(sorted(events, key=lambda e: e.start))


class PoseSensor:
    """Measurements of ``n_bodies`` planar poses ``(x m, y m, theta rad)`` from ground truth.

    Usage: ``s = PoseSensor(params, n); s.reset(seed); measured = s.observe(t, truth)`` with
    ``truth`` ``(n, 3)`` at non-decreasing sim times ``t`` (s); call :meth:`reset` again at the
    start of every trial (the first observation after it defines the world's state before it).
    """

    def __init__(self, params: SensingParams, n_bodies: int, seed: int = 0) -> None:
        if n_bodies < 1:
            raise SensingError(f"need at least one body to measure, got {n_bodies}")
        self.params = params
        self.n = n_bodies
        self.reset(seed)

    def reset(self, seed: int) -> None:
        """Forget every pose and sample; draw the noise from ``seed`` from now on."""
        self._rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5E5])
        self._truth: deque[tuple[float, FloatArray]] = deque()
        self._next_k: int | None = None
        self._last_t = -math.inf
        self._noise = np.zeros((self.n, 3))  # the correlated noise state
        self._noise_t: float | None = None
        self._held: FloatArray | None = None  # (n, 3) the newest delivered sample per body
        self._held_t = np.full(self.n, -math.inf)  # its sample time per body
        self._delivered: list[deque[tuple[float, FloatArray]]] = [
            deque(maxlen=64) for _ in range(self.n)
        ]
        self.samples = 0  # samples taken (each of n bodies)
        self.dropped = 0  # body samples lost
        self.events = draw_events(self.params, self.n, seed)
        self.paused = 0  # body samples lost to a pause

    # ---------------------------------------------------------------------------------------

    def observe(self, t: float, truth: ArrayLike) -> FloatArray:
        """Feed the true poses ``truth`` ``(n, 3)`` at sim time ``t``; returns the measured poses
        ``(n, 3)`` a consumer has at ``t`` (headings wrapped to [-pi, pi))."""
        poses = np.array(truth, dtype=float).reshape(-1, 3) if np.size(truth) else np.zeros((0, 3))
        if poses.shape != (self.n, 3) or not np.all(np.isfinite(poses)):
            raise SensingError(f"truth must be a finite ({self.n}, 3) array, got {poses.shape}")
        if not math.isfinite(t) or t < self._last_t:
            raise SensingError(f"observation time {t} is not finite or before {self._last_t}")
        if t == self._last_t and self._held is not None:
            # the same instant again (a re-announced tick): the same answer, no new noise drawn
            out = self._held.copy()
            out[:, 2] = wrap_angles(out[:, 2])
            return out
        self._last_t = t
        if self._truth:
            last = self._truth[-1][1]
            poses[:, 2] = last[:, 2] + wrap_angles(poses[:, 2] - last[:, 2])  # continuous
        self._truth.append((t, poses))
        p = self.params
        due = t - p.latency
        if p.rate <= 0.0:
            self._sample(due)
        else:
            if self._next_k is None:
                self._next_k = math.floor(due * p.rate + 1e-9)
            while self._next_k / p.rate <= due + 1e-9:
                self._sample(self._next_k / p.rate)
                self._next_k += 1
        self._prune(due)
        if self._held is None:  # nothing delivered yet (cannot happen: the first sample is due)
            raise SensingError("no measurement delivered")
        out = self._held.copy()
        out[:, 2] = wrap_angles(out[:, 2])
        return out

    def stamps(self) -> FloatArray:
        """``(n,)`` sample time (s, sim time) of each body's pose the last :meth:`observe`
        returned: it stops advancing while the body's stream is paused."""
        return self._held_t.copy()

    def twist(self, body: int, window: float = 0.1) -> tuple[float, float, float]:
        """Body twist ``(vx m/s, vy m/s, omega rad/s)`` of ``body`` from its delivered samples:
        the finite difference between the newest one and the newest that is at least ``window``
        s older (zero before there are two)."""
        hist = self._delivered[body]
        if len(hist) < 2:
            return (0.0, 0.0, 0.0)
        t1, p1 = hist[-1]
        older = [(t, p) for t, p in hist if t <= t1 - window + 1e-9]
        t0, p0 = older[-1] if older else hist[0]
        if t1 - t0 <= 1e-6:
            return (0.0, 0.0, 0.0)
        return twist_between(tuple(p0), tuple(p1), t1 - t0)

    # ---------------------------------------------------------------------------------------

    def _true_at(self, ts: float) -> FloatArray:
        """True poses (n, 3) at sample time ``ts``, interpolated (headings continuous)."""
        first_t, first = self._truth[0]
        if ts <= first_t:
            return first.copy()
        for (ta, pa), (tb, pb) in zip(self._truth, list(self._truth)[1:], strict=False):
            if ta <= ts <= tb:
                a = (ts - ta) / (tb - ta) if tb > ta else 1.0
                return pa + a * (pb - pa)
        return self._truth[-1][1].copy()

    def _draw_noise(self, ts: float) -> FloatArray:
        p = self.params
        std = np.array([p.position_std, p.position_std, p.heading_std])
        white: FloatArray = self._rng.standard_normal((self.n, 3)) * std
        if p.correlation_time <= 0.0:
            return white
        if self._noise_t is None:
            self._noise = white  # start in the stationary distribution
        else:
            rho = math.exp(-max(ts - self._noise_t, 0.0) / p.correlation_time)
            self._noise = rho * self._noise + math.sqrt(1.0 - rho * rho) * white
        self._noise_t = ts
        return self._noise

    def _sample(self, ts: float) -> None:
        measured = self._true_at(ts) + self._draw_noise(ts)
        lost = self._rng.random(self.n) < self.params.dropout
        self.samples += self.n
        paused = np.zeros(self.n, dtype=bool)
        for e in self.events:
            if e.start > ts:
                break
            if ts >= e.end:
                continue
            if e.kind == "pause":
                paused[list(e.bodies)] = True
            elif e.kind == "jump":
                measured[e.bodies[0], :2] += e.offset
            else:
                i, j = e.bodies
                measured[[i, j]] = measured[[j, i]]
        if self._held is None:
            # the sensor was running before: something has always arrived
            lost[:] = False
            paused[:] = False
            self._held = measured.copy()
        self.paused += int(np.count_nonzero(paused & ~lost))
        lost |= paused
        self.dropped += int(np.count_nonzero(lost))
        for b in np.nonzero(~lost)[0]:
            self._held[b] = measured[b]
            self._held_t[b] = ts
            self._delivered[b].append((ts, measured[b].copy()))

    def _prune(self, due: float) -> None:
        keep_from = due - self.params.period - _HISTORY_MARGIN
        while len(self._truth) > 2 and self._truth[1][0] <= keep_from:
            self._truth.popleft()
