"""Where trials run: fleets kept alive across the trials they run, on this machine or on Ray.

A :class:`FleetWorker` opens its own zenoh session (the hub its fleet's services connect to),
starts one fleet, optionally records its traffic, and then runs trials one after the other with
:class:`services.trial.TrialProtocol`. An executor holds several workers and hands each trial
to a free one, yielding outcomes as they finish:

- :class:`LocalExecutor`: the workers live in this process, driven by a
  ``concurrent.futures.ThreadPoolExecutor`` (one thread per fleet);
- :class:`RayExecutor`: each worker is a Ray actor, so its fleet runs on the node that hosts the
  actor; results come back as they finish (``ray.util.ActorPool.map_unordered``).

Results do not depend on the executor or on the number of fleets: each trial is reset and
seeded on its own.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import queue
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from carpush_common.config import load_scenario
from carpush_common.errors import CarpushError
from carpush_common.mission.trial import TrialRecord, TrialResult
from services import transport
from services.launcher import Fleet, FleetOptions, RunError
from services.run_credentials import RunCredentials, run_credentials
from services.trial import Progress, TrialProtocol

log = logging.getLogger("carpush.run")


@dataclass(frozen=True)
class FleetSpec:
    """Everything a worker needs to start one fleet (picklable, so Ray can ship it).

    ``scenario_toml`` is the scenario's text (a remote node need not have the file); the worker
    writes it to ``log_dir/scenario.toml`` for its services. ``record``: MCAP file for the
    fleet's traffic, None for none."""

    name: str
    scenario_toml: str
    options: FleetOptions
    log_dir: Path
    record: Path | None = None
    metadata: Mapping[str, str] = field(default_factory=dict)
    foxglove_port: int | None = None


@dataclass(frozen=True)
class TrialOutcome:
    seed: int
    result: TrialResult
    record: TrialRecord
    fleet: str


def hub_config(
    options: FleetOptions, credentials: RunCredentials | None
) -> tuple[str, zenoh.Config]:
    """The endpoint the services connect to and the launcher session's configuration."""
    if options.router:
        cfg = transport.build_config("client", [options.router], (), options.zenoh_config)
        return options.router, cfg
    hub = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    creds = None if credentials is None else credentials.credentials
    return hub, transport.build_config("peer", (), [hub], options.zenoh_config, creds)


FLEET_RESTARTS = 2  # times a local fleet that stopped answering is started afresh, per trial


