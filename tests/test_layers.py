"""The layer contracts of pyproject.toml ([tool.importlinter]), checked by import-linter on the
real import graph: the core imports no zenoh and no services; the planning and CL-CBS rooms import
no simulator; the control, mission, fleet and onboard rooms no simulator world and no MuJoCo; the
fleet and onboard rooms (the car's own Python imports them) no numpy, torch or MuJoCo; and no
import circle among the modules and rooms of the core or among the services."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_layer_contracts_hold() -> None:
    lint = Path(sys.executable).with_name("lint-imports")
    proc = subprocess.run(
        [str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "0 broken" in proc.stdout and "KEPT" in proc.stdout
