"""The Foxglove layout for carpush recordings and the live view, in the Foxglove app's own layout
file format (what "Export layout" writes and "Import layout" reads): ``configById`` (each panel's
settings under an id ``Type!suffix``), ``layout`` (the split tree: a panel id, or ``first`` /
``second`` / ``direction`` / ``splitPercentage``), ``globalVariables``, ``userNodes``,
``playbackConfig``. Plots name the decoded channels of :mod:`services.foxglove_channels`."""

from __future__ import annotations

from typing import Any

LayoutTree = str | dict[str, Any]
PANEL_TYPES = ("3D", "Plot", "StateTransitions", "RawMessages")


def _plot(title: str, series: list[tuple[str, str]]) -> dict[str, Any]:
    return {
        "title": title,
        "paths": [
            {"value": value, "label": label, "enabled": True, "timestampMethod": "receiveTime"}
            for value, label in series
        ],
        "showLegend": True,
        "legendDisplay": "floating",
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "isSynced": True,
        "xAxisVal": "timestamp",
    }


def _split(direction: str, parts: list[LayoutTree], percentages: list[float]) -> LayoutTree:
    """Nested binary splits of ``parts`` with the first part's share of each split (%)."""
    if len(parts) == 1:
        return parts[0]
    return {
        "first": parts[0],
        "second": _split(direction, parts[1:], percentages[1:]),
        "direction": direction,
        "splitPercentage": percentages[0],
    }


def layout(cars: int) -> dict[str, Any]:
    """The layout for a fleet of ``cars`` cars: the 3D scene; the object's pose; every car's
    measured and commanded speed; every car's tracking error; the mission state; the mission
    status and e-stop messages."""
    if cars < 1:
        raise ValueError(f"a layout needs at least one car, got {cars}")
    config: dict[str, dict[str, Any]] = {
        "3D!scene": {
            "title": "scene: arena, object, cars, planned path, contact forces",
            "followTf": "world",
            "followMode": "follow-none",
            "topics": {"/scene": {"visible": True}},
            "layers": {
                "grid": {
                    "layerId": "foxglove.Grid",
                    "visible": True,
                    "frameId": "world",
                    "size": 10,
                }
            },
        },
        "Plot!object": _plot(
            "object pose (m, rad)",
            [(f"/object/state.pose[{i}]", name) for i, name in enumerate(("x", "y", "theta"))],
        ),
        "Plot!speeds": _plot(
            "car speed: measured and commanded (m/s)",
            [(f"/car/{i}/state.speed", f"car {i}") for i in range(cars)]
            + [(f"/car/{i}/cmd.speed", f"car {i} command") for i in range(cars)],
        ),
        "Plot!tracking": _plot(
            "car tracking error (m)",
            [(f"/car/{i}/status.tracking_error_m", f"car {i}") for i in range(cars)],
        ),
        "StateTransitions!mission": {
            "title": "mission state",
            "paths": [
                {
                    "value": "/mission/status.state",
                    "label": "mission",
                    "timestampMethod": "receiveTime",
                }
            ],
            "isSynced": True,
        },
        "RawMessages!status": {"title": "mission status", "topicPath": "/mission/status"},
        "RawMessages!estop": {"title": "e-stops", "topicPath": "/estop"},
    }
    side = _split(
        "column",
        [
            "Plot!object",
            "Plot!speeds",
            "Plot!tracking",
            "StateTransitions!mission",
            _split("row", ["RawMessages!status", "RawMessages!estop"], [50.0]),
        ],
        [20.0, 25.0, 33.3, 50.0],
    )
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "linkedGlobalVariables": [],
        "playbackConfig": {"speed": 1.0},
        "layout": {
            "first": "3D!scene",
            "second": side,
            "direction": "row",
            "splitPercentage": 60.0,
        },
    }


def panel_ids(tree: LayoutTree) -> list[str]:
    """The panel ids at the leaves of a layout tree, left to right."""
    if isinstance(tree, str):
        return [tree]
    return panel_ids(tree["first"]) + panel_ids(tree["second"])
