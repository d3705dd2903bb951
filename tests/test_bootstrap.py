"""deploy/bootstrap.sh says what it installs (a fresh install takes minutes) and is quiet and
quick once done. Run against a stand-in interpreter that logs its arguments, so nothing is
installed."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FAKE_PYTHON = """#!/bin/sh
echo "$@" >> "$(dirname "$0")/calls.log"
case "$*" in
  *"pip install"*) echo "Collecting something"; echo "Successfully installed something" ;;
esac
exit 0
"""


def test_bootstrap_reports_progress_then_only_checks(tmp_path: Path) -> None:
    (tmp_path / "deploy").mkdir()
    shutil.copy(ROOT / "deploy" / "bootstrap.sh", tmp_path / "deploy" / "bootstrap.sh")
    shutil.copy(
        ROOT / "deploy" / "dev-constraints.txt", tmp_path / "deploy" / "dev-constraints.txt"
    )
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    venv = tmp_path / ".venv" / "bin"
    venv.mkdir(parents=True)
    (venv / "python").write_text(FAKE_PYTHON)
    (venv / "python").chmod(0o755)
    first = subprocess.run(
        ["bash", "deploy/bootstrap.sh"], cwd=tmp_path, capture_output=True, text=True, timeout=60
    )
    assert first.returncode == 0, first.stderr
    for step in ("[1/3]", "[2/3] installing torch", "[3/3] installing carpush", "done in"):
        assert step in first.stderr, first.stderr
    assert "Successfully installed something" in first.stderr  # pip's own lines come through
    calls = (venv / "calls.log").read_text()
    assert "torch==2.13.0" in calls and "-e .[dev,video]" in calls
    assert "-c deploy/dev-constraints.txt" in calls  # the pinned toolchain
    second = subprocess.run(
        ["bash", "deploy/bootstrap.sh"], cwd=tmp_path, capture_output=True, text=True, timeout=60
    )
    assert second.returncode == 0 and second.stderr == ""  # installed: nothing to do


def test_bootstrap_fails_when_pip_fails(tmp_path: Path) -> None:
    (tmp_path / "deploy").mkdir()
    shutil.copy(ROOT / "deploy" / "bootstrap.sh", tmp_path / "deploy" / "bootstrap.sh")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    venv = tmp_path / ".venv" / "bin"
    venv.mkdir(parents=True)
    (venv / "python").write_text('#!/bin/sh\ncase "$*" in *torch*) exit 1 ;; esac\nexit 0\n')
    (venv / "python").chmod(0o755)
    proc = subprocess.run(
        ["bash", "deploy/bootstrap.sh"], cwd=tmp_path, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode != 0
    assert not (tmp_path / ".venv" / ".carpush-installed").exists()
