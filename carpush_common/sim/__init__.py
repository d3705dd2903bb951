"""MuJoCo simulation of the pushing team: the only part of carpush that imports mujoco.

Importing this package picks the headless EGL backend for offscreen rendering when no display is
available and MUJOCO_GL is unset (MuJoCo reads MUJOCO_GL once, at import).
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not (
    os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
):
    os.environ["MUJOCO_GL"] = "egl"

from carpush_common.sim.mjcf import build_mjcf, build_model, support_grid
from carpush_common.sim.world import (
    Simulator,
    car_poses_for_contacts,
    rear_face_contacts,
)

__all__ = [
    "Simulator",
    "build_mjcf",
    "build_model",
    "car_poses_for_contacts",
    "rear_face_contacts",
    "support_grid",
]
