"""The coordinator's mission and status queries: admitted, refused, answered.

Queries are judged on zenoh's thread and never block it (a full channel would hold back every
sample behind it, the members' heartbeats too): a mission request is refused at once or queued
per sender (:class:`carpush_common.fleet.intake.Intake`) for the main loop; a status query is
answered with the latest status (rate-limited per sender). A stranger's query is counted and
answered only while the strangers' reply budget lasts.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.intake import Intake, IntakeParams, TokenBucket
from carpush_common.fleet.membership import Verdict
from carpush_common.mission.legs import Mission
from services import transport
from services.coordinator_status import StatusBoard

STRANGER_REPLIES = (20.0, 20)  # refusals/s and burst answered to strangers; the rest unanswered
MAX_REQUEST_BYTES = 4096  # a MissionRequest is about 100 B


class MissionDesk:
    """The mission requests waiting for the main loop and the answers to every query.

    ``board``: the statuses replied; ``mission()``: the mission in hand (None: none), whose
    status a refusal carries under the refused request's id."""

    def __init__(self, board: StatusBoard, mission: Callable[[], Mission | None]) -> None:
        link = board.link
        self.link = link
        self.fleet = link.fleet
        self.log = link.log
        self.drops = link.drops
        self.board = board
        self.mission = mission
        now = time.monotonic()
        self.intake: Intake[tuple[zenoh.Query, msg.MissionRequest]] = Intake(IntakeParams())
        self._lock = threading.Lock()
        self._stranger_replies = TokenBucket(*STRANGER_REPLIES, now)
        self._status_replies = Intake[None](IntakeParams(rate=20.0, burst=20, queue=1))
        self.unanswered = 0  # queries left without a reply (a stranger's flood)
        self.refusals = transport.DropCounter(self.log, "mission request refused on arrival")

    # zenoh's thread

    def on_mission_query(self, q: zenoh.Query) -> None:
        """A mission request refused at once or queued for the main loop."""
        key = keys.mission(self.fleet)
        try:
            if q.payload is not None and len(q.payload) > MAX_REQUEST_BYTES:
                self._answer_stranger(q, key, f"request above {MAX_REQUEST_BYTES} B")
                return
            payload, verdict = self.link.verify_query(q, key)
            if not verdict.ok:
                self._answer_stranger(q, key, f"mission request: {verdict.reason}")
                return
            try:
                req = msg.MissionRequest.decode(payload)
            except CarpushError as err:
                self.drops.drop(key, str(err))
                self._reply_refusal(q, "invalid", f"malformed mission request: {err}")
                return
            who = self._sender(verdict)
            with self._lock:
                admission = self.intake.offer(who, (q, req), time.monotonic())
            if not admission.ok:
                self.refusals.drop(who, f"mission {req.mission}: {admission.reason}")
                self._reply_refusal(q, req.mission, admission.reason)
        except zenoh.ZError as err:  # a closing session
            self.log.debug("mission query: %s", err)

    def on_status_query(self, q: zenoh.Query) -> None:
        """The latest status (rate-limited per sender)."""
        key = keys.mission_status(self.fleet)
        try:
            _, verdict = self.link.verify_query(q, key)
            if not verdict.ok:
                self._answer_stranger(q, key, verdict.reason)
                return
            with self._lock:
                now = time.monotonic()
                who = self._sender(verdict)
                ok = self._status_replies.offer(who, None, now).ok
                self._status_replies.take()
            if not ok:
                self.unanswered += 1
                return
            self.link.reply(q, key, self.board.last or self._idle_status())
        except zenoh.ZError as err:
            self.log.debug("status query: %s", err)

    def _sender(self, verdict: Verdict) -> str:
        """Who sent a verified query: its role and incarnation ("unverified" without a secret:
        then every sender shares one queue)."""
        if verdict.role is None:
            return "unverified"
        return f"{verdict.role}#{verdict.nonce.hex()[:8]}"

    def _answer_stranger(self, q: zenoh.Query, key: str, reason: str) -> None:
        """A stranger's query: counted; answered while the strangers' reply budget lasts."""
        self.link.refused(key, f"query: {reason}")
        with self._lock:
            answer = self._stranger_replies.take(time.monotonic())
            if not answer:
                self.unanswered += 1
        if answer and key == keys.mission(self.fleet):
            self._reply_refusal(q, "invalid", f"refused: {reason}")

    def _reply_refusal(self, q: zenoh.Query, mission_id: str, reason: str) -> None:
        st = msg.MissionStatus(
            mission=mission_id,
            state="failed",
            reason=msg.clean_text(reason),
            segment=-1,
            n_segments=0,
            tick=0,
            t=0.0,
            object_pose=(0.0, 0.0, 0.0),
            decode_errors=self.drops.total,
            strangers=self.link.strangers.total,
        )
        self.link.reply(q, keys.mission(self.fleet), st.encode())

    def _idle_status(self) -> bytes:
        """The reply to a status query before this coordinator ran a mission: the recorded
        fate of the fleet's last mission, if any."""
        prior = self.board.prior
        if prior is None or not prior.final:
            return self.board.compose(self.mission(), "failed", "no mission yet").encode()
        st = self.board.compose(self.mission(), prior.state, prior.reason)  # type: ignore[arg-type]
        return msg.replace(st, mission=prior.mission).encode()

    # the main loop

    def next_request(self) -> tuple[zenoh.Query, msg.MissionRequest] | None:
        """The next admitted mission request (its query still to answer), None when none waits."""
        with self._lock:
            got = self.intake.take()
        return None if got is None else got[1]

    def refuse(self, q: zenoh.Query, mission_id: str, reason: str) -> None:
        """Answer the request ``mission_id`` with "failed" and ``reason``."""
        self.log.warning("mission %s refused: %s", mission_id, reason)
        st = msg.replace(self.board.compose(self.mission(), "failed", reason), mission=mission_id)
        self.link.reply(q, keys.mission(self.fleet), st.encode())

    def drain(self) -> None:
        """Drop every waiting request (their final replies go as the queries are dropped)."""
        with self._lock:
            self.intake.drain()
