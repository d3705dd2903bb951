"""Scenario files: validation names the field; presets and overrides apply."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from carpush_common.config import CAR_PRESETS, load_scenario, scenario_from_dict
from carpush_common.errors import ScenarioError

ROOT = Path(__file__).resolve().parents[1]


def minimal(**sections: object) -> dict[str, object]:
    data: dict[str, object] = {"name": "t"}
    data.update(sections)
    return data


def test_defaults_and_overrides() -> None:
    s = scenario_from_dict(minimal(robots={"count": 3, "max_steer": 0.3, "mu_contact": 0.6}))
    assert s.robots.count == 3
    assert s.robots.car.max_steer == 0.3
    assert s.robots.car.wheelbase == CAR_PRESETS["mushr"].wheelbase
    assert s.robots.mu_contact == 0.6
    assert s.object.size == (0.1, 0.8, 0.1)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        (minimal(robots={"count": 0}), "robots.count"),
        (minimal(object={"mass": -1.0}), "object.mass"),
        (minimal(object={"start": [0, 0]}), "object.start"),
        (minimal(object={"goal": [0, 0, float("nan")]}), "object.goal[2]"),
        (minimal(robots={"wheelbase": "long"}), "robots.wheelbase"),
        (minimal(robots={"model": "tank"}), "robots.model"),
        (minimal(robots={"count": 2.5}), "robots.count"),
        (minimal(arena={"bounds": [1, 0, 0, 1]}), "arena.bounds"),
        (minimal(obstacles=[{"kind": "cone"}]), "obstacles[0].kind"),
        (minimal(obstacles=[{"kind": "circle", "radius": 0}]), "obstacles[0].radius"),
        (minimal(object={"goal": [50.0, 0.0, 0.0]}), "object.goal"),
        (minimal(objekt={}), "objekt"),
        (minimal(object={"colour": "red"}), "object.colour"),
        (minimal(planner={"step": -0.1}), "planner.step"),
        ({"object": {}}, "name"),
        (minimal(robots=3), "robots"),
        (minimal(robots={"model": ["mushr"]}), "robots.model"),
        (minimal(obstacles="box"), "obstacles"),
        (minimal(planner={"max_expansions": 0}), "planner.max_expansions"),
        (minimal(planner={"analytic_every": 0}), "planner.analytic_every"),
        (minimal(planner={"stability": "tight"}), "planner.stability"),
        (minimal(planner={"stability": 1}), "planner.stability"),
        (minimal(allocation={"limit_surface": "sphere"}), "allocation.limit_surface"),
    ],
)
def test_errors_name_the_field(data: dict[str, object], field: str) -> None:
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data)
    assert info.value.field == field, str(info.value)


def test_unknown_robots_field_lists_the_team_fields_too() -> None:
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(minimal(robots={"cuont": 3}))
    assert info.value.field == "robots.cuont"
    for name in ("count", "model", "mu_contact", "max_push_force", "wheelbase"):
        assert name in str(info.value)


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
    bad.write_bytes(b'name = "\xff"\n')
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(bad)


@pytest.mark.parametrize("path", sorted((ROOT / "scenarios").glob("*.toml")), ids=lambda p: p.name)
def test_bundled_scenarios_load(path: Path) -> None:
    scenario = load_scenario(path)
    assert scenario.name == path.stem


def _param_sets() -> list[type]:
    import dataclasses

    # the scenario's sections live in config.py, the components' sets beside their components:
    # every subclass of ParamSet in the core, once every module of the core is imported
    import importlib
    import pkgutil

    import carpush_common
    from carpush_common.params import ParamSet

    for info in pkgutil.walk_packages(carpush_common.__path__, "carpush_common."):
        importlib.import_module(info.name)

    def subclasses(c: type) -> list[type]:
        direct: list[type] = c.__subclasses__()
        return [s for d in direct for s in (d, *subclasses(d))]

    found = [c for c in subclasses(ParamSet) if c.__module__.startswith("carpush_common.")]
    assert all(dataclasses.is_dataclass(c) for c in found)
    assert {"MppiParams", "SimParams", "MissionParams", "CarModel"} <= {c.__name__ for c in found}
    return sorted(set(found), key=lambda c: c.__name__)


@pytest.mark.parametrize("cls", _param_sets(), ids=lambda c: c.__name__)
def test_every_declared_bound_is_checked_on_construction(cls: type) -> None:
    import dataclasses

    bounded = [f for f in dataclasses.fields(cls) if "bound" in f.metadata]
    for f in bounded:
        default = f.default
        bad = (math.nan,) * max(1, len(default)) if isinstance(default, tuple) else math.nan
        if isinstance(default, int) and not isinstance(default, bool):
            bad = -(10**9)
        with pytest.raises(ScenarioError) as info:
            cls(**{f.name: bad})
        assert info.value.field.split("[")[0] == f.name, str(info.value)


def test_config_re_exports_no_component_parameter_set() -> None:
    # each set is imported from its owner: a re-export in config closed import circles
    from carpush_common import config

    for name in ("MppiParams", "SimParams", "MissionParams", "OnboardParams", "EstimatorParams"):
        assert not hasattr(config, name), name


def test_table_values_are_checked_by_the_annotation_not_the_default() -> None:
    # the loader once took a field's type from its default: a tuple[float, ...] defaulting to ()
    # accepted only empty lists, and a nested parameter set was passed on as a raw dict
    from carpush_common.params import from_table
    from carpush_common.sim.params import SimParams, TrialNoise

    sim = from_table(SimParams, "sim", {"speed_scale": [0.8, 1], "noise": {"mu_ground_rel": 0.1}})
    assert sim.speed_scale == (0.8, 1.0)
    assert isinstance(sim.noise, TrialNoise) and sim.noise.mu_ground_rel == 0.1
    with pytest.raises(ScenarioError) as info:
        from_table(SimParams, "sim", {"noise": {"mu_ground_rel": 2.0}})
    assert info.value.field == "sim.noise.mu_ground_rel"
    with pytest.raises(ScenarioError) as info:
        from_table(SimParams, "sim", {"speed_scale": [0.8, "x"]})
    assert info.value.field == "sim.speed_scale[1]"
