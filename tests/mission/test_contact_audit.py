"""The clearance audit of repositioning moves (carpush_common.mission.contact_audit.audit_repositioning)
on messages made here: it names the ticks where two cars' bodies or a car and the object overlap,
and only inside the moves' time window."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from carpush_common.config import load_scenario
from carpush_common.fleet import messages as msg
from carpush_common.mission.contact_audit import audit_repositioning

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = load_scenario(ROOT / "scenarios" / "reposition.toml")
OBJECT = (0.0, 0.0, 0.0)  # the 0.8 m long face runs along x


def move(car: int, t0: float, t1: float) -> msg.SegmentReference:
    times = np.linspace(t0, t1, 5)
    return msg.SegmentReference(
        car=car,
        mission="m",
        ref_id=car,
        phase="reposition",
        segment=0,
        times=times,
        poses=np.zeros((5, 3)),
        speeds=np.zeros(5),
        curvatures=np.zeros(5),
    )


def world(poses_at: dict[int, list[tuple[float, float, float]]]) -> list[msg.Message]:
    """Ticks 0..K, tick k at 0.1 k + 0.05 s: each car's pose per tick, the object at rest at OBJECT; both cars
    reposition from 0.5 s to 2.5 s."""
    out: list[msg.Message] = [move(0, 0.5, 2.5), move(1, 0.5, 2.5)]
    for tick in range(len(poses_at[0])):
        t = 0.1 * tick + 0.05
        out.append(msg.ObjectState(tick=tick, t=t, pose=OBJECT, twist=(0.0, 0.0, 0.0)))
        for car, poses in poses_at.items():
            out.append(
                msg.CarState(car=car, tick=tick, t=t, pose=poses[tick], speed=0.0, steer=0.0)
            )
    return out


def test_clear_moves_pass_and_end_where_they_ended() -> None:
    a = [(-2.0, -1.0 + 0.01 * k, 0.0) for k in range(31)]
    b = [(2.0, -1.0 + 0.01 * k, 0.0) for k in range(31)]
    audit = audit_repositioning(SCENARIO, world({0: a, 1: b}))
    assert audit.car_overlaps == [] and audit.object_overlaps == []
    assert audit.checked == 16  # ticks 7..22: inside 0.5 + 0.2 < t < 2.5 - 0.2 only
    assert audit.final_poses[0] == a[22] and audit.final_object_pose == OBJECT


def test_cars_touching_each_other_or_driving_into_the_object_are_named() -> None:
    a = [(-2.0, -1.0, 0.0)] * 31
    b = [(2.0, -1.0, 0.0)] * 31
    b[10] = (-1.9, -1.0, 0.0)  # car 1 on car 0
    b[1] = (-1.9, -1.0, 0.0)  # before the moves: not audited
    # car 0 facing +y below the object: its bumper 5 mm into the face is allowed (a bumper
    # arriving on its face), its body 10 cm in is not
    car = SCENARIO.robots.car
    touching = -SCENARIO.object.size[1] / 2 - car.bumper_front + 0.005
    a[12] = (0.0, touching, np.pi / 2)
    a[14] = (0.0, touching + 0.1, np.pi / 2)
    audit = audit_repositioning(SCENARIO, world({0: a, 1: b}))
    assert audit.car_overlaps == [(10, 0, 1)]
    assert audit.object_overlaps == [(14, 0)]


def test_a_mission_without_moves_checks_nothing() -> None:
    poses = [(-2.0, -1.0, 0.0)] * 5
    messages = [m for m in world({0: poses, 1: poses}) if not isinstance(m, msg.SegmentReference)]
    assert audit_repositioning(SCENARIO, messages).checked == 0
