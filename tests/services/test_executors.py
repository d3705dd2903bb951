"""The local executor's handling of a fleet that stops answering: started afresh, the trial run
again (a recording fleet is not restarted: its file would be overwritten). Fleets are recording
fakes here; tests/services/test_bench.py runs real ones."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import pytest

from services import executors
from services.executors import FleetSpec, LocalExecutor, TrialOutcome
from services.launcher import FleetOptions, RunError
from tests.support import a_trial_result

STARTS: list[str] = []


class FlakyWorker:
    """A fleet whose first incarnation stops answering at its second trial."""

    def __init__(self, spec: FleetSpec) -> None:
        self.spec = spec
        self.incarnation = len(STARTS)
        self.closed = 0

    def start(self, stop: threading.Event) -> None:
        STARTS.append(self.spec.name)

    def trial(self, seed: int, stop: threading.Event, progress: Any) -> TrialOutcome:
        if self.incarnation == 0 and seed == 1:
            raise RunError(f"fleet {self.spec.name}: no answer on sim/reset within 30.0 s")
        # the fleet's name says which incarnation ran the trial
        return TrialOutcome(seed, a_trial_result(seed), None, f"f{self.incarnation}")  # type: ignore[arg-type]

    def close(self) -> None:
        self.closed += 1


def _run(tmp_path: Path, record: Path | None) -> tuple[list[TrialOutcome], list[str], list[str]]:
    STARTS.clear()
    spec = FleetSpec("f", "", FleetOptions(), tmp_path, record=record)
    ex = LocalExecutor()
    said: list[str] = []
    results = list(ex.run([spec], [0, 1, 2], threading.Event(), lambda s, t: said.append(t)))
    return results, said, ex.errors


def test_a_fleet_that_stops_answering_is_restarted_and_the_trial_run_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(executors, "FleetWorker", FlakyWorker)
    results, said, errors = _run(tmp_path, None)
    assert sorted(o.result.seed for o in results) == [0, 1, 2] and not errors
    assert [o.fleet for o in sorted(results, key=lambda o: o.seed)] == ["f0", "f1", "f1"]
    assert len(STARTS) == 2 and any("restarting it" in t for t in said)


def test_a_recording_fleet_is_not_restarted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(executors, "FleetWorker", FlakyWorker)
    results, _, errors = _run(tmp_path, tmp_path / "run.mcap")
    assert len(STARTS) == 1 and errors and "no answer" in errors[0]
    assert 1 not in [o.result.seed for o in results]
