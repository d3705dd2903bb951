"""The coordinator's mission status: composed, published, re-published and recorded durably.

Every status goes out on ``mission/status`` and stays the reply to a status query; each new
(mission, state) of it is appended to the durable mission record (:mod:`services.mission_store`),
in which a mission the previous coordinator left unfinished is failed as this one starts
(:func:`carpush_common.mission.record.aborted_by_restart`).
"""

from __future__ import annotations

import os
import time

import numpy as np

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.mission.legs import Mission
from carpush_common.mission.record import Transition, aborted_by_restart, utc_text
from services.coordinator_heard import FleetHeard
from services.mission_store import MissionStore, StoreError


class StatusBoard:
    """The statuses of the missions run on the fleet ``heard`` sees, kept in ``store`` (None:
    no durable record).

    ``last``: the latest status published (encoded; b"" before any); ``prior``: the record's
    last transition when this coordinator started (the restart's abort if it made one; read
    by :meth:`recover`);
    ``planned_sent``: the mission's planned path went out already (it is sent once)."""

    def __init__(self, heard: FleetHeard, store: MissionStore | None) -> None:
        link = heard.link
        self.heard = heard
        self.link = link
        self.log = link.log
        self._pub = link.publisher(keys.mission_status(link.fleet))
        self.last = b""
        self.planned_sent = False
        self.store = store
        self.incarnation = f"pid {os.getpid()} started {utc_text(time.time())}"
        self.store_errors = 0
        self._recorded: tuple[str, str] = ("", "")
        self.prior: Transition | None = None

    def recover(self) -> None:
        """Read the record's last transition into :attr:`prior`; a mission the previous
        coordinator left unfinished fails now, with it."""
        if self.store is None:
            return
        last = self.store.last()
        aborted = aborted_by_restart(last, time.time(), self.incarnation)
        if aborted is not None:
            self.log.warning("mission %s: %s", aborted.mission, aborted.reason)
            self.record(aborted)
        self.prior = aborted or last

    def compose(
        self,
        mission: Mission | None,
        state: msg.MissionState | None = None,
        reason: str | None = None,
    ) -> msg.MissionStatus:
        """``mission``'s status now (``state`` and ``reason`` replace its own), at the latest
        tick with the object's measured pose (world frame, m and rad)."""
        with self.heard.cv:
            clock = self.heard.clock
            obj = self.heard.object
        tick = clock.tick if clock is not None else 0
        t = clock.t if clock is not None else 0.0
        pose = obj.pose if obj is not None else (0.0, 0.0, 0.0)
        drops, strangers = self.link.drops.total, self.link.strangers.total
        if mission is None:
            return msg.MissionStatus(
                mission="none",
                state=state or "failed",
                reason=msg.clean_text(reason or ""),
                segment=-1,
                n_segments=0,
                tick=tick,
                t=t,
                object_pose=pose,
                decode_errors=drops,
                strangers=strangers,
            )
        m = mission
        path = m.planned_path if not self.planned_sent else np.zeros((0, 3))
        return msg.MissionStatus(
            mission=m.mission_id,
            state=state or m.state,
            reason=msg.clean_text(reason if reason is not None else m.reason),
            segment=m.segment,
            n_segments=m.n_segments,
            tick=tick,
            t=t,
            object_pose=pose,
            planned_path=path,
            decode_errors=drops,
            replans=m.replans,
            strangers=strangers,
        )

    def publish(self, st: msg.MissionStatus) -> None:
        """Publish ``st`` (the reply to status queries from now on) and record a new state."""
        data = st.encode()
        self.last = data
        self._pub.put(data)
        if st.mission != "none" and (st.mission, st.state) != self._recorded:
            self.record(Transition(st.mission, st.state, st.reason, time.time(), self.incarnation))

    def republish(self) -> None:
        """The latest status again (the safety thread's periodic one); nothing before any."""
        if self.last:
            self._pub.put(self.last)

    def record(self, t: Transition) -> None:
        """Append ``t`` to the durable record; a failing write is logged and counted."""
        if self.store is None:
            return
        try:
            self.store.append(t)
            self._recorded = (t.mission, t.state)
        except StoreError as err:
            self.store_errors += 1
            n = self.store_errors
            if n <= 3 or (n & (n - 1)) == 0:
                self.log.error("mission record not written (#%d): %s", n, err)

    def close(self) -> None:
        if self.store is not None:
            self.store.close()
