"""Write deploy/foxglove/carpush-layout.json: the Foxglove layout (the app's export format, see
services/foxglove_layout.py) for fleets of up to 4 cars; `carpush run` writes one for its own
scenario's cars into its output folder.

Usage: .venv/bin/python deploy/foxglove/make_layout.py [OUT.json] [--cars N]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from services.foxglove_layout import layout

OUT = Path(__file__).with_name("carpush-layout.json")
SHIPPED_CARS = 4


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", type=Path, default=OUT)
    p.add_argument("--cars", type=int, default=SHIPPED_CARS)
    args = p.parse_args()
    args.out.write_text(json.dumps(layout(args.cars), indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
