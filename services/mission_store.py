"""The coordinator's durable mission record: an SQLite file (the standard library's sqlite3).

One table of transitions (carpush_common.mission.record.Transition), appended in order, each
committed with ``synchronous=FULL`` (fsync'd: a transition the coordinator logged survives a
crash or a power cut). Readers (``carpush mission status``) open it read-only and may read while
the coordinator writes (WAL journal).

Where it lives: ``--mission-db PATH``; by default ``$CARPUSH_STATE_DIR/missions-<fleet>.sqlite``,
``$CARPUSH_STATE_DIR`` defaulting to ``$XDG_STATE_HOME/carpush`` (``~/.local/state/carpush``).
The directory is made private (0700) when created, the file 0600.

A write that fails (disk full, an I/O error, a read-only file) raises StoreError: the
coordinator logs it and runs on without the record (a mission must not stop for its log).
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
from pathlib import Path

from carpush_common.errors import CarpushError
from carpush_common.mission.record import Transition

STATE_ENV = "CARPUSH_STATE_DIR"
SCHEMA = """
CREATE TABLE IF NOT EXISTS transitions (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    mission TEXT NOT NULL,
    state TEXT NOT NULL,
    reason TEXT NOT NULL,
    wall REAL NOT NULL,
    coordinator TEXT NOT NULL
)
"""


class StoreError(CarpushError):
    """The mission record cannot be opened, read or written (the message says which file)."""


def default_path(fleet: str) -> Path:
    """The record of ``fleet`` when no ``--mission-db`` is given (module docstring)."""
    base = os.environ.get(STATE_ENV)
    if not base:
        xdg = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
        base = str(Path(xdg) / "carpush")
    return Path(base) / f"missions-{fleet}.sqlite"


class MissionStore:
    """The record at ``path``; ``readonly``: for readers (the file must exist). Use as a
    context manager; :meth:`close` is safe to call twice."""

    def __init__(self, path: Path, readonly: bool = False) -> None:
        self.path = Path(path)
        try:
            if readonly:
                if not self.path.exists():
                    raise StoreError(f"no mission record at {self.path}")
                self._db = sqlite3.connect(
                    f"file:{self.path}?mode=ro", uri=True, check_same_thread=False
                )
            else:
                if not self.path.parent.exists():
                    self.path.parent.mkdir(parents=True, mode=0o700)
                fresh = not self.path.exists()
                self._db = sqlite3.connect(self.path, check_same_thread=False)
                if fresh:
                    os.chmod(self.path, 0o600)
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=FULL")
                self._db.execute(SCHEMA)
                self._db.commit()
        except (sqlite3.Error, OSError) as err:
            raise StoreError(f"mission record {self.path}: {err}") from None

    def append(self, t: Transition) -> None:
        """Record ``t`` durably (committed and fsync'd before it returns)."""
        try:
            with self._db:
                self._db.execute(
                    "INSERT INTO transitions (mission, state, reason, wall, coordinator) "
                    "VALUES (?, ?, ?, ?, ?)",
                    (t.mission, t.state, t.reason, t.wall, t.coordinator),
                )
        except sqlite3.Error as err:
            raise StoreError(f"cannot write the mission record {self.path}: {err}") from None

    def last(self) -> Transition | None:
        """The latest transition recorded (of the latest mission), or None."""
        rows = self._query("ORDER BY id DESC LIMIT 1", ())
        return rows[0] if rows else None

    def history(self, mission: str | None = None) -> list[Transition]:
        """Every transition of ``mission`` (default: the latest mission's), oldest first."""
        if mission is None:
            last = self.last()
            if last is None:
                return []
            mission = last.mission
        return self._query("WHERE mission = ? ORDER BY id", (mission,))

    def _query(self, where: str, args: tuple[str, ...] | tuple[()]) -> list[Transition]:
        try:
            rows = self._db.execute(
                f"SELECT mission, state, reason, wall, coordinator FROM transitions {where}", args
            ).fetchall()
        except sqlite3.Error as err:
            raise StoreError(f"cannot read the mission record {self.path}: {err}") from None
        return [Transition(str(m), str(s), str(r), float(w), str(c)) for m, s, r, w, c in rows]

    def close(self) -> None:
        with contextlib.suppress(sqlite3.Error):
            self._db.close()

    def __enter__(self) -> MissionStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
