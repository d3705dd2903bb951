"""carpush config SCENARIO.toml: the scenario with every default filled in, and every other
parameter set the fleet runs with (controller, simulator, mission, trial noise).

The output is itself a scenario file (``carpush config a.toml > b.toml`` runs the same); the
parameter sets a scenario file cannot hold are printed after it as comments, with the flag or
file that changes each."""

from __future__ import annotations

import dataclasses
import re
import sys
from pathlib import Path
from typing import Any

from carpush_common.config import Obstacle, Scenario, load_scenario
from carpush_common.control.drive_adapt import DriveAdaptParams
from carpush_common.control.params import MppiParams
from carpush_common.errors import CarpushError
from carpush_common.mission.params import MissionParams
from carpush_common.planning.pipeline import make_plan
from carpush_common.sim.params import SimParams
from services import transport
from services.launcher import DEFAULT_NOISE


def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


def _obstacle(o: Obstacle) -> dict[str, Any]:
    d: dict[str, Any] = {"kind": o.kind, "center": list(o.center)}
    if o.kind == "circle":
        d["radius"] = o.radius
    else:
        d["size"] = list(o.size)
        d["yaw"] = o.yaw
    return d


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """The scenario as the TOML tables of a scenario file, every field present."""
    robots = {
        "count": s.robots.count,
        "model": s.robots.model,
        "mu_contact": s.robots.mu_contact,
        "max_push_force": s.robots.max_push_force,
        **_plain(s.robots.car),
    }
    out: dict[str, Any] = {
        "name": s.name,
        "object": _plain(s.object),
        "robots": robots,
        "arena": {"bounds": list(s.bounds)},
        "planner": _plain(s.planner),
        "allocation": _plain(s.allocation),
        # the simulated cars' real-car departures: all off by default (docs/real-cars.md)
        "actuation": _plain(s.actuation),
    }
    out["sensing"] = _plain(s.sensing)
    if s.obstacles:
        out["obstacles"] = [_obstacle(o) for o in s.obstacles]
    return out


_FLAT_ARRAY = re.compile(r"\[\n((?:[ ]+[^\n\[\]{}]+,\n)+)\]")


def dump_toml(data: dict[str, Any]) -> str:
    """``data`` as TOML (tomli-w), arrays of plain values on one line."""
    import tomli_w

    def flat(m: re.Match[str]) -> str:
        items = [v.strip().rstrip(",") for v in m.group(1).splitlines()]
        return "[" + ", ".join(items) + "]"

    return _FLAT_ARRAY.sub(flat, tomli_w.dumps(data))


def _commented(title: str, where: str, table: dict[str, Any]) -> list[str]:
    body = dump_toml({title: table}).rstrip().splitlines()
    return [f"# {where}", *(f"# {line}" if line else "#" for line in body), ""]


def render(s: Scenario) -> str:
    text = dump_toml(scenario_to_dict(s))
    lines = [
        f"# {s.name}: every field, defaults filled in (carpush config)",
        "",
        text.rstrip(),
        "",
        "# ---- not part of a scenario file: the fleet's other parameters ----",
        "",
    ]
    lines += _commented(
        "mppi", "car controller (carpush car --samples/--horizon)", _plain(MppiParams())
    )
    lines += _commented(
        "sim", "simulator (carpush sim --period, --planar-cars)", _plain(SimParams())
    )
    lines += _commented(
        "drive",
        "car controller's learned drive and start from rest (carpush car --no-drive-adapt: off)",
        _plain(DriveAdaptParams()),
    )
    lines += _commented(
        "mission", "coordinator (carpush coordinator --lead-time)", _plain(MissionParams())
    )
    noise = dataclasses.asdict(DEFAULT_NOISE)
    lines += _commented("trial_noise", "carpush run / bench trial noise (--no-noise: none)", noise)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = transport.cli_parser("carpush config", __doc__, full=True)
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    args = p.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
        make_plan(scenario)  # a goal inside an obstacle or walled in: the same error as run's
    except CarpushError as err:
        print(f"carpush config: {transport.about_file(args.scenario, err)}", file=sys.stderr)
        return 2
    print(render(scenario))
    return 0


if __name__ == "__main__":
    sys.exit(main())
