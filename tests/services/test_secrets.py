"""Secrets handled like keys: group- or world-readable secret files are refused (the rule in
carpush_common.fleet.security, pure; its use on real files), and a run's credential directory left
by a killed run (a real process, SIGKILL) is removed by the next run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from carpush_common.errors import MembershipError, SecurityError
from carpush_common.fleet.security import exposure, run_dir_prefix, stale_run_dirs
from services import transport
from services.fleet_link import load_secret
from services.run_credentials import run_credentials

ROOT = Path(__file__).resolve().parents[2]


def test_exposure_names_who_may_read_and_the_fix() -> None:
    assert exposure("the fleet secret", "s", 0o100600) == ""
    assert exposure("k", "s", 0o100400) == ""
    assert "open to others (mode 604): chmod 600 s" in exposure("k", "s", 0o100604)
    assert "open to its group (mode 640)" in exposure("k", "s", 0o100640)
    assert "open to its group and others (mode 644)" in exposure("k", "s", 0o100644)


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o606])
def test_a_fleet_secret_or_credentials_file_others_may_read_is_refused(
    tmp_path: Path, mode: int
) -> None:
    secret = tmp_path / "secret"
    secret.write_text("ab" * 32 + "\n")
    creds = tmp_path / "credentials.json"
    creds.write_text('{"user": "u", "password": "p", "dictionary_file": "d"}\n')
    for f in (secret, creds):
        f.chmod(mode)
    with pytest.raises(MembershipError, match=f"mode {mode:o}\\): chmod 600"):
        load_secret(str(secret))
    with pytest.raises(SecurityError, match="chmod 600"):
        transport.load_credentials(creds)
    secret.chmod(0o600)
    assert load_secret(str(secret)) == bytes.fromhex("ab" * 32)


def test_stale_run_directories_are_those_of_processes_gone_or_reborn() -> None:
    live = {10: 500, 11: 700}
    names = [
        run_dir_prefix(10, 500) + "a",  # its run is alive
        run_dir_prefix(11, 600) + "b",  # pid 11 is another process now
        run_dir_prefix(12, 900) + "c",  # gone
        run_dir_prefix(10, 0) + "d",  # start unknown: the pid decides (alive)
        "carpush-run-x1y2z3",  # the old form: unknown, left alone
        "other-12-900-e",
    ]
    stale = stale_run_dirs(names, live.get)
    assert stale == [names[1], names[2]]


def test_a_killed_runs_credentials_are_removed_by_the_next_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A process holding its run's credential is SIGKILLed: its directory stays (nothing
    can remove it then), and the next run's credential removes it; a live run's stays."""
    runtime = tmp_path / "runtime"
    runtime.mkdir(mode=0o700)
    env = {**os.environ, "XDG_RUNTIME_DIR": str(runtime), "PYTHONPATH": str(ROOT)}
    code = (
        "import time\nfrom services.run_credentials import run_credentials\n"
        "with run_credentials() as c:\n    print(c.path, flush=True)\n    time.sleep(600)\n"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code], env=env, cwd=ROOT, stdout=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    try:
        paths = [Path(p.stdout.readline().strip()) for p in procs if p.stdout is not None]
        assert all(p.is_file() for p in paths)
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait(10)
        assert paths[0].exists()  # the killed run could not clean up
        monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
        with run_credentials() as mine:
            assert not paths[0].parent.exists()
            assert paths[1].exists()  # still in use
            assert mine.path.parent.parent == runtime
        assert not mine.path.parent.exists()
    finally:
        for p in procs:
            p.kill()
            p.wait(10)
