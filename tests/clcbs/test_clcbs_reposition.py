"""plan_repositioning: cars in contact with a pushed object move to new contact poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carpush_common.clcbs import mushr_config, plan_repositioning, validate_paths
from carpush_common.clcbs.collision import (
    Footprint,
    box_box_clearance,
    footprint_boxes,
    motion_poses,
)
from carpush_common.clcbs.model import Instance
from carpush_common.clcbs.validate import reconstruct_motion
from carpush_common.config import CarModel, Obstacle
from carpush_common.errors import ClcbsError
from carpush_common.planning.plan import Contact

CAR = CarModel()
OBJ = (2.0, 0.0, 0.0)
SIZE = (0.1, 0.8, 0.1)
OBSTACLE = Obstacle("box", (3.6, 1.0), (0.4, 0.4))
BOUNDS = (-1.0, -2.0, 6.0, 2.0)


def _contact(pt: tuple[float, float], n: tuple[float, float]) -> tuple[float, float, float]:
    return Contact(0, pt, n, 1.0, 0.0).car_pose(OBJ, CAR)


def test_two_cars_move_from_the_rear_face_to_new_contacts() -> None:
    starts = [_contact((-0.05, 0.2), (1.0, 0.0)), _contact((-0.05, -0.2), (1.0, 0.0))]
    # car 0 goes round to the front face (pushing back), car 1 slides to the middle of the rear
    goals = [_contact((0.05, 0.25), (-1.0, 0.0)), _contact((-0.05, 0.0), (1.0, 0.0))]
    plan = plan_repositioning(OBJ, SIZE, (OBSTACLE,), BOUNDS, starts, goals, CAR, time_limit=20.0)
    cfg = mushr_config(CAR)
    assert plan.dt == pytest.approx(cfg.step / cfg.speed)
    fp = Footprint(cfg.length_front, cfg.length_back, cfg.width)
    obj_box = np.array([OBJ[0], OBJ[1], OBJ[2], SIZE[0] / 2, SIZE[1] / 2])
    obst_box = np.array([OBSTACLE.center[0], OBSTACLE.center[1], 0.0, 0.2, 0.2])
    for path, s, g in zip(plan.paths, starts, goals, strict=True):
        assert path.poses.shape == (path.times.shape[0], 3)
        assert path.direction.shape == path.times.shape
        assert np.allclose(np.diff(path.times), plan.dt)
        assert np.allclose(path.poses[0], s) and np.allclose(path.poses[-1][:2], g[:2])
        assert abs(math.remainder(path.poses[-1][2] - g[2], 2 * math.pi)) < 1e-9
        moves = path.direction[path.direction != 0]
        assert moves[0] == -1  # backs away from the object first (maybe after waiting there)
        assert set(np.unique(path.direction)) <= {-1.0, 0.0, 1.0}
        # independent dense check: never into the object by more than 5 mm, never into the
        # obstacle, and away from the two contact moves at least the 3 cm safety margin
        for k in range(1, len(path.poses)):
            kappa, length, slip = reconstruct_motion(tuple(path.poses[k - 1]), tuple(path.poses[k]))
            assert slip < 1e-6 and abs(kappa) <= 1 / cfg.turning_radius + 1e-6
            assert abs(length) <= cfg.step + 1e-9
            boxes = footprint_boxes(
                fp, motion_poses((tuple(path.poses[k - 1]), kappa, length), np.linspace(0, 1, 30))
            )
            to_obj = box_box_clearance(boxes, obj_box).min()
            assert to_obj > -0.005
            assert box_box_clearance(boxes, obst_box).min() > 0.0
            touching = any(
                np.allclose(path.poses[q], c)
                for q in (k - 1, k)
                for c in (path.poses[0], path.poses[-1])
            )
            if not touching:  # neither end of the step is a contact pose
                assert to_obj > cfg.safety_margin - 1e-3
    inst = Instance(
        starts=tuple(starts),
        goals=tuple(goals),
        bounds=BOUNDS,
        boxes=np.array([obj_box, obst_box]),
        touchable=np.array([True, False]),
    )
    assert validate_paths(inst, cfg, [[tuple(p) for p in path.poses] for path in plan.paths]) == []


def test_non_finite_inputs_are_refused_before_the_search() -> None:
    starts = [_contact((-0.05, 0.2), (1.0, 0.0))]
    goals = [_contact((-0.05, -0.2), (1.0, 0.0))]
    bad_start = [(math.nan, 0.0, 0.0)]
    with pytest.raises(ClcbsError, match="car_starts must be finite"):
        plan_repositioning(OBJ, SIZE, (), BOUNDS, bad_start, goals, CAR, time_limit=2.0)
    with pytest.raises(ClcbsError, match="object_pose must be finite"):
        plan_repositioning((2.0, math.inf, 0.0), SIZE, (), BOUNDS, starts, goals, CAR)


def test_a_start_pressing_into_the_object_backs_off_instead_of_being_refused() -> None:
    # a measured contact: car 0 turned 0.05 rad on the rear face, its bumper corner 5.5 mm inside
    # the object (the contact tolerance is 5 mm): it backs off by millimetres, then goes round
    cfg = mushr_config(CAR)
    fp = Footprint(cfg.length_front, cfg.length_back, cfg.width)
    obj_box = np.array([OBJ[0], OBJ[1], OBJ[2], SIZE[0] / 2, SIZE[1] / 2])
    x, y, th = _contact((-0.05, 0.2), (1.0, 0.0))
    x0 = x + 0.01 * math.cos(th + 0.05) - 0.01 * math.cos(th)
    turned = (x0, y, th + 0.05)

    def depth(pose: tuple[float, float, float]) -> float:
        return -float(box_box_clearance(footprint_boxes(fp, np.array([pose])), obj_box)[0])

    pressing = turned
    for _ in range(20):  # along x to 5.5 mm deep (the gap is not 1:1 in x for a turned car)
        pressing = (pressing[0] + 0.5 * (0.0055 - depth(pressing)), y, turned[2])
    assert depth(pressing) == pytest.approx(0.0055, abs=1e-5)
    starts = [pressing, _contact((-0.05, -0.2), (1.0, 0.0))]
    goals = [_contact((0.05, 0.25), (-1.0, 0.0)), _contact((-0.05, -0.2), (1.0, 0.0))]
    plan = plan_repositioning(OBJ, SIZE, (), BOUNDS, starts, goals, CAR, time_limit=20.0)
    path = plan.paths[0]
    assert np.allclose(path.poses[0], pressing) and path.direction[1] == -1.0
    backed = math.dist(path.poses[0][:2], path.poses[1][:2])
    assert 0.0 < backed <= 0.003 and path.poses[1][2] == pytest.approx(pressing[2])
    later = footprint_boxes(fp, path.poses[1:])
    assert box_box_clearance(later, obj_box).min() > -0.005
    assert np.allclose(path.poses[-1][:2], goals[0][:2])
    # every car's path has the extra step: still one step of dt between samples
    for p in plan.paths:
        assert np.allclose(np.diff(p.times), plan.dt)
    assert np.allclose(plan.paths[1].poses[0], plan.paths[1].poses[1])


def test_a_start_deep_in_the_object_is_still_refused() -> None:
    x, y, th = _contact((-0.05, 0.2), (1.0, 0.0))
    deep = (x + 0.05, y, th)  # bumper 5 cm inside: not a contact to back off from
    goals = [_contact((0.05, 0.25), (-1.0, 0.0))]
    with pytest.raises(ClcbsError, match=r"start .* in collision"):
        plan_repositioning(OBJ, SIZE, (), BOUNDS, [deep], goals, CAR, time_limit=5.0)
