"""The pose sensor between the simulator and the fleet: noise, latency, rate, dropouts, presets."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest

from carpush_common.config import (
    SENSING_PRESETS,
    SensingParams,
    scenario_from_dict,
    sensing_preset,
)
from carpush_common.errors import ScenarioError
from carpush_common.sim.sensing import PoseSensor, SensingError

SPEED = 0.3  # m/s along x, the push speed


def _moving(t: float) -> np.ndarray:
    """Two bodies: one driving along x at SPEED, one turning at 0.5 rad/s in place."""
    return np.array([[SPEED * t, 1.0, 0.0], [0.0, 0.0, 0.5 * t]])


def _run(params: SensingParams, seed: int = 0, period: float = 0.05, steps: int = 200):
    s = PoseSensor(params, 2, seed)
    times = np.arange(steps) * period
    return times, np.array([s.observe(float(t), _moving(float(t))) for t in times]), s


def test_ideal_is_the_truth() -> None:
    times, out, _ = _run(SENSING_PRESETS["ideal"])
    truth = np.array([_moving(t) for t in times])
    truth[..., 2] = (truth[..., 2] + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(out, truth, atol=1e-12)


@pytest.mark.parametrize("latency", [0.0, 0.05, 0.1, 0.13])
def test_latency_in_sim_time(latency: float) -> None:
    times, out, _ = _run(SensingParams(latency=latency, rate=100.0))
    # the newest 100 Hz sample at or before t - latency, of a pose moving at SPEED
    sample_t = np.maximum(np.floor((times - latency) * 100.0 + 1e-9) / 100.0, 0.0)
    np.testing.assert_allclose(out[:, 0, 0], SPEED * sample_t, atol=1e-9)


def test_rate_holds_samples_between_ticks() -> None:
    times, out, _ = _run(SensingParams(rate=30.0), period=0.01, steps=100)
    sample_t = np.floor(times * 30.0 + 1e-9) / 30.0
    np.testing.assert_allclose(out[:, 0, 0], SPEED * sample_t, atol=1e-9)
    assert len(np.unique(out[:, 0, 0])) == len(np.unique(sample_t))


def test_noise_has_the_configured_spread_and_no_bias() -> None:
    p = SensingParams(position_std=0.02, heading_std=0.03, rate=0.0)
    s = PoseSensor(p, 1, seed=3)
    err = np.array([s.observe(0.05 * k, np.zeros((1, 3)))[0] for k in range(4000)])
    assert np.std(err[:, 0]) == pytest.approx(0.02, rel=0.05)
    assert np.std(err[:, 1]) == pytest.approx(0.02, rel=0.05)
    assert np.std(err[:, 2]) == pytest.approx(0.03, rel=0.05)
    assert np.abs(err.mean(axis=0)).max() < 0.002
    # white: successive samples uncorrelated
    assert abs(np.corrcoef(err[:-1, 0], err[1:, 0])[0, 1]) < 0.06


def test_correlated_noise_wanders_slowly_with_the_same_spread() -> None:
    p = SensingParams(position_std=0.02, rate=0.0, correlation_time=0.5)
    s = PoseSensor(p, 1, seed=4)
    err = np.array([s.observe(0.05 * k, np.zeros((1, 3)))[0, 0] for k in range(10000)])
    assert np.std(err) == pytest.approx(0.02, rel=0.1)
    assert np.corrcoef(err[:-1], err[1:])[0, 1] == pytest.approx(math.exp(-0.05 / 0.5), abs=0.025)


def test_dropouts_hold_the_last_measurement() -> None:
    p = SensingParams(position_std=0.001, rate=0.0, dropout=0.3)
    _, out, s = _run(p, steps=2000)
    assert s.dropped / s.samples == pytest.approx(0.3, abs=0.03)
    repeats = np.mean(np.all(out[1:, 0] == out[:-1, 0], axis=1))
    assert repeats == pytest.approx(0.3, abs=0.04)  # a lost sample repeats the previous one


def test_same_seed_same_measurements_and_seeds_differ() -> None:
    p = SENSING_PRESETS["vision"]
    a = _run(p, seed=7)[1]
    b = _run(p, seed=7)[1]
    c = _run(p, seed=8)[1]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    s = PoseSensor(SensingParams(position_std=0.01, rate=0.0), 1, 7)
    first = s.observe(0.5, np.zeros((1, 3)))
    np.testing.assert_array_equal(s.observe(0.5, np.zeros((1, 3))), first)  # asked again
    s = PoseSensor(p, 2, 7)
    s.observe(0.0, _moving(0.0))
    s.reset(7)  # a reset starts over exactly
    np.testing.assert_array_equal(
        np.array([s.observe(0.05 * k, _moving(0.05 * k)) for k in range(200)]), a
    )


def test_twist_from_delivered_samples() -> None:
    s = PoseSensor(SensingParams(rate=100.0, latency=0.01), 2)
    for k in range(40):
        s.observe(0.05 * k, _moving(0.05 * k))
    assert s.twist(0) == pytest.approx((SPEED, 0.0, 0.0), abs=1e-9)
    assert s.twist(1) == pytest.approx((0.0, 0.0, 0.5), abs=1e-9)


def test_headings_interpolate_the_short_way_across_pi() -> None:
    s = PoseSensor(SensingParams(rate=100.0, latency=0.025), 1)
    s.observe(0.0, [[0.0, 0.0, math.pi - 0.01]])
    out = s.observe(0.05, [[0.0, 0.0, -math.pi + 0.01]])  # turned by +0.02 rad across pi
    # the sample at 0.02 s, 40 % of the way: pi - 0.002, not a swing through zero
    assert out[0, 2] == pytest.approx(math.pi - 0.002, abs=1e-9)


def test_bad_input_is_a_sensing_error() -> None:
    s = PoseSensor(SENSING_PRESETS["mocap"], 2)
    with pytest.raises(SensingError, match="finite"):
        s.observe(0.0, [[math.nan, 0.0, 0.0], [0.0, 0.0, 0.0]])
    with pytest.raises(SensingError, match=r"\(2, 3\)"):
        s.observe(0.0, [[0.0, 0.0, 0.0]])
    s.observe(1.0, _moving(1.0))
    with pytest.raises(SensingError, match="before"):
        s.observe(0.5, _moving(0.5))


def test_presets_and_scenario_table() -> None:
    mocap, vision = SENSING_PRESETS["mocap"], SENSING_PRESETS["vision"]
    assert (mocap.position_std, mocap.heading_std, mocap.latency, mocap.rate) == (
        0.001,
        0.005,
        0.01,
        100.0,
    )
    assert (vision.position_std, vision.heading_std, vision.latency, vision.rate) == (
        0.02,
        0.03,
        0.05,
        30.0,
    )
    assert scenario_from_dict({"name": "x"}).sensing == mocap  # the default
    sc = scenario_from_dict({"name": "x", "sensing": {"preset": "vision", "latency": 0.1}})
    assert sc.sensing.preset == "vision" and sc.sensing.latency == 0.1
    assert sc.sensing.position_std == 0.02
    assert sensing_preset("mocap", latency=0.05).latency == 0.05
    with pytest.raises(ScenarioError, match=r"sensing\.preset"):
        scenario_from_dict({"name": "x", "sensing": {"preset": "lidar"}})
    with pytest.raises(ScenarioError, match=r"sensing\.dropout"):
        scenario_from_dict({"name": "x", "sensing": {"dropout": 1.5}})
    with pytest.raises(ScenarioError, match=r"sensing\.colour"):
        scenario_from_dict({"name": "x", "sensing": {"colour": 1}})


# ---------------------------------------------------------------------------------------------
# faults of a real stream: pauses, jumps, swapped identities


def _three(t: float) -> np.ndarray:
    """Two cars driving along x (1 m apart) and the object between them."""
    return np.array([[SPEED * t, 0.5, 0.0], [SPEED * t, -0.5, 0.0], [SPEED * t + 0.4, 0.0, 0.0]])


def _observe(params: SensingParams, seed: int = 3, steps: int = 300, period: float = 0.05):
    s = PoseSensor(params, 3, seed)
    times = np.arange(steps) * period
    out, stamps = [], []
    for t in times:
        out.append(s.observe(float(t), _three(float(t))))
        stamps.append(s.stamps())
    return times, np.array(out), np.array(stamps), s


def test_pauses_per_trial_hold_the_pose_and_its_stamp_and_are_reproducible() -> None:
    p = SensingParams(rate=20.0, pause_count=2, pause_min=1.0, pause_max=2.0, events_until=12.0)
    times, out, stamps, s = _observe(p)
    pauses = [e for e in s.events if e.kind == "pause"]
    assert len(pauses) == 2
    for e in pauses:
        assert 2.0 <= e.start <= 12.0 and 1.0 <= e.end - e.start <= 2.0
        (b,) = e.bodies
        inside = (times > e.start + 0.05) & (times < e.end)
        # the stamp stops at the pause's start, the pose with it (the stream froze)
        assert np.all(stamps[inside, b] <= e.start)
        assert np.all(out[inside, b] == out[np.argmax(inside), b])
        after = times > max(f.end for f in pauses if f.bodies == e.bodies) + 0.05
        assert np.all(times[after] - stamps[after, b] < 0.06)  # fresh again
    assert s.paused > 0
    # the same seed draws the same faults, and the noise of a trial does not change with them
    assert _observe(p)[3].events == s.events
    noisy = SensingParams(rate=20.0, position_std=0.01)
    a = _observe(noisy)[1]
    b = _observe(dataclasses_replace(noisy, pause_count=2, events_from=30.0, events_until=30.0))[1]
    np.testing.assert_array_equal(a, b)  # pauses drawn after the run: nothing else differs


def dataclasses_replace(p: SensingParams, **kw: Any) -> SensingParams:
    import dataclasses

    return dataclasses.replace(p, **kw)


@pytest.mark.parametrize("target", ["object", "car", "all"])
def test_a_pause_hits_the_bodies_its_target_names(target: str) -> None:
    p = SensingParams(pause_count=5, pause_target=target, events_until=10.0)
    s = PoseSensor(p, 3, 1)
    bodies: dict[str, set[tuple[int, ...]]] = {
        "object": {(2,)},
        "all": {(0, 1, 2)},
        "car": {(0,), (1,)},
    }
    expected = bodies[target]
    assert {e.bodies for e in s.events} <= expected and len(s.events) == 5


def test_the_mocap_lab_preset_pauses_at_the_measured_rate() -> None:
    p = SENSING_PRESETS["mocap-lab"]
    assert p.pause_rate * 55 * 60 == pytest.approx(15.0)
    assert (p.pause_min, p.pause_max) == (3.4, 6.4)
    long = dataclasses_replace(p, events_from=0.0, events_until=55 * 60 * 20.0)
    n = len(PoseSensor(long, 3, 0).events)
    assert 15 * 20 * 0.8 < n < 15 * 20 * 1.2  # 300 expected in 20 x 55 minutes


def test_jumps_and_swaps_offset_and_exchange_the_measurements() -> None:
    p = SensingParams(jump_rate=0.2, jump_size=0.4, jump_duration=0.2, events_until=20.0)
    times, out, _, s = _observe(p)
    jumps = [e for e in s.events if e.kind == "jump"]
    assert jumps
    e = jumps[0]
    k = int(np.argmax(times >= e.start + 1e-9))
    (b,) = e.bodies
    truth = _three(float(times[k]))
    assert math.dist(out[k, b, :2], truth[b, :2]) == pytest.approx(0.4, abs=1e-9)
    swaps = SensingParams(swap_rate=0.3, swap_duration=1.0, events_until=20.0)
    times, out, _, s = _observe(swaps)
    e = next(e for e in s.events if e.kind == "swap")
    k = int(np.argmax(times >= e.start + 1e-9))
    i, j = e.bodies
    assert 2 not in e.bodies  # the object is never swapped with a car
    truth = _three(float(times[k]))
    np.testing.assert_allclose(out[k, i], truth[j], atol=1e-9)


def test_fault_parameters_are_checked_naming_the_field() -> None:
    with pytest.raises(ScenarioError, match="pause_target"):
        SensingParams(pause_target="cars")
    with pytest.raises(ScenarioError, match="pause_max"):
        SensingParams(pause_min=3.0, pause_max=2.0)
    with pytest.raises(ScenarioError, match="pause_count"):
        scenario_from_dict({"name": "x", "sensing": {"pause_count": 1.5}})
    sc = scenario_from_dict({"name": "x", "sensing": {"preset": "mocap-lab", "pause_count": 2}})
    assert sc.sensing.pause_count == 2 and sc.sensing.preset == "mocap-lab"


@pytest.mark.parametrize("target", ["object", "any"])
def test_pauses_never_overlap(target: str) -> None:
    """Pauses drawn close together (of one body or of several) come one after the other, the
    stream back for PAUSE_GAP s between them: no blackout longer than one drawn pause."""
    from carpush_common.sim.sensing import PAUSE_GAP, draw_events

    p = SensingParams(pause_count=4, pause_target=target, events_until=3.0)
    for seed in range(20):
        pauses = [e for e in draw_events(p, 3, seed) if e.kind == "pause"]
        assert len(pauses) == 4
        for a, b in itertools.pairwise(pauses):
            assert b.start >= a.end + PAUSE_GAP - 1e-9
        assert all(p.pause_min <= e.end - e.start <= p.pause_max for e in pauses)
