"""``carpush replay FILE.mcap --video OUT.mp4`` / ``--viewer``: a recording shown in MuJoCo.

Rebuilds the recorded scenario's MuJoCo world (from the scenario the recording carries) and
poses it at every recorded object state with the cars' states of that tick, without simulating
anything; overlays the goal outline and the planned object path (from the mission status) in
the scene, and the trial, sim time and current error to the goal in the picture.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from carpush_common.errors import CarpushError
from services.recording import Recording, recorded_trials, scenario_of


def _frames(rec: Any, n_cars: int) -> list[tuple[float, np.ndarray, tuple[float, float, float]]]:
    """(t, car poses (N, 3), object pose) per recorded instant of one trial."""
    cars = [rec.car_paths.get(i, []) for i in range(n_cars)]
    out = []
    for k, (t, x, y, th) in enumerate(rec.object_path):
        poses = np.array([c[min(k, len(c) - 1)] if c else (0.0, 0.0, 0.0) for c in cars])
        out.append((float(t), poses, (float(x), float(y), float(th))))
    return out


def play(
    rec: Recording,
    video: Path | None = None,
    viewer: bool = False,
    trial: int | None = None,
    width: int = 640,
    height: int = 480,
) -> Path | None:
    """Render the recording's trials (or only trial index ``trial``) to ``video`` and/or play
    them in the viewer; returns the video's path. CarpushError when the recording carries no
    scenario or no states."""
    from carpush_common.sim import Simulator
    from carpush_common.sim.params import SimParams
    from carpush_common.sim.render import (
        SimRenderer,
        VideoWriter,
        annotate,
        push_caption,
        scenario_overlay,
        view_states,
    )

    scenario = scenario_of(rec.metadata.get("carpush", {}))
    if scenario is None:
        raise CarpushError(
            "the recording carries no scenario (carpush run adds it; carpush record --scenario)"
        )
    n = scenario.robots.count
    trials = [t for t in recorded_trials(rec.messages) if t.object_path]
    if trial is not None:
        if not 0 <= trial < len(trials):
            raise CarpushError(f"--trial {trial}: the recording holds trials 0..{len(trials) - 1}")
        trials = [trials[trial]]
    if not trials:
        raise CarpushError("the recording holds no object states")
    params = SimParams()
    sim = Simulator(scenario, params)
    goal = scenario.object.goal
    size = (scenario.object.size[0], scenario.object.size[1])
    xmin, ymin, xmax, ymax = scenario.bounds
    view_size = max(ymax - ymin, (xmax - xmin) * height / width) * 1.05
    if video is not None:
        try:
            with (
                SimRenderer(sim, width, height, view_size, follow_object=False) as renderer,
                VideoWriter(video, fps=1.0 / params.control_period) as writer,
            ):
                for k, tr in enumerate(trials):
                    overlay = scenario_overlay(goal, size, tr.planned_path)
                    title = f"{scenario.name}  trial {k + 1}/{len(trials)} (seed {tr.seed})"
                    for t, cars, obj in _frames(tr, n):
                        sim.show_state(cars, obj)
                        frame = renderer.frame(overlay)
                        writer.add(annotate(frame, push_caption(title, t, obj, goal)))
        except CarpushError:
            raise
        except OSError as err:
            raise CarpushError(f"cannot write {video}: {err.strerror or err}") from None
    if viewer:
        states = [(cars, obj) for tr in trials for _, cars, obj in _frames(tr, n)]
        view_states(
            sim,
            states,
            params.control_period,
            scenario_overlay(goal, size, trials[0].planned_path),
        )
    return video
