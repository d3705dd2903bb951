"""CL-CBS: multi-car path finding for car-like robots (Wen, Liu & Li 2022), with exact swept
collision checks, for repositioning the pushing cars and for the CL-CBS benchmark.

Public API:

- :func:`plan_repositioning` -> :class:`RepositioningPlan` (the coordinator's call)
- :func:`solve` (an :class:`Instance` and a :class:`ClcbsCarConfig`) -> :class:`Solution`
- :func:`validate_paths` -> list of :class:`Violation`
- configuration: :class:`ClcbsCarConfig`, :class:`ClcbsSearchParams`, :data:`BENCHMARK`,
  :func:`mushr_config`, :func:`mushr_search_params`
- benchmark formats: :mod:`carpush_common.clcbs.formats`
"""

from carpush_common.clcbs.cbs import check_solvable, find_conflict, solve
from carpush_common.clcbs.config import (
    BENCHMARK,
    ClcbsCarConfig,
    ClcbsSearchParams,
    car_config_from_dict,
    load_car_config,
    mushr_config,
    mushr_search_params,
)
from carpush_common.clcbs.lowlevel import AgentTask
from carpush_common.clcbs.model import Constraint, Instance, Solution, TimedPath
from carpush_common.clcbs.reposition import CarTimedPath, RepositioningPlan, plan_repositioning
from carpush_common.clcbs.validate import Violation, validate_paths

__all__ = [
    "BENCHMARK",
    "AgentTask",
    "CarTimedPath",
    "ClcbsCarConfig",
    "ClcbsSearchParams",
    "Constraint",
    "Instance",
    "RepositioningPlan",
    "Solution",
    "TimedPath",
    "Violation",
    "car_config_from_dict",
    "check_solvable",
    "find_conflict",
    "load_car_config",
    "mushr_config",
    "mushr_search_params",
    "plan_repositioning",
    "solve",
    "validate_paths",
]
