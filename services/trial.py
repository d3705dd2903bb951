"""The trial protocol of ``carpush run`` and ``carpush bench``, on one started fleet.

One trial: reset the simulator with the trial's seed (which perturbs the initial poses and the
frictions; with ``--scatter`` the cars start anywhere around the object, drawn from the seed),
ask the coordinator for the mission, follow the mission status until it has finished, and keep
the driven paths (object and car states) and the planned path on the way.
Results do not depend on which fleet runs a trial: each trial is reset and seeded on its own.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from carpush_common.config import Scenario
from carpush_common.errors import CarpushError
from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.mission.trial import TrialRecord, TrialResult, path_length, trial_result
from carpush_common.planning.starts import scattered_car_starts
from services import transport
from services.fleet_link import FleetLink, Received
from services.launcher import Fleet, RunError

WALL_MARGIN = 60.0  # s of wall time a trial may take beyond its sim-time budget
STATUS_QUERY_AFTER = 1.0  # s without a mission status before the launcher asks for it
SIM_MARGIN = 60.0  # s of sim time a trial may take beyond its planned length at push speed
# s of sim time more per car when the cars start away from the object (--scatter): CL-CBS took
# 23-78 s for two or three cars 2-3 m away, one car at a time (carpush_common.planning.repositioning)
SCATTER_SIM_PER_CAR = 40.0


Progress = Callable[[str], None]


def car_starts(
    scenario: Scenario, scatter: tuple[float, float] | None, seed: int
) -> np.ndarray | None:
    """The cars' rear-axle start poses (N, 3) of the trial of ``seed``: drawn ``scatter`` (min,
    max) m from the object (``carpush_common.planning.starts``), or None for the simulator's default (at
    the first contacts). Raises ScenarioError when the arena has no room for them."""
    if scatter is None:
        return None
    return scattered_car_starts(scenario, seed, scatter)


class TrialProtocol:
    """Runs trials one after the other on ``fleet`` (already started and ready).

    Subscribes to the simulator's exact object and car states (``sim/truth``: the fleet itself
    sees measured ones) and to the mission status from the fleet's session, sealed by the fleet's
    members only (a stranger's is counted and dropped); a malformed sample is logged, counted
    (``drops``) and dropped. Call :meth:`close`.
    """

    def __init__(self, fleet: Fleet, log: logging.Logger | None = None) -> None:
        self.fleet = fleet
        logger = log or logging.getLogger("carpush.run")
        self.drops = transport.DropCounter(logger)
        self._cv = threading.Condition()
        self._record: TrialRecord | None = None
        self._status: msg.MissionStatus | None = None
        self._heard: msg.MissionStatus | None = None
        name = fleet.name
        self.link = FleetLink(
            fleet.session, name, "operator", fleet.secret, fleet.members, logger, self.drops
        )
        # the driven paths and the final pose are scored on the simulator's exact states
        self.link.subscribe(keys.sim_truth_object(name), self._on_object, capacity=256)
        self.link.subscribe(keys.sim_truth_car_all(name), self._on_car, capacity=256 * fleet.n)
        self.link.subscribe(keys.mission_status(name), self._on_status, capacity=64)
        self.link.start()

    def close(self) -> None:
        self.link.close()

    # ---------------------------------------------------------------------------------------
    # samples (the fleet link's worker thread)

    def _on_object(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.ObjectState, rx.key, rx.payload)
        if m is None:
            return
        with self._cv:
            rec = self._record
            if rec is not None and (not rec.object_path or rec.object_path[-1][0] < m.t):
                rec.object_path.append((m.t, *m.pose))

    def _on_car(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.CarState, rx.key, rx.payload)
        if m is None:
            return
        with self._cv:
            rec = self._record
            if rec is not None:
                rec.car_paths.setdefault(m.car, []).append(m.pose)

    def _on_status(self, rx: Received) -> None:
        m = self.drops.decode_payload(msg.MissionStatus, rx.key, rx.payload)
        if m is None:
            return
        with self._cv:
            self._status = m
            if self._record is not None and len(m.planned_path):
                self._record.planned_path = m.planned_path
            self._cv.notify_all()

    # ---------------------------------------------------------------------------------------
    # one trial

    def run(
        self, seed: int, stop: threading.Event, progress: Progress
    ) -> tuple[TrialResult, TrialRecord]:
        """Run the trial of ``seed``; its result.json entry and what was recorded of it."""
        fleet = self.fleet
        starts = car_starts(fleet.scenario, fleet.options.scatter, seed)
        reset = msg.ResetRequest(
            seed=seed, car_poses=np.zeros((0, 3)) if starts is None else starts
        )
        reply = fleet.query(keys.sim_reset(fleet.name), reset.encode(), 30.0)
        if not isinstance(reply, msg.ClockTick):
            reason = reply.reason if isinstance(reply, msg.Ack) else type(reply).__name__
            raise RunError(f"fleet {fleet.name}: reset refused: {reason}")
        rec = TrialRecord(seed)
        mission_id = f"trial-{seed}"
        with self._cv:
            self._record = rec
            self._status = None
        wall0 = time.monotonic()
        req = msg.MissionRequest(
            mission=mission_id, feedback=fleet.options.feedback, seed=seed, epoch=reply.epoch
        )
        st = fleet.query(keys.mission(fleet.name), req.encode(), 60.0)
        if not isinstance(st, msg.MissionStatus):
            raise RunError(f"fleet {fleet.name}: mission reply was a {type(st).__name__}")
        if len(st.planned_path):
            rec.planned_path = st.planned_path
        if st.state == "failed":
            final = st
        else:
            planned_len = path_length(rec.planned_path)
            car = fleet.scenario.robots.car
            sim_budget = planned_len / car.push_speed + SIM_MARGIN
            if fleet.options.scatter is not None:
                # the cars first come to the object from afar, one after the other
                sim_budget += fleet.n * SCATTER_SIM_PER_CAR
            wall_budget = (1.5 if fleet.options.realtime else 1.0) * sim_budget + WALL_MARGIN
            # lockstep: the sim runs as fast as the machine lets it, so a loaded machine only
            # slows a trial down; it fails past its sim-time budget, or when sim time stops
            # advancing for WALL_MARGIN s of wall time
            lockstep_budget = None if fleet.options.realtime else sim_budget
            final = self._follow(mission_id, wall0 + wall_budget, stop, progress, lockstep_budget)
        wall = time.monotonic() - wall0
        with self._cv:
            self._record = None
        rec.status = final
        stats = fleet.stats()
        result = trial_result(
            fleet.scenario, seed, final, rec, wall, stats, fleet.options.tolerance
        )
        if starts is not None:
            result.car_starts = [[float(v) for v in p] for p in starts]
        return result, rec

    def _follow(
        self,
        mission_id: str,
        deadline: float,
        stop: threading.Event,
        progress: Progress,
        sim_budget: float | None = None,
    ) -> msg.MissionStatus:
        """The mission's final status. Real time (``sim_budget`` None): RunError past the wall
        ``deadline``. Lockstep: RunError once its sim time passes ``sim_budget`` s, or when sim
        time has not advanced for WALL_MARGIN s (the deadline moves on while it advances)."""
        last = ""
        heard = time.monotonic()
        sim_t = -1.0
        while True:
            if stop.is_set():
                raise RunError("interrupted")
            self.fleet.check_alive()
            with self._cv:
                self._cv.wait(0.2)
                st = self._status
            if st is not None and st.mission == mission_id and st is not self._heard:
                self._heard, heard = st, time.monotonic()
            elif time.monotonic() - heard > STATUS_QUERY_AFTER:
                # nothing heard for a while (a link down?): ask for the latest status, which
                # the coordinator also re-publishes once the mission has finished
                heard = time.monotonic()
                with contextlib.suppress(CarpushError):
                    asked = self.fleet.query(keys.mission_status(self.fleet.name), b"", 1.0)
                    if isinstance(asked, msg.MissionStatus) and asked.mission == mission_id:
                        with self._cv:
                            self._status = st = asked
            if st is not None and st.mission == mission_id:
                line = f"{st.state} segment {st.segment + 1}/{st.n_segments}"
                if line != last:
                    progress(f"{line} at t = {st.t:.1f} s")
                    last = line
                if st.finished:
                    return st
            if sim_budget is not None and st is not None and st.mission == mission_id:
                if st.t > sim_budget:
                    raise RunError(
                        f"fleet {self.fleet.name}: mission {mission_id} did not finish within "
                        f"{sim_budget:.0f} s of sim time"
                    )
                if st.t > sim_t:
                    sim_t = st.t
                    deadline = max(deadline, time.monotonic() + WALL_MARGIN)
            if time.monotonic() > deadline:
                raise RunError(
                    f"fleet {self.fleet.name}: mission {mission_id} did not finish in time"
                    + (f" (sim time stalled at {sim_t:.1f} s)" if sim_budget is not None else "")
                )