class FleetWorker:
    """One fleet and its launcher-side session; :meth:`start`, then :meth:`trial` many times,
    then :meth:`close` (safe twice, and after a failed start)."""

    def __init__(self, spec: FleetSpec) -> None:
        self.spec = spec
        self.fleet: Fleet | None = None
        self.hub = ""
        self.credentials: RunCredentials | None = None
        self.foxglove_port: int | None = None  # the live view's port, once serving
        self._stack = contextlib.ExitStack()
        self._protocol: TrialProtocol | None = None
        self.recorder: Any = None  # the fleet's McapRecorder, when it records
        self._recording_told = False

    def start(self, stop: threading.Event) -> None:
        spec = self.spec
        scenario_path = spec.log_dir / "scenario.toml"
        spec.log_dir.mkdir(parents=True, exist_ok=True)
        scenario_path.write_text(spec.scenario_toml)
        scenario = load_scenario(scenario_path)
        # a peer fleet of our own gets a fresh credential (with --router the router's config
        # rules); its files go when the worker closes, after the session
        if not spec.options.router:
            self.credentials = self._stack.enter_context(run_credentials())
        self.hub, cfg = hub_config(spec.options, self.credentials)
        session = self._stack.enter_context(zenoh.open(cfg))
        if spec.record is not None:
            from services.recorder import record_fleet

            self.recorder = self._stack.enter_context(
                record_fleet(session, spec.name, spec.record, dict(spec.metadata))
            )
        if spec.foxglove_port is not None:
            from services.foxglove_view import serve_fleet

            view = self._stack.enter_context(
                serve_fleet(session, spec.name, spec.foxglove_port, scenario)
            )
            self.foxglove_port = view.port
        self.fleet = Fleet(
            session,
            spec.name,
            self.hub,
            scenario_path,
            scenario,
            spec.options,
            spec.log_dir,
            self.credentials,
        )
        # torn down before the session closes (ExitStack unwinds in reverse)
        self._stack.callback(self.fleet.stop)
        self.fleet.start()
        self.fleet.wait_ready(stop)
        self._protocol = TrialProtocol(self.fleet)
        self._stack.callback(self._protocol.close)

    def trial(self, seed: int, stop: threading.Event, progress: Progress) -> TrialOutcome:
        if self._protocol is None:
            raise RunError(f"fleet {self.spec.name} is not started")
        result, record = self._protocol.run(seed, stop, progress)
        return TrialOutcome(seed, result, record, self.spec.name)

    def recording_problem(self) -> str:
        """The recording's write failure, the first time it is asked after it failed ("" else)."""
        rec = self.recorder
        if rec is None or rec.failed is None or self._recording_told:
            return ""
        self._recording_told = True
        return (
            f"the recording {rec.path} failed: {rec.failed}; the fleet runs on, what it "
            "sends is counted, not recorded"
        )

    def recording_state(self) -> dict[str, Any] | None:
        """The recording's account for result.json: path, messages written, write errors and
        the last one (None when the fleet does not record)."""
        rec = self.recorder
        if rec is None:
            return None
        return {
            "path": str(rec.path),
            "messages": rec.counts["messages"],
            "write_errors": rec.counts["write_errors"] + rec.counts["flush_errors"],
            "error": rec.failed,
        }

    def close(self) -> None:
        self._stack.close()


# (seed, text) -> None: a line about a trial in progress
TrialProgress = Callable[[int, str], None]


class LocalExecutor:
    """Runs every fleet in this process, one thread per fleet."""

    def __init__(self) -> None:
        self.errors: list[str] = []

    def close(self) -> None:
        """Nothing to release: each run's fleets are torn down when it ends."""

    def run(
        self,
        specs: Sequence[FleetSpec],
        seeds: Sequence[int],
        stop: threading.Event,
        progress: TrialProgress,
        on_ready: Callable[[list[FleetWorker]], None] | None = None,
    ) -> Iterator[TrialOutcome]:
        """Start one fleet per spec, run every seed on whichever fleet is free, yield each
        outcome as it finishes. The first error (also recorded in :attr:`errors`) sets
        ``stop``; the fleets are torn down before this returns, whatever happens."""
        workers = [FleetWorker(s) for s in specs]
        free: queue.Queue[FleetWorker] = queue.Queue()

        def fail(err: BaseException) -> None:
            if not stop.is_set():
                known = isinstance(err, CarpushError)
                self.errors.append(str(err) if known else f"{type(err).__name__}: {err}")
                stop.set()

        def one(seed: int) -> TrialOutcome | None:
            if stop.is_set():
                return None
            worker = free.get()
            try:
                for attempt in range(FLEET_RESTARTS + 1):
                    try:
                        return worker.trial(seed, stop, lambda text: progress(seed, text))
                    except CarpushError as err:
                        # a fleet that stopped answering (an overloaded machine) is started
                        # afresh and the trial run again; a recording is never overwritten
                        if stop.is_set() or attempt == FLEET_RESTARTS or worker.spec.record:
                            raise
                        progress(seed, f"fleet {worker.spec.name} failed ({err}); restarting it")
                        worker.close()
                        worker = FleetWorker(worker.spec)
                        workers.append(worker)  # closed with the others at the end
                        worker.start(stop)
                return None
            except Exception as err:
                # anything unexpected fails the run too (a lost trial must not let it end 0)
                fail(err)
                return None
            finally:
                free.put(worker)

        with cf.ThreadPoolExecutor(max_workers=max(1, len(workers))) as pool:
            futures: list[cf.Future[TrialOutcome | None]] = []
            try:
                starts = [pool.submit(w.start, stop) for w in workers]
                for started in cf.as_completed(starts):
                    if (err := started.exception()) is not None:
                        fail(err)
                if stop.is_set():
                    return
                if on_ready is not None:
                    on_ready(workers)
                for w in workers:
                    free.put(w)
                futures = [pool.submit(one, s) for s in seeds]
                for f in cf.as_completed(futures):
                    outcome = f.result()
                    if outcome is not None:
                        yield outcome
            finally:
                if any(not f.done() for f in futures):
                    stop.set()  # the caller stopped listening: end the trials still running
                for f in futures:
                    f.cancel()
                list(pool.map(lambda w: w.close(), workers))


