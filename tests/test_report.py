"""What carpush run and carpush replay --plot tell a user: the trial line and the paths figure."""

from __future__ import annotations

import numpy as np

from carpush_common.config import load_scenario
from services.figures import GOAL_COLOR, START_COLOR, plt
from services.recorder import RecordedMessage, recorded_trials
from services.report import CAR_COLOURS, paths_figure
from services.run import trial_line
from services.trial import TrialRecord
from tests.test_foxglove import CASE1, trial_messages


def _record(seed: int, dy: float) -> TrialRecord:
    rec = TrialRecord(seed)
    rec.object_path = [(0.1 * k, 0.4 * k, dy * k, 0.0) for k in range(11)]
    rec.car_paths = {
        i: [(0.4 * k - 0.4, y, 0.0) for k in range(11)] for i, y in ((0, -0.3), (1, 0.3))
    }
    rec.planned_path = np.array([[x, 0.0, 0.0] for x in np.linspace(0, 4, 9)])
    return rec


def test_paths_figure_tells_trials_apart_and_labels_everything() -> None:
    from matplotlib.colors import to_rgba

    scenario = load_scenario(CASE1)
    fig = paths_figure(scenario, [_record(0, 0.001), _record(1, -0.002)])
    ax = fig.axes[0]
    legend = ax.get_legend()
    assert legend is not None
    labels = [t.get_text() for t in legend.get_texts()]
    for want in ("arena", "start", "goal", "planned object path", "car 0", "car 1"):
        assert want in labels
    object_lines = [ln for ln in ax.get_lines() if ln.get_linewidth() == 1.3]
    assert len({ln.get_color() for ln in object_lines}) == 2  # one colour per trial
    # each trial's colour is keyed to its seed and final error in the legend
    keyed = {
        t.get_text(): h.get_color()
        for t, h in zip(legend.get_texts(), legend.legend_handles, strict=True)
        if t.get_text().startswith("seed ")
    }
    drawn = {ln.get_color() for ln in object_lines}
    for seed in (0, 1):
        label = next(k for k in keyed if k.startswith(f"seed {seed}: error "))
        assert keyed[label] in drawn
    assert (
        keyed[next(k for k in keyed if k.startswith("seed 0"))]
        != keyed[next(k for k in keyed if k.startswith("seed 1"))]
    )
    # the legend stands beside the axes, where it covers neither goal nor paths
    assert legend.get_bbox_to_anchor().x0 >= ax.get_window_extent().x1 - 1
    cars = {to_rgba(c) for c in CAR_COLOURS}
    assert to_rgba(START_COLOR) not in cars and to_rgba(GOAL_COLOR) not in cars
    # cropped to what was driven (x from -0.4 to 4 m), not the whole 7 m arena
    x0, x1 = ax.get_xlim()
    assert x0 > -1.0 and x1 < 5.0
    plt.close(fig)


def test_a_multi_trial_recording_splits_into_its_trials() -> None:
    messages: list[RecordedMessage] = []
    for trial in range(3):
        for key, data in trial_messages("rt", 10, x0=0.2 * trial):
            messages.append(RecordedMessage(key, "msgpack", len(messages), data))
    trials = recorded_trials(messages)
    assert len(trials) == 3
    assert [len(t.object_path) for t in trials] == [10, 10, 10]
    assert all(len(t.planned_path) == 41 for t in trials)
    assert [t.seed for t in trials] == [3, 3, 3]  # named by the mission "trial-3"
    # no straight line from one trial's end back to the next start
    assert trials[1].object_path[0][1] == 0.2


def test_trial_line_says_missed_commands() -> None:
    res = {
        "success": True,
        "reason": "",
        "final_error_m": 0.01,
        "lateral_error_m": 0.0,
        "sim_time_s": 14.0,
        "wall_time_s": 14.1,
        "sim_stats": {"missed_commands": 3, "on_time_commands": 557},
    }
    assert "3 of 560 car commands missed their tick" in trial_line(res)
    res["sim_stats"] = {"missed_commands": 0, "on_time_commands": 560}
    assert "missed" not in trial_line(res)


def test_plan_figure_has_a_legend_a_force_scale_and_cars_only_where_contacts_change() -> None:
    from carpush_common.mission import split_legs
    from carpush_common.pipeline import make_plan
    from services.figures import draw_arena, draw_plan

    scenario = load_scenario(CASE1.with_name("case3.toml"))
    plan = make_plan(scenario)
    fig, ax = plt.subplots()
    draw_arena(ax, scenario)
    draw_plan(ax, scenario, plan)
    legend = ax.get_legend()
    assert legend is not None
    labels = [t.get_text() for t in legend.get_texts()]
    for kind in ("straight", "left", "right"):
        assert f"{kind} segment" in labels
    assert any("m of arrow = 4 N" in label for label in labels)
    cars = [p for p in ax.patches if p.get_label() == "car"]
    assert len(plan.segments) == 3
    assert len(cars) == scenario.robots.count * len(split_legs(plan))  # not once per segment
    plt.close(fig)
