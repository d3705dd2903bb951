"""Per-car MPPI control (paper II-C): timed references, batched bicycle dynamics, cost, controller.

torch is used with float32 and, by the caller, one thread per process (``torch.set_num_threads(1)``).
The names below are imported at their first use, so that ``carpush_common.control.params`` (the
controller's parameters, which the onboard adapter reads) loads without torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the names below, for type checkers ("X as X": re-exported on purpose)
    from carpush_common.control.dynamics import BicycleModel as BicycleModel
    from carpush_common.control.mppi import CarController as CarController
    from carpush_common.control.params import MppiParams as MppiParams
    from carpush_common.control.reference import Reference as Reference
    from carpush_common.control.reference import ReferenceSample as ReferenceSample
    from carpush_common.control.reference import SegmentReference as SegmentReference
    from carpush_common.control.reference import TimedReference as TimedReference
    from carpush_common.control.reference import circle_reference as circle_reference
    from carpush_common.control.reference import formation_offsets as formation_offsets

_WHERE = {
    "BicycleModel": "dynamics",
    "CarController": "mppi",
    "MppiParams": "params",
    "Reference": "reference",
    "ReferenceSample": "reference",
    "SegmentReference": "reference",
    "TimedReference": "reference",
    "circle_reference": "reference",
    "formation_offsets": "reference",
}
__all__ = [
    "BicycleModel",
    "CarController",
    "MppiParams",
    "Reference",
    "ReferenceSample",
    "SegmentReference",
    "TimedReference",
    "circle_reference",
    "formation_offsets",
]


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
