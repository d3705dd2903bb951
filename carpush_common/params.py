"""Parameter sets: each field declared once, with its bounds, and loaded by its annotation.

A parameter set is a frozen dataclass deriving from :class:`ParamSet`. A field's bounds are
declared with its default (``timestep: float = param(0.005, ge=1e-4, le=0.02)``); ``ParamSet``
checks every declared bound on construction (a tuple field's bound applies to each entry) and
then calls the set's :meth:`ParamSet.validate` for the checks that relate several fields.
:func:`from_table` builds a set from a TOML table, checking each value against the type of the
field's annotation (``int``, ``float``, ``bool``, ``str``, ``tuple[float, ...]`` or a fixed-length
tuple, a nested parameter set). Every error is a :class:`~carpush_common.errors.ScenarioError`
naming the field (``planner.step: must be > 0.0, got -0.1``).

Runs on the onboard adapter's Python 3.8 too (it reads the scenario's car limits).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import typing
from collections.abc import Mapping
from typing import Any, Tuple, TypeVar

from carpush_common.errors import ScenarioError

T = TypeVar("T")

# Python 3.8 cannot evaluate the annotation "tuple[float, ...]": read it as typing.Tuple there
_OLD_PYTHON_NAMES = {"tuple": Tuple} if sys.version_info < (3, 9) else {}


def number(
    where: str, value: Any, lo: float | None = None, hi: float | None = None, lo_open: bool = False
) -> float:
    """``value`` as a finite float within ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(where, f"expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ScenarioError(where, f"must be finite, got {v}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ScenarioError(where, f"must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None and v > hi:
        raise ScenarioError(where, f"must be <= {hi}, got {v}")
    return v


def vector(where: str, value: Any, n: int | None) -> tuple[float, ...]:
    """``value`` as a tuple of ``n`` finite floats (any number of them when ``n`` is None)."""
    if not isinstance(value, (list, tuple)) or (n is not None and len(value) != n):
        count = "" if n is None else f"{n} "
        raise ScenarioError(where, f"expected a list of {count}numbers, got {value!r}")
    return tuple(number(f"{where}[{i}]", v) for i, v in enumerate(value))


@dataclasses.dataclass(frozen=True)
class Bound:
    """A field's bounds: ``lo <= value <= hi`` (``lo < value`` when ``lo_open``), or for a count
    ``value >= least``. An integer ``lo`` on an integer field reports integers."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    least: int | None = None

    def check(self, where: str, value: Any) -> None:
        """Raise ScenarioError(where) unless ``value`` is within the bounds."""
        if self.least is not None:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ScenarioError(where, f"expected an integer, got {value!r}")
            if value < self.least:
                raise ScenarioError(where, f"must be {self.least} or more, got {value}")
            return
        if (
            isinstance(self.lo, int)
            and isinstance(value, int)
            and not isinstance(value, bool)
            and self.hi is None
            and not self.lo_open
        ):
            if value < self.lo:
                raise ScenarioError(where, f"must be >= {self.lo}, got {value}")
            return
        number(where, value, self.lo, self.hi, self.lo_open)


def param(
    default: T,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    least: int | None = None,
) -> T:
    """A parameter field with default ``default`` and its bounds: ``ge`` / ``gt`` (at least /
    above), ``le`` (at most), or ``least`` for a count (an integer, at least this)."""
    if ge is not None and gt is not None:
        raise ValueError("give ge or gt, not both")
    bound = Bound(lo=gt if gt is not None else ge, hi=le, lo_open=gt is not None, least=least)
    if isinstance(default, (list, dict, set)):
        raise ValueError("a parameter's default must be immutable")
    field: T = dataclasses.field(default=default, metadata={"bound": bound})
    return field


class ParamSet:
    """Base of every parameter set (a frozen dataclass): declared bounds are checked on
    construction, then :meth:`validate`."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            bound = f.metadata.get("bound")
            if bound is None:
                continue
            value = getattr(self, f.name)
            if isinstance(value, tuple):
                for i, v in enumerate(value):
                    bound.check(f"{f.name}[{i}]", v)
            else:
                bound.check(f.name, value)
        self.validate()

    def validate(self) -> None:
        """Checks that relate several fields (none by default); raise ScenarioError(field)."""


_FIELD_TYPES: dict[type, dict[str, Any]] = {}


def field_types(cls: type) -> dict[str, Any]:
    """The resolved annotation of each field of dataclass ``cls`` (resolved once)."""
    hints = _FIELD_TYPES.get(cls)
    if hints is None:
        hints = _FIELD_TYPES[cls] = typing.get_type_hints(cls, localns=_OLD_PYTHON_NAMES)
    return hints


def _typed(where: str, hint: Any, value: Any, current: Any) -> Any:
    """A TOML ``value`` for a field annotated ``hint`` (currently ``current``), checked."""
    if hint is bool:
        if not isinstance(value, bool):
            raise ScenarioError(where, f"expected true or false, got {value!r}")
        return value
    if hint is int:
        number(where, value)
        if not float(value).is_integer():
            raise ScenarioError(where, f"expected an integer, got {value!r}")
        return int(value)
    if hint is float:
        return number(where, value)
    if hint is str:
        if not isinstance(value, str):
            raise ScenarioError(where, f"expected a string, got {value!r}")
        return value
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple and all(a is float for a in args if a is not Ellipsis):
        return vector(where, value, None if Ellipsis in args else len(args))
    if isinstance(hint, type) and dataclasses.is_dataclass(hint) and isinstance(value, Mapping):
        base = current if isinstance(current, hint) else None
        return from_table(hint, where, value, base=base)
    return value


def from_table(cls: type[T], where: str, table: Any, base: T | None = None) -> T:
    """Build parameter set ``cls`` from a TOML table named ``where``, each value checked against
    its field's annotation, overriding ``base`` (or the defaults). Raises ScenarioError naming
    ``where.field``."""
    if not isinstance(table, Mapping):
        raise ScenarioError(where, f"expected a table, got {table!r}")
    names = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise ScenarioError(
            f"{where}.{unknown[0]}", f"unknown field (allowed: {', '.join(sorted(names))})"
        )
    hints = field_types(cls)
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        current = getattr(base, key) if base is not None else names[key].default
        kwargs[key] = _typed(f"{where}.{key}", hints[key], value, current)
    try:
        if base is not None:
            return dataclasses.replace(base, **kwargs)  # type: ignore[type-var]
        return cls(**kwargs)
    except ScenarioError as err:
        raise ScenarioError(f"{where}.{err.field}", str(err).split(": ", 1)[-1]) from None
