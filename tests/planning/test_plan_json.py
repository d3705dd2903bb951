"""plan.json round trip and contact geometry."""

from __future__ import annotations

import json
import math

import numpy as np

from carpush_common.config import CarModel
from carpush_common.planning.plan import Contact, Plan, Segment


def test_round_trip_keeps_every_field() -> None:
    contact = Contact(robot=0, point=(-0.05, 0.2), normal=(1.0, 0.0), f_normal=3.0, f_tangent=-0.5)
    seg = Segment(
        kind="left",
        start_pose=(0.0, 0.0, 0.0),
        end_pose=(1.0, 1.0, 1.5),
        length=2.0,
        radius=1.9,
        twist=(0.3, 0.05, 0.15),
        wrench=(5.0, 0.8, 0.3),
        contacts=(contact,),
    )
    plan = Plan(
        scenario="s",
        r_min_car=1.5,
        r_min_object=1.8,
        segments=(seg,),
        timing={"plan_s": 0.1, "allocate_s": 0.01},
    )
    data = json.loads(plan.to_json())
    assert set(data) >= {
        "scenario",
        "r_min_car",
        "r_min_object",
        "path_length",
        "segments",
        "timing",
    }
    assert data["path_length"] == 2.0
    assert set(data["segments"][0]["contacts"][0]) == {
        "robot",
        "point",
        "normal",
        "f_normal",
        "f_tangent",
    }
    assert Plan.from_dict(data) == plan


def test_car_pose_puts_bumper_on_contact() -> None:
    car = CarModel()
    contact = Contact(robot=0, point=(-0.05, 0.2), normal=(1.0, 0.0), f_normal=1.0, f_tangent=0.0)
    pose = contact.car_pose((2.0, 1.0, math.pi / 2), car)
    bumper = np.array(pose[:2]) + car.bumper_front * np.array(
        [math.cos(pose[2]), math.sin(pose[2])]
    )
    # Object at heading pi/2: object-frame (-0.05, 0.2) is world (2 - 0.2, 1 - 0.05).
    assert np.allclose(bumper, (1.8, 0.95), atol=1e-12)
    assert math.isclose(pose[2], math.pi / 2)
