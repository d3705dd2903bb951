"""What the durable mission record says (the rules; services/mission_store.py keeps it in SQLite).

The coordinator records each mission's transitions (accepted, positioning, pushing, ...,
done or failed) as they happen. A mission whose last recorded state is not final when a
coordinator of the fleet starts was cut off by the previous coordinator's end (a crash, a kill,
power): the new one records it failed, ``aborted: coordinator restarted at <UTC time>``, so that
its fate is known, and is the answer to a status query until the next mission.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass

FINAL_STATES = ("done", "failed")
ABORTED = "aborted"


@dataclass(frozen=True)
class Transition:
    """One recorded transition: ``mission`` entered ``state`` (``reason`` for a failure) at
    ``wall`` (s since the epoch, UTC), written by coordinator incarnation ``coordinator``."""

    mission: str
    state: str
    reason: str
    wall: float
    coordinator: str

    @property
    def final(self) -> bool:
        return self.state in FINAL_STATES


def utc_text(wall: float) -> str:
    """``wall`` (s since the epoch) as an ISO 8601 UTC time to the second."""
    t = datetime.datetime.fromtimestamp(wall, tz=datetime.UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%SZ")


def aborted_by_restart(last: Transition | None, now: float, coordinator: str) -> Transition | None:
    """The transition a coordinator starting at ``now`` (wall s) records for the fleet's last
    mission, whose last transition is ``last``: a failure when it was not final, else None."""
    if last is None or last.final:
        return None
    reason = (
        f"{ABORTED}: coordinator restarted at {utc_text(now)} (mission was {last.state} "
        f"since {utc_text(last.wall)} under coordinator {last.coordinator})"
    )
    return Transition(last.mission, "failed", reason, now, coordinator)
