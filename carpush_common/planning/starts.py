"""Where the cars start a mission: seeded, collision-free poses anywhere around the object.

:func:`scattered_car_starts` draws, for a trial seed, one rear-axle pose per car whose footprint
centre lies ``distance`` m (a range) from the object's rectangle, at any heading, with the whole
footprint inside the arena and clear of the object, the obstacles and the other cars by
``clearance`` m. The mission then takes the cars from there to their first contacts (CL-CBS,
carpush_common.mission.legs): nobody places them by hand. The same seed gives the same poses.

Frames: world poses (m, m, rad); rear-axle poses for cars, the centre for the object. No I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from carpush_common.clcbs import mushr_config
from carpush_common.clcbs.collision import (
    Footprint,
    box_bounds_clearance,
    box_box_clearance,
    box_disc_clearance,
    footprint_boxes,
)
from carpush_common.clcbs.model import obstacles_to_arrays
from carpush_common.config import Scenario
from carpush_common.errors import ScenarioError
from carpush_common.geometry import FloatArray, Pose

SCATTER_DISTANCE = (2.0, 3.0)  # m, footprint centre to the object's rectangle
SCATTER_CLEARANCE = 0.15  # m kept from the object, the obstacles, the other cars and the walls
SCATTER_ATTEMPTS = 5000  # poses tried per car before the draw gives up
SEED_SALT = 0x5CA7  # the draw's stream differs from the simulator's trial noise of the same seed


def distance_to_rectangle(point: Sequence[float], pose: Pose, size: Sequence[float]) -> float:
    """Distance (m) from ``point`` (x, y) to the rectangle of body extents ``size`` (x, y) centred
    at ``pose``; 0 inside it."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = point[0] - pose[0], point[1] - pose[1]
    qx = abs(c * dx + s * dy) - 0.5 * float(size[0])
    qy = abs(-s * dx + c * dy) - 0.5 * float(size[1])
    return math.hypot(max(qx, 0.0), max(qy, 0.0))


def scattered_car_starts(
    scenario: Scenario,
    seed: int,
    distance: tuple[float, float] = SCATTER_DISTANCE,
    clearance: float = SCATTER_CLEARANCE,
    attempts: int = SCATTER_ATTEMPTS,
) -> FloatArray:
    """Rear-axle start poses ``(N, 3)`` for the scenario's N cars around the object at its start
    (module docstring), drawn from ``seed``. ``distance`` (min, max) m from the object's rectangle
    to each footprint's centre. Raises ScenarioError when the arena has no room for them
    (``attempts`` draws per car)."""
    lo, hi = (float(d) for d in distance)
    if not (0.0 <= lo <= hi and math.isfinite(hi)):
        raise ScenarioError("scatter", f"need 0 <= min <= max distance, got {distance}")
    if clearance < 0.0:
        raise ScenarioError("scatter", f"clearance must be >= 0, got {clearance}")
    cfg = mushr_config(scenario.robots.car)
    fp = Footprint(cfg.length_front, cfg.length_back, cfg.width)
    obj = scenario.object
    obj_box = np.array([*obj.start, 0.5 * obj.size[0], 0.5 * obj.size[1]])
    discs, boxes = obstacles_to_arrays(scenario.obstacles)
    rng = np.random.default_rng([SEED_SALT, seed])
    # centre candidates from the ring's bounding square round the object
    reach = hi + 0.5 * max(obj.size[0], obj.size[1])
    placed: list[FloatArray] = []
    for car in range(scenario.robots.count):
        for _ in range(attempts):
            cx = obj.start[0] + rng.uniform(-reach, reach)
            cy = obj.start[1] + rng.uniform(-reach, reach)
            d = distance_to_rectangle((cx, cy), obj.start, obj.size)
            if not lo <= d <= hi:
                continue
            th = rng.uniform(-math.pi, math.pi)
            pose = np.array([cx - fp.offset * math.cos(th), cy - fp.offset * math.sin(th), th])
            box = footprint_boxes(fp, pose[None, :])
            if float(box_bounds_clearance(box, scenario.bounds)[0]) < clearance:
                continue
            others = np.concatenate(
                [obj_box[None, :], boxes, footprint_boxes(fp, np.array(placed).reshape(-1, 3))]
            )
            if float(box_box_clearance(box, others).min()) < clearance:
                continue
            if len(discs) and float(box_disc_clearance(box, discs).min()) < clearance:
                continue
            placed.append(pose)
            break
        else:
            raise ScenarioError(
                "scatter",
                f"no collision-free start for car {car} {lo}-{hi} m from the object in "
                f"{attempts} draws: the arena {scenario.bounds} has no room for it",
            )
    return np.array(placed)
