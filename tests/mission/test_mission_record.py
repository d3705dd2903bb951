"""The durable mission record: its rules (carpush_common.mission.record, pure) and its SQLite
file (services.mission_store: a real file, no network)."""

from __future__ import annotations

from pathlib import Path

import pytest

from carpush_common.mission.record import Transition, aborted_by_restart, utc_text
from services.mission_store import MissionStore, StoreError, default_path


def t(state: str, wall: float = 1_800_000_000.0, mission: str = "m1") -> Transition:
    return Transition(mission, state, "", wall, "pid 1 started x")


def test_an_unfinished_mission_is_aborted_by_the_restart_and_a_finished_one_is_not() -> None:
    now = 1_800_000_100.0
    aborted = aborted_by_restart(t("pushing"), now, "pid 2 started y")
    assert aborted is not None
    assert (aborted.mission, aborted.state, aborted.wall) == ("m1", "failed", now)
    assert aborted.reason.startswith(f"aborted: coordinator restarted at {utc_text(now)}")
    assert "pushing since" in aborted.reason and "pid 1" in aborted.reason
    assert aborted_by_restart(t("done"), now, "c") is None
    assert aborted_by_restart(t("failed"), now, "c") is None
    assert aborted_by_restart(None, now, "c") is None
    assert utc_text(0.0) == "1970-01-01T00:00:00Z"


def test_the_store_keeps_transitions_in_order_across_reopening(tmp_path: Path) -> None:
    db = tmp_path / "new" / "missions.sqlite"
    with MissionStore(db) as store:
        assert store.last() is None and store.history() == []
        for i, state in enumerate(("accepted", "positioning", "pushing", "done")):
            store.append(t(state, 1000.0 + i))
        store.append(t("accepted", 2000.0, mission="m2"))
    with MissionStore(db, readonly=True) as store:
        assert store.last() == t("accepted", 2000.0, mission="m2")
        assert [x.state for x in store.history("m1")] == [
            "accepted",
            "positioning",
            "pushing",
            "done",
        ]
        assert [x.mission for x in store.history()] == ["m2"]
        with pytest.raises(StoreError, match="cannot write"):
            store.append(t("failed"))  # a reader's handle is read-only


def test_a_missing_record_and_the_default_place(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(StoreError, match="no mission record"):
        MissionStore(tmp_path / "absent.sqlite", readonly=True)
    monkeypatch.setenv("CARPUSH_STATE_DIR", str(tmp_path / "s"))
    assert default_path("lab") == tmp_path / "s" / "missions-lab.sqlite"
    monkeypatch.delenv("CARPUSH_STATE_DIR")
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "x"))
    assert default_path("lab") == tmp_path / "x" / "carpush" / "missions-lab.sqlite"
