"""The CL-CBS benchmark's instance and solution formats (../shared/reference/clcbs.md).

In those files ``yaw`` is clockwise-positive: the heading vector is ``(cos(-yaw), sin(-yaw))``;
inside carpush headings are counter-clockwise, ``theta = -yaw``. Solutions are written with
``yaw`` in [0, 2 pi), as the reference writes them. Point obstacles become discs of the car
configuration's ``obstacle_radius``; the map spans ``[0, dimx] x [0, dimy]``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from carpush_common.clcbs.config import ClcbsCarConfig
from carpush_common.clcbs.model import Instance, Solution
from carpush_common.errors import ScenarioError
from carpush_common.geometry import Pose, wrap_angle


def yaw_to_theta(yaw: float) -> float:
    """File yaw (clockwise-positive) to a counter-clockwise heading in [-pi, pi)."""
    return wrap_angle(-yaw)


def theta_to_yaw(theta: float) -> float:
    """Counter-clockwise heading to the file's yaw, in [0, 2 pi)."""
    y = (-theta) % (2.0 * math.pi)
    return 0.0 if y >= 2.0 * math.pi - 1e-12 else y


def _finite(where: str, v: Any) -> float:
    """``v`` as a finite float; ScenarioError naming ``where`` otherwise."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ScenarioError(where, f"expected a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ScenarioError(where, f"must be finite, got {v!r}")
    return f


def _pose(where: str, v: Any) -> Pose:
    if not isinstance(v, Sequence) or isinstance(v, str) or len(v) != 3:
        raise ScenarioError(where, f"expected [x, y, yaw], got {v!r}")
    try:
        x, y, yaw = (float(c) for c in v)
    except (TypeError, ValueError):
        raise ScenarioError(where, f"expected three numbers, got {v!r}") from None
    if not all(math.isfinite(c) for c in (x, y, yaw)):
        raise ScenarioError(where, f"must be finite, got {v!r}")
    return (x, y, yaw_to_theta(yaw))


def instance_from_dict(data: Mapping[str, Any], car: ClcbsCarConfig) -> Instance:
    """Validate a parsed benchmark instance and build an :class:`Instance`."""
    if not isinstance(data, Mapping):
        raise ScenarioError("instance", "expected a mapping with 'agents' and 'map'")
    agents = data.get("agents")
    mp = data.get("map")
    if not isinstance(agents, list) or not agents:
        raise ScenarioError("agents", "expected a non-empty list")
    if not isinstance(mp, Mapping):
        raise ScenarioError("map", "expected a mapping with 'dimensions' and 'obstacles'")
    dims = mp.get("dimensions")
    if not isinstance(dims, list) or len(dims) != 2:
        raise ScenarioError("map.dimensions", f"expected [dimx, dimy], got {dims!r}")
    dx, dy = (_finite("map.dimensions", d) for d in dims)
    if not (dx > 0 and dy > 0):
        raise ScenarioError("map.dimensions", f"must be positive, got {dims!r}")
    starts: list[Pose] = []
    goals: list[Pose] = []
    names: list[str] = []
    for i, a in enumerate(agents):
        if not isinstance(a, Mapping):
            raise ScenarioError(f"agents[{i}]", "expected a mapping with start, goal, name")
        for kind, poses in (("start", starts), ("goal", goals)):
            where = f"agents[{i}].{kind}"
            pose = _pose(where, a.get(kind))
            if not (0.0 <= pose[0] <= dx and 0.0 <= pose[1] <= dy):
                # bad input, not an instance without a solution: the map does not hold the car
                raise ScenarioError(
                    where,
                    f"({pose[0]:g}, {pose[1]:g}) lies outside the map [0, {dx:g}] x [0, {dy:g}]",
                )
            poses.append(pose)
        names.append(str(a.get("name", f"agent{i}")))
    if len(set(names)) != len(names):
        raise ScenarioError("agents", "agent names must be unique")
    obs = mp.get("obstacles") or []
    if not isinstance(obs, list):
        raise ScenarioError("map.obstacles", "expected a list of [x, y]")
    discs = []
    for i, o in enumerate(obs):
        if not isinstance(o, list) or len(o) != 2:
            raise ScenarioError(f"map.obstacles[{i}]", f"expected [x, y], got {o!r}")
        where = f"map.obstacles[{i}]"
        discs.append((_finite(where, o[0]), _finite(where, o[1]), car.obstacle_radius))
    return Instance(
        starts=tuple(starts),
        goals=tuple(goals),
        bounds=(0.0, 0.0, dx, dy),
        discs=np.array(discs, dtype=float).reshape(-1, 3),
        names=tuple(names),
    )


def solution_to_text(solution: Solution, instance: Instance, car: ClcbsCarConfig) -> str:
    """The solution file's text: statistics and one schedule per agent (full float precision).

    The statistics are the reference's four (cost, makespan, flowtime, runtime) and carpush's
    own: ``lower_bound`` and ``focal_weight`` (the high level's guarantee ``cost <= focal_weight
    * lower_bound``), ``high_level_expanded`` and ``cpu_time`` (CPU seconds of the search)."""
    lines = [
        "statistics:",
        f"  cost: {solution.cost!r}",
        f"  makespan: {solution.makespan(car.step)!r}",
        f"  flowtime: {solution.flowtime(car.step)!r}",
        f"  runtime: {solution.runtime!r}",
        f"  lower_bound: {solution.lower_bound!r}",
        f"  focal_weight: {solution.focal_weight!r}",
        f"  high_level_expanded: {solution.high_level_expanded}",
        f"  cpu_time: {solution.cpu_time!r}",
        "schedule:",
    ]
    for name, path in zip(instance.names, solution.paths, strict=True):
        lines.append(f"  {name}:")
        for t, (x, y, th) in enumerate(path.poses):
            lines.append(f"    - x: {float(x)!r}")
            lines.append(f"      y: {float(y)!r}")
            lines.append(f"      yaw: {theta_to_yaw(th)!r}")
            lines.append(f"      t: {t}")
    return "\n".join(lines) + "\n"


def schedule_from_dict(
    data: Mapping[str, Any], instance: Instance
) -> tuple[list[list[Pose]], list[list[int]], dict[str, Any]]:
    """Per instance agent (in order): poses and steps from a solution mapping, plus its
    statistics. Agents missing from the schedule get empty lists; reference files name agents
    ``agent0``, ``agent1``... by index, which is matched when the names differ."""
    if not isinstance(data, Mapping) or not isinstance(data.get("schedule"), Mapping):
        raise ScenarioError("schedule", "expected a mapping of agent name to a list of states")
    sched = data["schedule"]
    poses: list[list[Pose]] = []
    times: list[list[int]] = []
    for i, name in enumerate(instance.names):
        states = sched.get(name, sched.get(f"agent{i}"))
        if states is None:
            poses.append([])
            times.append([])
            continue
        if not isinstance(states, list):
            raise ScenarioError(f"schedule.{name}", "expected a list of states")
        ps, ts = [], []
        for k, s in enumerate(states):
            where = f"schedule.{name}[{k}]"
            try:
                x, y, yaw, t = (s[c] for c in ("x", "y", "yaw", "t"))
                ts.append(int(t))
            except (KeyError, TypeError, ValueError, OverflowError):
                raise ScenarioError(where, f"expected x, y, yaw, t; got {s!r}") from None
            ps.append((_finite(where, x), _finite(where, y), yaw_to_theta(_finite(where, yaw))))
        poses.append(ps)
        times.append(ts)
    stats = data.get("statistics") or {}
    return poses, times, dict(stats) if isinstance(stats, Mapping) else {}


def significant_digit_rounding(paths: Sequence[Sequence[Pose]], digits: int) -> tuple[float, float]:
    """The largest rounding error (m, rad) of positions and file yaws written with ``digits``
    significant digits: half a unit in the last digit of the largest coordinate in ``paths``
    (e.g. 5e-4 m for 6 digits and coordinates of 100-999 m), and of a yaw in [0, 2 pi)."""
    largest = max((max(abs(p[0]), abs(p[1])) for ps in paths for p in ps), default=0.0)
    lead = math.floor(math.log10(largest)) + 1 if largest >= 1.0 else 1
    return 0.5 * 10.0 ** (lead - digits), 0.5 * 10.0 ** (1 - digits)


def load_yaml(path: str | Path) -> Any:
    """Parse a YAML file; errors name the file."""
    p = Path(path)
    try:
        return yaml.load(p.read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except OSError as err:
        raise ScenarioError(str(p), f"cannot read: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise ScenarioError(str(p), f"not valid YAML: {err}") from None


def load_instance(path: str | Path, car: ClcbsCarConfig) -> Instance:
    """Read a benchmark instance file."""
    return instance_from_dict(load_yaml(path), car)
