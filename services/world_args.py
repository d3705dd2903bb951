"""The model-mismatch options of the simulator, which ``carpush run`` and ``carpush bench`` pass
through: their flags and their parsing into :class:`carpush_common.config.SimParams` fields.
Light on purpose (no simulator import), so that the launcher can check them before it starts
anything."""

from __future__ import annotations

import argparse
from typing import TypedDict

from carpush_common.errors import ScenarioError


class Mismatch(TypedDict):
    """The model-mismatch fields of :class:`carpush_common.config.SimParams`."""

    object_mass_scale: float
    mu_ground_scale: float
    mu_contact_scale: float
    speed_scale: tuple[float, ...]


def add_mismatch_args(parser: argparse.ArgumentParser) -> None:
    """``--mass-scale``, ``--mu-ground-scale``, ``--mu-contact-scale``, ``--speed-scale``."""
    g = parser.add_argument_group("model mismatch (the simulator only)")
    g.add_argument("--mass-scale", type=float, default=1.0, help="simulated object mass factor")
    g.add_argument("--mu-ground-scale", type=float, default=1.0, help="simulated mu_ground factor")
    g.add_argument(
        "--mu-contact-scale", type=float, default=1.0, help="simulated mu_contact factor"
    )
    g.add_argument(
        "--speed-scale",
        default="",
        metavar="K0,K1,..",
        help="per car, the fraction of its commanded speed it really drives (e.g. 0.8: car 0 is "
        "20 %% slower than modelled)",
    )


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
