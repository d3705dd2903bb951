"""One coordinator per fleet: the leadership claim and the standby.

A coordinator answers missions, holds the coordinator's liveliness token and sends anything
only while it leads; until then it stands by (and says so). Every round of the safety thread it
claims the fleet (``coordinator/leader``, every ``LeaderParams.period`` s); the rule which
incarnation leads is :class:`carpush_common.fleet.freshness.Leadership`'s.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.freshness import LeaderParams, Leadership, Standing
from services.coordinator_queries import MissionDesk
from services.coordinator_safety import URGENT, FleetGuard
from services.fleet_link import Received


class LeaderSeat:
    """This coordinator's standing in its fleet. While it leads it has declared ``desk``'s
    mission and status queryables and the coordinator's token; stepping down (two led at once:
    a partition healed) it fails the mission in hand (``running()``) through ``guard``, which
    stops the fleet, and withdraws them."""

    def __init__(
        self,
        guard: FleetGuard,
        desk: MissionDesk,
        params: LeaderParams | None,
        running: Callable[[], bool],
    ) -> None:
        link = desk.link
        self.link = link
        self.session = link.session
        self.fleet = link.fleet
        self.log = link.log
        self.guard = guard
        self.desk = desk
        self.running = running
        self.epoch = link.epoch or os.urandom(8)
        self.leadership = Leadership(self.epoch, time.monotonic(), params or LeaderParams())
        self._standing = Standing(False)
        self._claimed_at = -1e9
        self._mission_q: Any = None
        self._status_q: Any = None
        self._token: Any = None
        self._pub_claim = link.publisher(keys.coordinator_leader(self.fleet), priority=URGENT)
        link.subscribe(keys.coordinator_leader(self.fleet), self.on_claim, capacity=32)
        self.log.info(
            "coordinator %s: listening %.1f s for another coordinator of fleet %s",
            self.epoch.hex()[:8],
            self.leadership.params.wait,
            self.fleet,
        )

    @property
    def leading(self) -> bool:
        return self._standing.leading

    @property
    def mission_queryable(self) -> Any:
        """The mission queryable while this coordinator leads, else None."""
        return self._mission_q

    @property
    def token(self) -> Any:
        """The coordinator's liveliness token while this coordinator leads, else None."""
        return self._token

    def on_claim(self, rx: Received) -> None:
        """The fleet link's worker thread: another coordinator's (or this one's) claim."""
        m = self.link.drops.decode_payload(msg.LeaderClaim, rx.key, rx.payload)
        if m is None:
            return
        if rx.nonce and m.epoch != rx.nonce:
            self.link.drops.drop(rx.key, "a claim naming another incarnation than its seal's")
            return
        with self.guard.cv:
            self.leadership.heard(m.epoch, m.leading, rx.at)

    def lead(self, now: float) -> bool:
        """Claim the fleet at ``now`` (``time.monotonic()``, s), say whether this coordinator
        leads; declare or withdraw what only the leader has (the mission queryables, the
        coordinator's token). Returns :attr:`leading`."""
        with self.guard.cv:
            standing = self.leadership.standing(now)
            lease = self.guard.beacon.last_lease
        if now - self._claimed_at >= self.leadership.params.period:
            self._claimed_at = now
            claim = msg.LeaderClaim(epoch=self.epoch, leading=standing.leading, lease=lease)
            self._pub_claim.put(claim.encode())
        if standing == self._standing:
            return self.leading
        was = self._standing
        if standing.leading:
            self._take_seat(standing)
        else:
            self._stand_by(standing, was)
        return self.leading

    def _take_seat(self, standing: Standing) -> None:
        # `leading` turns true only once the leader's queryables and token are declared
        self.log.info("coordinator %s leads fleet %s", self.epoch.hex()[:8], self.fleet)
        # queries are judged on zenoh's thread, never blocking it (carpush_common.fleet.intake)
        self._status_q = self.session.declare_queryable(
            keys.mission_status(self.fleet), self.desk.on_status_query
        )
        self._mission_q = self.session.declare_queryable(
            keys.mission(self.fleet), self.desk.on_mission_query
        )
        self._token = self.session.liveliness().declare_token(keys.alive_coordinator(self.fleet))
        self._standing = standing

    def _stand_by(self, standing: Standing, was: Standing) -> None:
        self._standing = standing
        self.log.warning(
            "coordinator %s stands by: %s%s; it answers no mission and sends nothing",
            self.epoch.hex()[:8],
            standing.why,
            f" ({standing.leader.hex()[:8]})" if standing.leader else "",
        )
        if was.leading:
            # two led at once (a partition healed): this one gives up; its mission stops
            self.guard.step_down(
                f"coordinator_conflict: coordinator {standing.leader.hex()[:8]} leads "
                f"fleet {self.fleet} too; this one ({self.epoch.hex()[:8]}) stepped down",
                self.running,
            )
            for q in (self._mission_q, self._status_q, self._token):
                if q is not None:
                    q.undeclare()
            self._mission_q = self._status_q = self._token = None

    def withdraw_queries(self) -> None:
        """Undeclare the mission and status queryables (closing)."""
        for q in (self._mission_q, self._status_q):
            if q is not None:
                q.undeclare()

    def withdraw_token(self) -> None:
        """Undeclare the coordinator's token (closing)."""
        if self._token is not None:
            self._token.undeclare()
