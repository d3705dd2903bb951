"""The defaults the docs quote are the code's: each quoted value is compared with the
parameter set's default, to the digits it is written with."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from carpush_common.config import AllocationParams, CarModel, PlannerParams

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS_DOC = (ROOT / "docs" / "scenarios.md").read_text()


def _same(quoted: str, value: Any) -> bool:
    """``quoted`` (as written in a doc) equals ``value`` to the digits written."""
    if quoted in ("true", "false"):
        return value is (quoted == "true")
    if quoted.startswith('"'):
        return bool(quoted.strip('"') == value)
    decimals = len(quoted.split(".")[1]) if "." in quoted else 0
    return abs(float(quoted) - float(value)) <= 0.5 * 10.0**-decimals + 1e-12


def _readme_blocks() -> list[tuple[str, str, str]]:
    """(table, field, quoted value) of docs/scenarios.md's indented TOML examples that give defaults."""
    found = []
    for block in re.findall(r"\(defaults shown\):\n\n((?:    .*\n)+)", SCENARIOS_DOC):
        table = ""
        for line in block.splitlines():
            head = re.match(r"\s+\[(\w+)\]", line)
            field = re.match(r"\s+(\w+) = (\S+)", line)
            if head:
                table = head.group(1)
            elif field:
                found.append((table, field.group(1), field.group(2)))
    return found


QUOTED = _readme_blocks()
OWNERS = {"planner": PlannerParams(), "allocation": AllocationParams()}


def test_the_scenario_doc_quotes_defaults() -> None:
    assert len(QUOTED) >= 6  # the pattern still finds the block


@pytest.mark.parametrize(("table", "field", "quoted"), QUOTED)
def test_documented_planner_and_allocation_defaults_are_the_codes(
    table: str, field: str, quoted: str
) -> None:
    default = getattr(OWNERS[table], field)
    assert _same(quoted, default), (
        f"docs/scenarios.md: [{table}] {field} = {quoted}, code: {default}"
    )


def test_documented_car_fields_are_the_mushr_presets() -> None:
    paragraph = SCENARIOS_DOC.split("Car fields that `[robots]` may override", 1)[1].split(
        "\n\n", 1
    )[0]
    pairs = re.findall(r"`(\w+)` (-?[0-9]+(?:\.[0-9]+)?)", paragraph)
    assert len(pairs) >= 15
    car = CarModel()
    wrong = [(k, v, getattr(car, k)) for k, v in pairs if not _same(v, getattr(car, k))]
    assert not wrong, wrong


def test_architecture_quotes_the_face_change_room() -> None:
    text = (ROOT / "docs" / "architecture.md").read_text()
    quoted = re.findall(r"`face_change_room` \(([-0-9.]+) m\)", text)
    assert quoted and all(_same(q, PlannerParams().face_change_room) for q in quoted)
