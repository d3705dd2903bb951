"""``carpush replay FILE.mcap --video OUT.mp4`` / ``--viewer``: a recording shown in MuJoCo.

Rebuilds the recorded scenario's MuJoCo world (from the scenario the recording carries) and
poses it at every recorded object state with the cars' states of that tick, without simulating
anything; overlays the goal outline and the planned object path (from the mission status) in
the scene, and the trial, sim time and current error to the goal in the picture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from carpush_common.errors import CarpushError, DecodeError
from carpush_common.messages import CarState, MissionStatus, ObjectState, decode_any
from services.recorder import RecordedMessage, Recording, scenario_of


@dataclass
class _Trial:
    seed: int
    planned: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    frames: list[tuple[float, np.ndarray, tuple[float, float, float]]] = field(default_factory=list)


def recorded_frames(messages: list[RecordedMessage], n_cars: int) -> list[_Trial]:
    """Per recorded trial: (t, car poses (N, 3), object pose) at every new object state, the
    cars at their latest state before it (the sim publishes a tick's car states first)."""
    trials: list[_Trial] = []
    cars = np.zeros((n_cars, 3))
    last_t = -1.0
    for m in messages:
        if m.encoding != "msgpack":
            continue
        try:
            d = decode_any(m.data)
        except DecodeError:
            continue
        if isinstance(d, CarState) and d.car < n_cars:
            cars[d.car] = d.pose
        elif isinstance(d, ObjectState):
            if not trials or d.t < last_t - 1e-6:
                trials.append(_Trial(seed=len(trials)))
            if d.t > last_t or not trials[-1].frames:
                trials[-1].frames.append((d.t, cars.copy(), d.pose))
            last_t = d.t
        elif isinstance(d, MissionStatus) and trials:
            if len(d.planned_path):
                trials[-1].planned = np.asarray(d.planned_path)
            head, _, number = d.mission.rpartition("-")
            if head == "trial" and number.isdigit():
                trials[-1].seed = int(number)
    moving = [t for t in trials if len(t.planned) or _moved(t)]
    return moving or trials


def _moved(t: _Trial) -> bool:
    return len(t.frames) > 1 and math.dist(t.frames[0][2][:2], t.frames[-1][2][:2]) > 1e-3


def _annotate(frame: np.ndarray, lines: list[str]) -> np.ndarray:
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    draw.rectangle((4, 4, 250, 8 + 14 * len(lines)), fill=(255, 255, 255))
    for k, text in enumerate(lines):
        draw.text((8, 6 + 14 * k), text, fill=(0, 0, 0))
    return np.asarray(img)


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
    from carpush_common.config import SimParams
    from carpush_common.sim import Simulator
    from carpush_common.sim.render import Overlay, SimRenderer, VideoWriter, view_states

    scenario = scenario_of(rec.metadata.get("carpush", {}))
    if scenario is None:
        raise CarpushError(
            "the recording carries no scenario (carpush run adds it; carpush record --scenario)"
        )
    n = scenario.robots.count
    trials = [t for t in recorded_frames(rec.messages, n) if t.frames]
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
                    overlay = Overlay(goal=goal, goal_size=size, path=tr.planned[:, :2])
                    for t, cars, obj in tr.frames:
                        sim.show_state(cars, obj)
                        err = math.hypot(obj[0] - goal[0], obj[1] - goal[1])
                        frame = renderer.frame(overlay)
                        writer.add(
                            _annotate(
                                frame,
                                [
                                    f"{scenario.name}  trial {k + 1}/{len(trials)} (seed {tr.seed})",
                                    f"t = {t:6.2f} s   error to goal {err:.3f} m",
                                ],
                            )
                        )
        except CarpushError:
            raise
        except OSError as err:
            raise CarpushError(f"cannot write {video}: {err.strerror or err}") from None
    if viewer:
        states = [(cars, obj) for tr in trials for _, cars, obj in tr.frames]
        view_states(
            sim,
            states,
            params.control_period,
            Overlay(goal=goal, goal_size=size, path=trials[0].planned[:, :2]),
        )
    return video
