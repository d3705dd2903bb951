"""The code's shape: how many functions of a folder exceed a size, how large its classes and files
are. ``python -m benchmarks.code_shape [FOLDER ...]`` (default: the core and the services) prints
it; ``tests/test_code_shape.py`` holds the core to pyproject.toml's limits with the same counts.

Lines count a function's whole text (signature, docstring, nested functions); complexity is
McCabe's (PyCQA's mccabe); parameters leave out ``self`` and ``cls``.
"""

from __future__ import annotations

import argparse
import ast
from dataclasses import dataclass
from pathlib import Path

import mccabe

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class FunctionShape:
    """One function: ``where`` is ``path::Class.name`` (path relative to the repository)."""

    where: str
    lines: int
    complexity: int
    parameters: int


def _complexities(tree: ast.Module) -> dict[int, int]:
    """McCabe complexity by the line of each function's ``def``."""
    visitor = mccabe.PathGraphingAstVisitor()
    visitor.preorder(tree, visitor)
    return {graph.lineno: graph.complexity() for graph in visitor.graphs.values()}


def _parameters(args: ast.arguments) -> int:
    names = [a.arg for a in (*args.posonlyargs, *args.args, *args.kwonlyargs)]
    return len(names) - (1 if names and names[0] in ("self", "cls") else 0)


def function_shapes(path: Path, root: Path = ROOT) -> list[FunctionShape]:
    """Every function and method of one file, nested ones included, named from ``root``."""
    tree = ast.parse(path.read_text())
    complexity = _complexities(tree)
    rel = path.resolve().relative_to(root).as_posix()
    shapes: list[FunctionShape] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")
            elif isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = (child.end_lineno or child.lineno) - child.lineno + 1
                name = f"{prefix}{child.name}"
                shapes.append(
                    FunctionShape(
                        f"{rel}::{name}",
                        lines,
                        complexity.get(child.lineno, 1),
                        _parameters(child.args),
                    )
                )
                visit(child, f"{name}.")
            else:
                visit(child, prefix)

    visit(tree, "")
    return shapes


def class_lines(path: Path, root: Path = ROOT) -> dict[str, int]:
    """Lines of each class of one file, by ``path::Class`` from ``root``."""
    rel = path.resolve().relative_to(root).as_posix()
    tree = ast.parse(path.read_text())
    return {
        f"{rel}::{n.name}": (n.end_lineno or n.lineno) - n.lineno + 1
        for n in ast.walk(tree)
        if isinstance(n, ast.ClassDef)
    }


def summary(folder: Path) -> list[str]:
    """The counts of one folder (of any checkout: names are from its parent), as lines to print."""
    root = folder.parent
    files = sorted(folder.rglob("*.py"))
    shapes = [s for f in files for s in function_shapes(f, root)]
    classes = {k: v for f in files for k, v in class_lines(f, root).items()}
    sizes = sorted(((len(f.read_text().splitlines()), f) for f in files), reverse=True)
    longest = max(shapes, key=lambda s: s.lines)
    out = [
        f"{folder.name}: {len(shapes)} functions; over 100 lines "
        f"{sum(s.lines > 100 for s in shapes)}, over complexity 10 "
        f"{sum(s.complexity > 10 for s in shapes)}, over 25 "
        f"{sum(s.complexity > 25 for s in shapes)}, more than 5 parameters "
        f"{sum(s.parameters > 5 for s in shapes)}",
        f"  longest function: {longest.where} ({longest.lines} lines)",
    ]
    out += [f"  class {k}: {v} lines" for k, v in sorted(classes.items(), key=lambda c: -c[1])[:3]]
    out += [f"  file {f.relative_to(root)}: {n} lines" for n, f in sizes[:3]]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="*", type=Path, help="default: carpush_common services")
    args = parser.parse_args()
    for folder in args.folders or [ROOT / "carpush_common", ROOT / "services"]:
        print("\n".join(summary(folder.resolve())))


if __name__ == "__main__":
    main()
