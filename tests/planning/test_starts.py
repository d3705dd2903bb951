"""Seeded start poses anywhere around the object (carpush_common.planning.starts)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from carpush_common.clcbs import mushr_config
from carpush_common.clcbs.collision import (
    Footprint,
    box_bounds_clearance,
    box_box_clearance,
    box_disc_clearance,
    footprint_boxes,
)
from carpush_common.clcbs.model import obstacles_to_arrays
from carpush_common.config import load_scenario
from carpush_common.errors import ScenarioError
from carpush_common.planning.starts import distance_to_rectangle, scattered_car_starts

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", ["obstacles", "case2", "three_cars_turn"])
def test_scattered_starts_are_seeded_in_range_and_collision_free(name: str) -> None:
    scenario = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    cfg = mushr_config(scenario.robots.car)
    fp = Footprint(cfg.length_front, cfg.length_back, cfg.width)
    obj = scenario.object
    obj_box = np.array([[*obj.start, obj.size[0] / 2, obj.size[1] / 2]])
    discs, boxes = obstacles_to_arrays(scenario.obstacles)
    draws = []
    for seed in range(8):
        starts = scattered_car_starts(scenario, seed)
        assert starts.shape == (scenario.robots.count, 3)
        assert np.array_equal(starts, scattered_car_starts(scenario, seed))  # seeded
        cars = footprint_boxes(fp, starts)
        for i, box in enumerate(cars):
            d = distance_to_rectangle(box[:2], obj.start, obj.size)
            assert 2.0 <= d <= 3.0
            assert box_bounds_clearance(box, scenario.bounds) >= 0.15
            assert box_box_clearance(box, obj_box).min() >= 0.15
            if len(boxes):
                assert box_box_clearance(box, boxes).min() >= 0.15
            if len(discs):
                assert box_disc_clearance(box, discs).min() >= 0.15
            others = np.delete(cars, i, axis=0)
            assert box_box_clearance(box, others).min() >= 0.15
        draws.append(starts)
    # anywhere: the seeds spread the cars round the object and over every heading
    angles = np.concatenate(
        [np.arctan2(s[:, 1] - obj.start[1], s[:, 0] - obj.start[0]) for s in draws]
    )
    headings = np.concatenate([s[:, 2] for s in draws])
    assert np.ptp(angles) > 1.0 and np.ptp(headings) > 3.0
    assert len({tuple(np.round(s[0], 6)) for s in draws}) == len(draws)


def test_an_arena_without_room_is_refused_with_the_reason() -> None:
    scenario = load_scenario(ROOT / "scenarios" / "case1.toml")
    # nowhere 2-3 m from the object inside 2.2 m x 2 m
    small = dataclasses.replace(scenario.object, goal=(1.5, 0.0, 0.0))
    tight = dataclasses.replace(scenario, object=small, bounds=(-1.0, -1.0, 2.2, 1.0))
    with pytest.raises(ScenarioError, match=r"no collision-free start for car 0 2\.0-3\.0 m"):
        scattered_car_starts(tight, 0, attempts=200)
    with pytest.raises(ScenarioError, match="min <= max"):
        scattered_car_starts(scenario, 0, (3.0, 2.0))


def test_distance_to_a_turned_rectangle() -> None:
    # a 0.1 x 0.8 box turned a quarter turn: its long side lies along world x
    pose = (1.0, 2.0, np.pi / 2)
    assert distance_to_rectangle((1.0, 2.0), pose, (0.1, 0.8)) == 0.0
    assert distance_to_rectangle((1.0, 3.0), pose, (0.1, 0.8)) == pytest.approx(0.95)
    assert distance_to_rectangle((2.0, 2.0), pose, (0.1, 0.8)) == pytest.approx(0.6)
