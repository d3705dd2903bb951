"""Write seeded scenarios nobody tuned for (carpush_common/scenario_gen.py) as scenario files:
``COUNT`` per team size, each one planned before it is written.

    .venv/bin/python benchmarks/generate_scenarios.py --out runs/unseen --cars 2,3,4 --count 20
    .venv/bin/carpush bench --out runs/unseen-bench --scenarios runs/unseen --trials 5 --feedback

Seeds 0 .. COUNT-1 per team size (``--seed`` shifts them); the same seeds give the same files.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from carpush_common.errors import CarpushError
from carpush_common.scenario_gen import TEAM_ROOMS, unseen_scenario
from services.cli.config import dump_toml


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="folder for the scenario files")
    p.add_argument("--cars", default="2,3,4", help="team sizes (2, 3, 4)")
    p.add_argument("--count", type=int, default=20, help="scenarios per team size")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    args = p.parse_args(argv)
    try:
        teams = [int(c) for c in args.cars.split(",")]
        bad = [c for c in teams if c not in TEAM_ROOMS]
        if bad or args.count < 1:
            raise ValueError
    except ValueError:
        print(
            f"generate_scenarios: --cars from {sorted(TEAM_ROOMS)}, --count >= 1", file=sys.stderr
        )
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    for cars in teams:
        for seed in range(args.seed, args.seed + args.count):
            try:
                data, scenario = unseen_scenario(seed, cars)
            except CarpushError as err:
                print(f"  {cars} cars, seed {seed}: skipped ({err})", file=sys.stderr)
                continue
            path = args.out / f"{scenario.name}.toml"
            header = f"# generated: benchmarks/generate_scenarios.py, {cars} cars, seed {seed}\n"
            path.write_text(header + dump_toml(data))
            print(f"  {path}", flush=True)
    print(f"wrote {args.out} in {time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
