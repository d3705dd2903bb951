"""No function in the core or the services longer than one person holds in their head.

pyproject.toml's ``[tool.carpush.shape]`` sets the limits (lines per function, McCabe complexity)
and lists the functions still over them, each as ``"path::qualified.name lines=N complexity=C"``
with its size when it was listed. A new function over a limit fails; so does a listed one that
grew, or one that is back within the limits (take it off the list: it only shrinks).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from benchmarks.code_shape import function_shapes

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "carpush_common"
HELD = (CORE, ROOT / "services")  # the folders the limits hold for


def _settings() -> tuple[int, int, dict[str, tuple[int, int]]]:
    table = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["carpush"]["shape"]
    listed: dict[str, tuple[int, int]] = {}
    for entry in table["exceptions"]:
        where, lines, complexity = entry.split()
        listed[where] = (
            int(lines.removeprefix("lines=")),
            int(complexity.removeprefix("complexity=")),
        )
    return table["max_lines"], table["max_complexity"], listed


def test_function_shapes_are_measured() -> None:
    shapes = {s.where: s for s in function_shapes(CORE / "geometry.py")}
    assert shapes, "no function found"
    assert all(s.lines >= 1 and s.complexity >= 1 for s in shapes.values())


def test_no_function_over_the_limits_unless_listed() -> None:
    max_lines, max_complexity, listed = _settings()
    over: list[str] = []
    grew: list[str] = []
    seen: set[str] = set()
    for path in sorted(p for folder in HELD for p in folder.rglob("*.py")):
        for s in function_shapes(path):
            if s.lines <= max_lines and s.complexity <= max_complexity:
                continue
            seen.add(s.where)
            if s.where not in listed:
                over.append(f"{s.where} lines={s.lines} complexity={s.complexity}")
            elif s.lines > listed[s.where][0] or s.complexity > listed[s.where][1]:
                grew.append(f"{s.where}: listed at {listed[s.where]}, now {s.lines, s.complexity}")
    assert not over, f"over {max_lines} lines or complexity {max_complexity}: {over}"
    assert not grew, f"listed functions grew: {grew}"
    stale = sorted(set(listed) - seen)
    assert not stale, f"within the limits now, take them off [tool.carpush.shape]: {stale}"
