"""carpush plan SCENARIO.toml --out DIR: plan.json, plan.png and a table of the segments.

Exit status: 0 planned; 2 bad input (a scenario that cannot be loaded or planned, an output
folder that cannot be written), the same code as carpush run and carpush render; 1 otherwise.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from carpush_common.config import load_scenario
from carpush_common.errors import CarpushError
from carpush_common.planning.pipeline import make_plan
from carpush_common.planning.plan import Plan
from services import transport

EXIT_BAD_INPUT = 2  # as carpush run and carpush render


def format_table(plan: Plan) -> str:
    """A human-readable table of the plan's segments, contacts and forces."""
    lines = [
        f"scenario {plan.scenario}: {len(plan.segments)} segments, path {plan.path_length:.3f} m, "
        f"R_min car {plan.r_min_car:.3f} m, R_min object {plan.r_min_object:.3f} m "
        f"({plan.stability.replace('_', '-')} bound)",
        f"{'#':>2} {'kind':<8} {'face':<5} {'length':>7} {'radius':>7} {'twist (vx, vy, w)':>22} "
        f"{'wrench (fx, fy, m)':>22}  contacts (robot: y, f_n, f_t)",
    ]
    if plan.stability_note:
        lines.insert(1, f"per-car bound used: {plan.stability_note}")
    changes = {f.after_segment: f for f in plan.face_changes}
    for i, seg in enumerate(plan.segments):
        radius = "-" if seg.radius is None else f"{seg.radius:.3f}"
        twist = "({:.3f}, {:.3f}, {:.3f})".format(*seg.twist)
        wrench = "-" if seg.wrench is None else "({:.2f}, {:.2f}, {:.3f})".format(*seg.wrench)
        contacts = "; ".join(
            f"{c.robot}: {c.point[1]:+.3f}, {c.f_normal:.2f}, {c.f_tangent:+.2f}"
            for c in seg.contacts
        )
        lines.append(
            f"{i:>2} {seg.kind:<8} {seg.face:<5} {seg.length:>7.3f} {radius:>7} {twist:>22} "
            f"{wrench:>22}  {contacts}"
        )
        if i in changes:
            fc = changes[i]
            lines.append(
                f"   change of face {fc.from_face} -> {fc.to_face}: the cars go round the object "
                f"(about {fc.estimated_duration:.0f} s)"
            )
    timing = ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in plan.timing.items())
    lines.append(f"timing: {timing}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = transport.cli_parser("carpush plan", __doc__, full=True)
    parser.add_argument("scenario", type=Path, help="scenario TOML file")
    parser.add_argument(
        "--out", type=Path, required=True, help="output folder (created if missing)"
    )
    parser.add_argument("--no-figure", action="store_true", help="skip plan.png")
    args = parser.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
        plan = make_plan(scenario)
    except CarpushError as err:
        print(f"carpush plan: {transport.about_file(args.scenario, err)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not all(math.isfinite(v) for s in plan.segments for v in (*s.twist, s.length)):
        print("carpush plan: internal error: non-finite plan", file=sys.stderr)
        return 1
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "plan.json").write_text(plan.to_json())
    except OSError as err:
        print(f"carpush plan: cannot write to {args.out}: {err.strerror}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(format_table(plan))
    if not args.no_figure:
        from services.figures import save_plan_figure

        save_plan_figure(args.out / "plan.png", scenario, plan)
    print(
        f"wrote {args.out / 'plan.json'}"
        + ("" if args.no_figure else f" and {args.out / 'plan.png'}")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
