"""carpush run SCENARIO.toml --out DIR: a full simulated push over Zenoh, on one machine.

Checks the scenario and its plan first (a goal inside an obstacle fails at once, exit 2), then
starts the fleet (simulator, one MPPI controller per car, coordinator; services.launcher) and
runs the trials on it (services.trial): each trial resets the simulator with its seed, which
perturbs the initial poses and frictions, asks the coordinator for the mission and follows it.
Writes DIR/result.json, DIR/paths.png, DIR/paths/seed-N.npz and DIR/run.mcap (services.report);
service logs go to DIR/logs/. Success, failure and Ctrl-C all tear the fleet down.

--jobs J runs J fleets side by side, each kept for the trials it runs; results do not depend on J.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from carpush_common.config import Scenario, SensingParams, sensing_preset
from carpush_common.errors import CarpushError
from carpush_common.mission.metrics import SuccessTolerance
from carpush_common.mission.trial import TrialResult
from services import foxglove_layout, report, transport
from services.executors import FleetSpec, LocalExecutor, TrialOutcome
from services.flags import add_fleet_args
from services.launcher import FleetOptions, TrialNoiseSpec
from services.trial import car_starts

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_TRIALS_FAILED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
RECORDING_CHECK = 0.5  # s between two looks at the recordings' write errors


@dataclass(frozen=True)
class RunOptions:
    """One ``carpush run``: which scenario, how many trials from which seed, where to."""

    scenario_path: Path
    out: Path
    trials: int = 1
    seed: int = 0
    jobs: int = 1
    fleet: FleetOptions = field(default_factory=FleetOptions)
    record: bool = True
    quiet: bool = False
    foxglove_port: int | None = None

    def __post_init__(self) -> None:
        if self.trials < 1 or self.jobs < 1:
            raise CarpushError("--trials and --jobs must be >= 1")

    @property
    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.trials)]


def parser() -> argparse.ArgumentParser:
    p = transport.cli_parser("carpush run", __doc__, full=True)
    p.add_argument("scenario", type=Path, help="scenario TOML file (e.g. scenarios/case1.toml)")
    p.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")
    p.add_argument("--trials", type=int, default=1, help="number of trials")
    p.add_argument("--seed", type=int, default=0, help="first trial's seed (then seed+1, ...)")
    p.add_argument("--jobs", type=int, default=1, help="fleets run side by side")
    add_fleet_args(p)
    p.add_argument(
        "--video", action="store_true", help="render the first trial to DIR/video.mp4 (slower)"
    )
    p.add_argument(
        "--no-record", action="store_true", help="do not record the fleet's traffic to MCAP"
    )
    p.add_argument(
        "--foxglove",
        type=int,
        nargs="?",
        const=8765,
        default=None,
        metavar="PORT",
        help="serve a live Foxglove WebSocket view of the (first) fleet on this port (0: any)",
    )
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return p


def fleet_options(args: argparse.Namespace) -> FleetOptions:
    return FleetOptions(
        realtime=args.realtime,
        feedback=args.feedback,
        noise=None if args.no_noise else TrialNoiseSpec(),
        samples=args.samples,
        router=args.router,
        zenoh_config=args.zenoh_config,
        sensing=getattr(args, "sensing", None),
        sensing_latency=getattr(args, "sensing_latency", None),
        mass_scale=getattr(args, "mass_scale", 1.0),
        mu_ground_scale=getattr(args, "mu_ground_scale", 1.0),
        mu_contact_scale=getattr(args, "mu_contact_scale", 1.0),
        speed_scale=getattr(args, "speed_scale", ""),
        breakaway=getattr(args, "breakaway", ""),
        throttle_accel=getattr(args, "throttle_accel", None),
        steer_offset=getattr(args, "steer_offset", ""),
        drive_adapt=not getattr(args, "no_drive_adapt", False),
        tolerance=SuccessTolerance(
            getattr(args, "success_tolerance", SuccessTolerance().position),
            getattr(args, "success_heading_tolerance", SuccessTolerance().heading),
        ),
        scatter=getattr(args, "scatter", None),
    )


def options_from_args(args: argparse.Namespace) -> RunOptions:
    fleet = fleet_options(args)
    if args.video:
        fleet = fleet.replace(video=args.out / "video.mp4")
    return RunOptions(
        scenario_path=args.scenario,
        out=args.out,
        trials=args.trials,
        seed=args.seed,
        jobs=args.jobs,
        fleet=fleet,
        record=not args.no_record,
        quiet=args.quiet,
        foxglove_port=args.foxglove,
    )


def sensing_of(fleet: FleetOptions, scenario: Scenario) -> SensingParams:
    """The sensing the fleet's simulator measures with (as ``carpush sim`` decides it)."""
    base = scenario.sensing if fleet.sensing is None else sensing_preset(fleet.sensing)
    if fleet.sensing_latency is None:
        return base
    return dataclasses.replace(base, latency=fleet.sensing_latency)


