"""Per-car MPPI control (paper II-C): timed references, batched bicycle dynamics, cost, controller.

torch is used with float32 and, by the caller, one thread per process (``torch.set_num_threads(1)``).
"""

from carpush_common.control.dynamics import BicycleModel
from carpush_common.control.mppi import CarController
from carpush_common.control.reference import (
    Reference,
    ReferenceSample,
    SegmentReference,
    TimedReference,
    circle_reference,
    formation_offsets,
)

__all__ = [
    "BicycleModel",
    "CarController",
    "Reference",
    "ReferenceSample",
    "SegmentReference",
    "TimedReference",
    "circle_reference",
    "formation_offsets",
]
