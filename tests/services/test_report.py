"""What carpush run and carpush replay --plot tell a user: the trial line and the paths figure."""

from __future__ import annotations

import json

import numpy as np
import pytest

from carpush_common.config import load_scenario
from carpush_common.fleet.messages import MissionState, MissionStatus
from carpush_common.mission.metrics import SuccessTolerance
from carpush_common.mission.trial import TrialRecord, TrialResult, trial_result
from services.cli.run import summary_lines, trial_line
from services.figures import GOAL_COLOR, START_COLOR, plt
from services.recording import RecordedMessage, recorded_trials
from services.report import CAR_COLOURS, paths_figure, summarise
from tests.services.test_foxglove import CASE1, trial_messages
from tests.support import a_trial_result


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
    res = a_trial_result(sim_stats={"missed_commands": 3, "on_time_commands": 557})
    assert "3 of 560 car commands missed their tick" in trial_line(res)
    res = a_trial_result(sim_stats={"missed_commands": 0, "on_time_commands": 560})
    assert "missed" not in trial_line(res)
    assert "missed" not in trial_line(a_trial_result())


def test_plan_figure_has_a_legend_a_force_scale_and_cars_only_where_contacts_change() -> None:
    from carpush_common.mission.plan_legs import split_legs
    from carpush_common.planning.pipeline import make_plan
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


def _status(state: MissionState, reason: str, pose: tuple[float, float, float]) -> MissionStatus:
    return MissionStatus(
        mission="trial-0",
        state=state,
        reason=reason,
        segment=0,
        n_segments=1,
        tick=10,
        t=1.0,
        object_pose=pose,
    )


def test_every_failed_trial_has_a_reason_and_the_summary_keeps_finished_and_failed_apart() -> None:
    scenario = load_scenario(CASE1)  # goal (4, 0, 0)
    tol = SuccessTolerance()

    def trial(state: MissionState, reason: str, truth: tuple[float, float, float]) -> TrialResult:
        rec = TrialRecord(0)
        rec.object_path = [(1.0, *truth)]
        return trial_result(scenario, 0, _status(state, reason, truth), rec, 2.0, None, tol)

    good = trial("done", "", (4.01, 0.0, 0.0))
    # the fleet measured it within the tolerance, the truth is 6 cm off: failed, with a reason
    truth_miss = trial("done", "", (4.06, 0.0, 0.0))
    off = trial("failed", "off_goal: 19.5 cm and +0.000 rad from the goal (...)", (3.805, 0, 0))
    lost = trial("failed", "contact_lost: car 1 bumper 0.120 m off the object", (2.0, 0.3, 0.2))
    assert good.success and good.reason == ""
    assert not truth_miss.success and truth_miss.mission_finished
    assert truth_miss.reason.startswith("off_goal: 6.0 cm and +0.000 rad from the goal on the")
    for t in (truth_miss, off, lost):
        assert t.reason and not t.success
    assert trial_line(truth_miss).startswith("MISSED the goal tolerance: off_goal: 6.0 cm")

    summ = summarise([good, truth_miss, off, lost], tol)
    assert summ["trials"] == 4 and summ["success_rate"] == 0.25
    assert (summ["successful_trials"], summ["finished_trials"], summ["failed_trials"]) == (1, 2, 2)
    assert summ["failure_reasons"] == {"off_goal": 2, "contact_lost": 1}
    # the means over the finished missions are theirs alone (4.01 and 4.06: along +3.5 cm)
    assert summ["finished"]["trials"] == 2
    assert summ["finished"]["mean_along_error_m"] == pytest.approx(0.035)
    assert summ["successful"]["trials"] == 1
    assert summ["successful"]["mean_distance_m"] == pytest.approx(0.01)
    # ... beside the older means over every trial, which mix in the failed ones
    assert summ["mean_error_m"] > 0.5
    lines = summary_lines(summ, tol)
    assert lines[0].startswith("4 trial(s): 1 succeeded (within 0.05 m, 0.1 rad), 2 missions")
    assert "2 failed (not succeeded: off_goal 2, contact_lost 1)" in lines[0]
    assert "over the 2 finished mission(s)" in lines[1] and "+0.0350 m" in lines[1]
    assert lines[2].startswith("  over all 4 trial(s), failed ones included")
    empty = summarise([], tol)
    assert empty["finished_trials"] == 0 and empty["finished"]["mean_distance_m"] is None


def test_a_trial_result_keeps_result_json_s_fields_and_reads_back() -> None:
    import msgspec

    scenario = load_scenario(CASE1)
    rec = TrialRecord(3)
    rec.object_path = [(0.0, 0.0, 0.0, 0.0), (1.0, 4.0, 0.01, 0.0)]
    result = trial_result(scenario, 3, _status("done", "", (4.0, 0.01, 0.0)), rec, 2.0, None)
    entry = result.to_dict()
    # the fields result.json has had, in the order it has written them; unset optionals left out
    assert list(entry)[:10] == [
        "seed",
        "success",
        "reason",
        "final_object_pose",
        "final_error_m",
        "lateral_error_m",
        "heading_error_rad",
        "path_length_m",
        "sim_time_s",
        "wall_time_s",
    ]
    assert "sim_stats" not in entry and "car_starts" not in entry
    assert entry["lateral_error_m"] == pytest.approx(0.01) and entry["path_length_m"] > 3.9
    back = type(result).from_dict(json.loads(json.dumps(entry)))
    assert back == result
    with pytest.raises(msgspec.ValidationError, match="final_error_m"):
        type(result).from_dict({k: v for k, v in entry.items() if k != "final_error_m"})
    # an entry from before mission_finished, scored_on and the measured pose were written
    older = {
        k: v
        for k, v in entry.items()
        if k not in ("mission_finished", "scored_on", "measured_final_object_pose")
    }
    old = type(result).from_dict(older)
    assert old.mission_finished and old.scored_on == "measured"
    assert old.measured_final_object_pose == entry["final_object_pose"]
    assert summarise([old])["finished_trials"] == 1
