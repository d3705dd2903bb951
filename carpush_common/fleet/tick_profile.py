"""Where a service's time goes: wall seconds per named phase, summed, for the per-tick breakdown
of a fleet (``benchmarks/bench_tick.py``, docs/results.md "Where a tick goes").

Phases are what the services time around their own work ("sim step", "mppi", "encode",
"seal", "verify", "decode", "put", waits, ...); several threads may add to one profile. Counts
(ticks, samples) sit beside them. Timing a phase costs two ``perf_counter`` calls and a lock,
well under a microsecond, so the services always keep one; nothing is written unless asked
(``services.fleet_link.PROFILE_ENV``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager


class TickProfile:
    """Seconds per phase and counts per name, thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seconds: dict[str, float] = {}
        self._counts: dict[str, int] = {}

    def add(self, phase: str, seconds: float) -> None:
        """Add ``seconds`` (wall s) to ``phase``."""
        with self._lock:
            self._seconds[phase] = self._seconds.get(phase, 0.0) + seconds

    def count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to the count ``name``."""
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + n

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Time the block as ``name``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)

    def snapshot(self) -> dict[str, dict[str, float]]:
        """``{"seconds": {phase: s}, "counts": {name: n}}``, a copy."""
        with self._lock:
            return {"seconds": dict(self._seconds), "counts": dict(self._counts)}


def per_tick_ms(
    before: dict[str, dict[str, float]], after: dict[str, dict[str, float]], ticks: int
) -> dict[str, float]:
    """Milliseconds per tick of each phase between two snapshots over ``ticks`` ticks (phases
    absent before count from zero)."""
    if ticks <= 0:
        return {}
    b = before.get("seconds", {})
    return {
        name: 1e3 * (s - b.get(name, 0.0)) / ticks for name, s in after.get("seconds", {}).items()
    }
