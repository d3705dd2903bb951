"""MuJoCo simulation of the pushing team: the only part of carpush that imports mujoco.

Importing this package picks the headless EGL backend for offscreen rendering when no display is
available and MUJOCO_GL is unset (MuJoCo reads MUJOCO_GL once, at import). The names below are
imported at their first use, so that ``carpush_common.sim.params`` (the simulator's parameters)
loads without mujoco.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

if "MUJOCO_GL" not in os.environ and not (
    os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
):
    os.environ["MUJOCO_GL"] = "egl"

if TYPE_CHECKING:  # the names below, for type checkers ("X as X": re-exported on purpose)
    from carpush_common.sim.mjcf import build_mjcf as build_mjcf
    from carpush_common.sim.mjcf import build_model as build_model
    from carpush_common.sim.mjcf import support_grid as support_grid
    from carpush_common.sim.params import SimParams as SimParams
    from carpush_common.sim.params import TrialNoise as TrialNoise
    from carpush_common.sim.world import Simulator as Simulator
    from carpush_common.sim.world import car_poses_for_contacts as car_poses_for_contacts
    from carpush_common.sim.world import rear_face_contacts as rear_face_contacts

_WHERE = {
    "Simulator": "world",
    "build_mjcf": "mjcf",
    "build_model": "mjcf",
    "car_poses_for_contacts": "world",
    "rear_face_contacts": "world",
    "support_grid": "mjcf",
    "SimParams": "params",
    "TrialNoise": "params",
}
__all__ = [
    "SimParams",
    "Simulator",
    "TrialNoise",
    "build_mjcf",
    "build_model",
    "car_poses_for_contacts",
    "rear_face_contacts",
    "support_grid",
]


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
