"""deploy/ros1-mushr.sh: refuses without MuSHR's sources, and builds once (an unchanged source is
not rebuilt)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
from ros1_graph import MUSHR_WS, ROOT

SCRIPT = ROOT / "deploy" / "ros1-mushr.sh"
PEER = Path(os.environ.get("CARPUSH_MUSHR_SRC", ROOT.parent / "shared" / "peers" / "mushr"))


def run(env: dict[str, str], timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(SCRIPT)],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_without_the_sources_it_says_where_it_looked_and_fails(tmp_path: Path) -> None:
    r = run({"CARPUSH_MUSHR_SRC": str(tmp_path / "nothing"), "CARPUSH_MUSHR_WS": str(tmp_path)}, 30)
    assert r.returncode == 1
    assert (
        f"no MuSHR sources at {tmp_path / 'nothing'}" in r.stderr
        and "CARPUSH_MUSHR_SRC" in r.stderr
    )
    assert not (tmp_path / "devel").exists()


@pytest.mark.e2e
def test_a_second_run_finds_the_workspace_up_to_date() -> None:
    if not (PEER / "src").is_dir():
        pytest.skip(f"no MuSHR sources at {PEER}: set CARPUSH_MUSHR_SRC")
    env = {"CARPUSH_MUSHR_SRC": str(PEER), "CARPUSH_MUSHR_WS": str(MUSHR_WS)}
    first = run(env, 900)  # builds when the sources changed since the last build
    assert first.returncode == 0, first.stderr[-3000:]
    second = run(env, 120)
    assert second.returncode == 0, second.stderr
    assert "up to date (sources unchanged)" in second.stderr and "building" not in second.stderr
    assert second.stdout.strip() == str(MUSHR_WS)
    for f in ("lib/libackermann_cmd_mux_nodelet.so", "lib/vesc_ackermann/ackermann_to_vesc_node"):
        assert (MUSHR_WS / "devel" / f).exists(), f
