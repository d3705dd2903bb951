"""The model-mismatch options of the simulator, which ``carpush run`` and ``carpush bench`` pass
through: their parsing into :class:`carpush_common.config.SimParams` fields.
Light on purpose (no simulator import), so that the launcher can check them before it starts
anything."""

from __future__ import annotations

from typing import Any, TypedDict

from carpush_common.config import CarActuation
from carpush_common.errors import ScenarioError


class Mismatch(TypedDict):
    """The model-mismatch fields of :class:`carpush_common.config.SimParams`."""

    object_mass_scale: float
    mu_ground_scale: float
    mu_contact_scale: float
    speed_scale: tuple[float, ...]


def parse_mismatch(
    mass_scale: float, mu_ground_scale: float, mu_contact_scale: float, speed_scale: str
) -> Mismatch:
    """The SimParams fields of the options; ``speed_scale`` is comma-separated factors ("" none).
    Raises ScenarioError (field ``--speed-scale``) for anything else; SimParams checks the
    ranges."""
    try:
        speed = tuple(float(v) for v in speed_scale.split(",") if v.strip())
    except ValueError:
        raise ScenarioError(
            "--speed-scale", f"expected comma-separated numbers, got {speed_scale!r}"
        ) from None
    return {
        "object_mass_scale": mass_scale,
        "mu_ground_scale": mu_ground_scale,
        "mu_contact_scale": mu_contact_scale,
        "speed_scale": speed,
    }


def _numbers(flag: str, text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ScenarioError(flag, f"expected comma-separated numbers, got {text!r}") from None


def parse_actuation(
    breakaway: str, throttle_accel: float | None, steer_offset: str
) -> dict[str, Any]:
    """The ``[actuation]`` fields the flags override (``CarActuation`` field -> value; empty when
    none is given). Raises ScenarioError naming the flag; ``CarActuation`` checks the ranges."""
    out: dict[str, Any] = {}
    if breakaway.strip():
        if breakaway.strip().lower() == "mushr":
            speeds: tuple[float, ...] = (0.30, 0.17)
        else:
            speeds = _numbers("--breakaway", breakaway)
        if len(speeds) not in (1, 2):
            raise ScenarioError("--breakaway", f"expected SPEED or SPEED,HOLD, got {breakaway!r}")
        out["breakaway_speed"] = speeds[0]
        out["holding_speed"] = speeds[-1]
    if throttle_accel is not None:
        out["throttle_accel"] = throttle_accel
    if steer_offset.strip():
        out["steer_offset"] = _numbers("--steer-offset", steer_offset)
    return out


def with_actuation(base: CarActuation, overrides: dict[str, Any]) -> CarActuation:
    """``base`` (a scenario's ``[actuation]``) with the flags' ``overrides``, validated."""
    fields = {f: getattr(base, f) for f in CarActuation.__dataclass_fields__}
    return CarActuation(**{**fields, **overrides})