class RayExecutor:
    """Runs each fleet inside a Ray actor (so on the node that hosts it).

    ``address`` None starts a local Ray instance with one CPU per fleet; otherwise connects to
    that cluster (``ray://HOST:10001`` or ``auto``). Fleets' logs and recordings are written
    on the actors' nodes, at the paths the specs name."""

    def __init__(self, address: str | None = None) -> None:
        self.address = address
        self.errors: list[str] = []
        self._started_ray = False

    def run(
        self,
        specs: Sequence[FleetSpec],
        seeds: Sequence[int],
        stop: threading.Event,
        progress: TrialProgress,
        on_ready: Callable[[list[Any]], None] | None = None,
    ) -> Iterator[TrialOutcome]:
        try:
            import ray
            from ray.util import ActorPool
        except ImportError:
            raise CarpushError(
                "--executor ray needs Ray: pip install 'carpush[ray]' (or 'ray')"
            ) from None
        if not ray.is_initialized():
            self._started_ray = True
            if self.address is None:
                ray.init(num_cpus=max(1, len(specs)), include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=self.address, log_to_driver=False)
        actor_cls: Any = ray.remote(num_cpus=1)(_RayFleet)
        actors: list[Any] = [actor_cls.remote(s) for s in specs]
        try:
            # a fleet that does not start (its node overloaded or gone) is left out; the trials
            # run on the others, and only with none up is the run over
            up, reasons = [], []
            for a, ref in [(a, a.ready.remote()) for a in actors]:
                try:
                    ray.get(ref)
                    up.append(a)
                except Exception as err:
                    reasons.append(_ray_reason(err))
            if not up:
                self.errors.extend(reasons)
                stop.set()
                return
            for reason in reasons:
                log.warning("a fleet did not start, the trials run on %d: %s", len(up), reason)
            if on_ready is not None:
                on_ready(up)
            pool = ActorPool(up)
            results = pool.map_unordered(lambda a, s: a.trial.remote(s), list(seeds))
            while True:
                if stop.is_set():
                    return
                try:
                    outcome = next(results)
                except StopIteration:
                    return
                except Exception as err:
                    self.errors.append(_ray_reason(err))
                    stop.set()
                    return
                yield outcome
        finally:
            with contextlib.suppress(Exception):
                ray.get([a.close.remote() for a in actors], timeout=30)
            for a in actors:
                with contextlib.suppress(Exception):
                    ray.kill(a)

    def close(self) -> None:
        """Shut down the Ray instance this executor started (none it only connected to)."""
        if self._started_ray:
            import ray

            ray.shutdown()
            self._started_ray = False


def _ray_reason(err: BaseException) -> str:
    cause = getattr(err, "cause", None)
    return str(cause) if isinstance(cause, CarpushError) else f"{type(err).__name__}: {err}"


class _RayFleet:
    """A Ray actor around one :class:`FleetWorker` (its fleet starts with the actor)."""

    def __init__(self, spec: FleetSpec) -> None:
        transport.setup_logging("ray-fleet")
        self._stop = threading.Event()
        self._worker = FleetWorker(spec)
        try:
            self._worker.start(self._stop)
        except BaseException:
            self._worker.close()
            raise

    def ready(self) -> str:
        return self._worker.spec.name

    def trial(self, seed: int) -> TrialOutcome:
        return self._worker.trial(seed, self._stop, lambda text: None)

    def close(self) -> None:
        self._worker.close()