def check_scenario(path: Path) -> tuple[Scenario, str]:
    """The scenario and its text, once it loads and plans (so that an impossible goal fails
    before any fleet starts); raises CarpushError with the loader's or the planner's message."""
    from carpush_common.config import load_scenario
    from carpush_common.planning.pipeline import make_plan

    scenario = load_scenario(path)
    make_plan(scenario)
    return scenario, path.read_text()


class InterruptFlag:
    """SIGINT and SIGTERM set ``stop`` (the trials end, the fleets are torn down)."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.interrupted = False
        self._old: dict[int, Any] = {}

    def __enter__(self) -> InterruptFlag:
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._handler)
        return self

    def _handler(self, signum: int, frame: Any) -> None:
        if not self.interrupted:
            print(
                f"interrupted ({signal.Signals(signum).name}): stopping the trials, tearing the "
                "fleets down and writing what finished",
                file=sys.stderr,
                flush=True,
            )
        self.interrupted = True
        self.stop.set()

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def fleet_specs(opts: RunOptions, scenario_toml: str, scenario_name: str) -> list[FleetSpec]:
    jobs = min(opts.jobs, opts.trials)
    specs = []
    for j in range(jobs):
        fleet = opts.fleet if j == 0 else opts.fleet.replace(video=None)
        record = None
        if opts.record:
            record = opts.out / ("run.mcap" if jobs == 1 else f"run-job{j}.mcap")
        specs.append(
            FleetSpec(
                name=f"run{os.getpid()}j{j}",
                scenario_toml=scenario_toml,
                options=fleet,
                log_dir=opts.out / "logs" / f"job{j}",
                record=record,
                metadata={"scenario": scenario_name, "scenario_toml": scenario_toml},
                foxglove_port=opts.foxglove_port if j == 0 else None,
            )
        )
    return specs


def _sem(value: float | None) -> str:
    """A standard error for the console: "n/a" where there is none (one trial)."""
    return "n/a" if value is None else f"{value:.4f}"


def trial_line(res: TrialResult) -> str:
    """One line about a finished trial; missed commands (real time) are said, not only stored."""
    if res.success:
        verdict = "success"
    elif res.mission_finished:
        verdict = "MISSED the goal tolerance: " + res.reason
    else:
        verdict = "FAILED " + res.reason
    line = (
        f"{verdict}, error {res.final_error_m:.3f} m, along "
        f"{res.longitudinal_error_m:+.3f} m, lateral {res.lateral_error_m:+.3f} m, "
        f"{res.sim_time_s:.1f} sim s in {res.wall_time_s:.1f} wall s"
    )
    stats = res.sim_stats
    if stats is not None and stats.missed_commands:
        answered = stats.missed_commands + stats.on_time_commands
        line += f"; {stats.missed_commands} of {answered} car commands missed their tick"
    return line


def summary_lines(summ: dict[str, Any], tol: SuccessTolerance) -> list[str]:
    """The console's summary of result.json's ``summary``: the finished and failed missions
    apart, the failure reasons counted, the signed means over the finished missions, and the
    distance over every trial labelled so."""
    n = summ["trials"]
    reasons = ", ".join(f"{k} {v}" for k, v in summ["failure_reasons"].items())
    lines = [
        f"{n} trial(s): {summ['successful_trials']} succeeded (within {tol.position} m, "
        f"{tol.heading} rad), {summ['finished_trials']} missions finished, "
        f"{summ['failed_trials']} failed" + (f" (not succeeded: {reasons})" if reasons else "")
    ]
    fin = summ["finished"]
    if fin["trials"]:
        lines.append(
            f"  over the {fin['trials']} finished mission(s): signed errors along "
            f"{fin['mean_along_error_m']:+.4f} m (s.e. {_sem(fin['sem_along_error_m'])}), lateral "
            f"{fin['mean_lateral_error_m']:+.4f} m (s.e. {_sem(fin['sem_lateral_error_m'])}), "
            f"heading {fin['mean_heading_error_rad']:+.4f} rad; distance "
            f"{fin['mean_distance_m']:.4f} m"
        )
    if fin["trials"] != n:
        lines.append(
            f"  over all {n} trial(s), failed ones included: distance {summ['mean_error_m']:.4f} m"
        )
    return lines


def run(opts: RunOptions) -> int:
    """Run ``opts`` and write its results; the exit status (module docstring of services.cli)."""
    say = Printer(opts.quiet)
    try:
        scenario, toml_text = check_scenario(opts.scenario_path)
        report.ensure_writable(opts.out)
        sensing = sensing_of(opts.fleet, scenario)
        for seed in opts.seeds:  # an arena without room for scattered cars fails here, not later
            car_starts(scenario, opts.fleet.scatter, seed)
    except CarpushError as err:
        print(f"carpush run: {transport.about_file(opts.scenario_path, err)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    seeds = opts.seeds
    specs = fleet_specs(opts, toml_text, scenario.name)
    t_start = time.monotonic()
    fo = opts.fleet
    say(
        f"starting {len(specs)} fleet(s) of {scenario.robots.count} cars for {scenario.name} "
        f"({'real time' if fo.realtime else 'lockstep'}, "
        f"{'feedback' if fo.feedback else 'open loop'}); logs in {opts.out / 'logs'}"
    )
    keep = TrialKeeper(opts.out / "trials")
    ran = _run_trials(opts, specs, keep, say, t_start)
    done = [ran.outcomes[s] for s in seeds if s in ran.outcomes]
    trials = [o.result for o in done]
    result: dict[str, Any] = {
        "scenario": scenario.name,
        "mode": "realtime" if fo.realtime else "lockstep",
        "feedback": bool(fo.feedback),
        "code": report.code_version(),
        "trials": [t.to_dict() for t in trials],
        "summary": report.summarise(trials, fo.tolerance),
        "complete": len(trials) == len(seeds),
        "interrupted": ran.interrupted,
        "errors": ran.errors,
        "noise": None if fo.noise is None else fo.noise.as_dict(),
        "jobs": len(specs),
        "wall_time_s": time.monotonic() - t_start,
        "sensing": dataclasses.asdict(sensing),
        "mismatch": fo.mismatch_record(),
        "drive_adapt": fo.drive_adapt,
        "success_tolerance": {
            "position_m": fo.tolerance.position,
            "heading_rad": fo.tolerance.heading,
        },
        "scatter_m": None if fo.scatter is None else list(fo.scatter),
    }
    recording = [w.recording_state() for w in ran.fleets if w.recording_state() is not None]
    if recording:
        result["recordings"] = recording
    wrote, write_errors = _write_results(opts, scenario, result, done, specs)
    summ = result["summary"]
    if trials:
        for line in summary_lines(summ, fo.tolerance):
            say(line)
    recordings = [s.record for s in specs if s.record is not None]
    if fo.video is not None and fo.video.exists():
        recordings.append(fo.video)
    say(
        "wrote "
        + ", ".join(str(p) for p in [*wrote, *recordings])
        + f"; logs in {opts.out / 'logs'}"
    )
    for e in ran.errors:
        print(f"carpush run: {e}", file=sys.stderr)
    if ran.interrupted:
        print(
            f"carpush run: interrupted after {len(trials)} of {len(seeds)} trials",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    if ran.errors or not result["complete"] or write_errors or keep.errors:
        return EXIT_ERROR
    return EXIT_OK if all(t.success for t in trials) else EXIT_TRIALS_FAILED


@dataclass
class _Ran:
    """What the trials of a run gave: each finished seed's outcome, the fleets' workers that
    ran them, whether the operator interrupted the run, and the errors that ended trials."""

    outcomes: dict[int, TrialOutcome]
    fleets: list[Any]
    interrupted: bool
    errors: list[str]


def _tell(problems: list[str]) -> None:
    for problem in problems:
        print(f"carpush run: {problem}", file=sys.stderr, flush=True)


def _run_trials(
    opts: RunOptions, specs: list[FleetSpec], keep: TrialKeeper, say: Printer, t_start: float
) -> _Ran:
    """Run every seed of ``opts`` on the fleets of ``specs`` (``t_start``: when the run began,
    ``time.monotonic()`` s), each finished trial kept by ``keep`` and told by ``say``; the
    recordings watched every RECORDING_CHECK s, mid-trial too."""
    seeds = opts.seeds
    outcomes: dict[int, TrialOutcome] = {}
    executor = LocalExecutor()
    fleets: list[Any] = []

    def ready(workers: list[Any]) -> None:
        fleets[:] = workers
        say(f"fleet ready after {time.monotonic() - t_start:.1f} s")
        for w in workers:
            creds = "" if w.credentials is None else f" --credentials {w.credentials.path}"
            say(
                f"  fleet {w.spec.name} at {w.hub} (record it with `carpush record --fleet "
                f"{w.spec.name} --connect {w.hub}{creds} --out FILE.mcap`)"
            )
            if w.foxglove_port is not None:
                say(f"  live Foxglove view of {w.spec.name}: ws://127.0.0.1:{w.foxglove_port}")

    def progress(seed: int, text: str) -> None:
        say(f"  trial {seeds.index(seed) + 1}/{len(seeds)} (seed {seed}): {text}")

    # a recording that fails is told within RECORDING_CHECK s, mid-trial too
    finished = threading.Event()

    def watch_recordings() -> None:
        while not finished.wait(RECORDING_CHECK):
            _tell(recording_problems(fleets))

    watch = threading.Thread(target=watch_recordings, name="recording-watch", daemon=True)
    watch.start()
    with InterruptFlag() as flag:
        try:
            for outcome in executor.run(specs, seeds, flag.stop, progress, ready):
                outcomes[outcome.seed] = outcome
                progress(outcome.seed, trial_line(outcome.result))
                # a full disk is told at once, and the trial is kept (in memory at least)
                _tell(keep.trial(outcome.seed, outcome.result))
        except CarpushError as err:
            executor.errors.append(str(err))
    finished.set()
    watch.join()
    _tell(recording_problems(fleets))  # a recording that could not be finished
    return _Ran(outcomes, fleets, flag.interrupted, executor.errors)


def _write_results(
    opts: RunOptions,
    scenario: Scenario,
    result: dict[str, Any],
    done: list[TrialOutcome],
    specs: list[FleetSpec],
) -> tuple[list[Path], list[str]]:
    """Write ``result`` and the ``done`` trials' records under ``opts.out`` (result.json on
    stdout when it cannot be written), and the Foxglove layout when ``specs`` record; the
    files written and the errors (told on stderr)."""
    wrote, write_errors = report.write_run(opts.out, scenario, result, [o.record for o in done])
    for e in write_errors:
        print(f"carpush run: {e}", file=sys.stderr, flush=True)
    if opts.out / "result.json" not in wrote:
        # the results must not be lost with the disk: they go to stdout instead
        print("carpush run: result.json follows on stdout", file=sys.stderr, flush=True)
        print(json.dumps(result, indent=2), flush=True)
    if any(s.record is not None for s in specs):  # a layout for the recording, every car plotted
        layout_path = opts.out / "foxglove-layout.json"
        try:
            report.write_json(layout_path, foxglove_layout.layout(scenario.robots.count))
            wrote.append(layout_path)
        except OSError as err:
            print(f"carpush run: cannot write {layout_path}: {err.strerror}", file=sys.stderr)
    return wrote, write_errors


class TrialKeeper:
    """Each finished trial's result, written to ``folder``/seed-N.json as it finishes (whole or
    not at all): what a full disk or a crash of the run leaves of it. A failing write is told
    once per kind of error (the caller prints it) and counted in ``errors``."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.errors = 0
        self._told: set[str] = set()

    def trial(self, seed: int, result: TrialResult) -> list[str]:
        path = self.folder / f"seed-{seed}.json"
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            report.write_json(path, result.to_dict())
            return []
        except OSError as err:
            self.errors += 1
            why = err.strerror or str(err)
            if why in self._told:
                return []
            self._told.add(why)
            return [
                f"cannot write {path}: {why}; every finished trial's result is kept in memory "
                "for result.json (stdout if that cannot be written either)"
            ]


def recording_problems(workers: list[Any]) -> list[str]:
    """The recordings that failed to write since last asked (each said once)."""
    out = []
    for w in workers:
        problem = w.recording_problem()
        if problem:
            out.append(problem)
    return out


class Printer:
    """Prints whole lines from any thread, or nothing with ``quiet``."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self._lock = threading.Lock()

    def __call__(self, text: str) -> None:
        if not self.quiet:
            with self._lock:
                print(text, flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        opts = options_from_args(args)
    except CarpushError as err:
        print(f"carpush run: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return run(opts)


if __name__ == "__main__":
    sys.exit(main())
