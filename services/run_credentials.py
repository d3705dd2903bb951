"""A fresh zenoh credential for each ``carpush run``, so that no other process can join its fleet.

The launcher makes a private directory (mode 0700, under ``$XDG_RUNTIME_DIR`` when set, else
the system's temporary directory) holding a random password (256 bits from ``secrets``) in a
zenoh user/password dictionary and the JSON credentials file the services get with
``--credentials`` (both mode 0600). Every session of the run, the launcher's own included,
authenticates each zenoh link with it, in both directions: a process without the password
cannot open a link to any of them, so it can neither publish, subscribe nor query, and gossip
never tells it anything. The directory is removed when the run ends; a run that could not
(SIGKILL, power) left it named after its process (``carpush-run-<pid>-<start>-...``), and
the next run removes every such directory of a process that is gone
(:func:`carpush_common.fleet.security.stale_run_dirs`).

What it does not stop: a process of the same user that reads the file (or attaches a debugger)
before the run ends; root. docs/security.md has the threat model and the measured cost.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from carpush_common.fleet.security import (
    RUN_DIR_PREFIX,
    Credentials,
    run_dir_prefix,
    stale_run_dirs,
)

USER = "carpush-run"


def _start_ticks(pid: int) -> int | None:
    """When process ``pid`` started (clock ticks since boot, /proc), None if it does not
    exist; 0 where /proc is not there (then only the pid is compared)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        if Path("/proc/self/stat").exists():
            return None
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            pass
        return 0
    except OSError:
        return 0
    # after the command in parentheses (which may hold spaces), field 22 is the start time
    return int(stat.rsplit(")", 1)[1].split()[19])


def clean_stale(base: Path) -> list[Path]:
    """Remove the credential directories under ``base`` left by runs whose process is gone
    (only this user's, as only they can be removed); the ones removed."""
    try:
        entries = [e for e in os.scandir(base) if e.name.startswith(RUN_DIR_PREFIX)]
    except OSError:
        return []
    mine = [
        e.name
        for e in entries
        if e.is_dir(follow_symlinks=False) and e.stat().st_uid == os.getuid()
    ]
    removed = []
    for name in stale_run_dirs(mine, _start_ticks):
        shutil.rmtree(base / name, ignore_errors=True)
        removed.append(base / name)
    return removed


@dataclass(frozen=True)
class RunCredentials:
    """The run's credential: ``credentials`` for the launcher's own session, ``path`` (the JSON
    file) for its services' ``--credentials``."""

    credentials: Credentials
    path: Path

    def args(self) -> list[str]:
        """The flags that give a service this credential."""
        return ["--credentials", str(self.path)]


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


@contextmanager
def run_credentials() -> Iterator[RunCredentials]:
    """A fresh credential in a private directory, removed on exit (also after an error); the
    directories of earlier runs killed before they could remove theirs go first."""
    base = os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()
    pid = os.getpid()
    prefix = run_dir_prefix(pid, _start_ticks(pid) or 0)
    try:
        folder = Path(tempfile.mkdtemp(prefix=prefix, dir=base))
    except OSError:  # an unusable $XDG_RUNTIME_DIR: the system's temporary directory
        base = tempfile.gettempdir()
        folder = Path(tempfile.mkdtemp(prefix=prefix, dir=base))
    clean_stale(Path(base))
    try:
        os.chmod(folder, 0o700)
        password = secrets.token_hex(32)
        dictionary = folder / "users.txt"
        _write_private(dictionary, f"{USER}:{password}\n")
        creds = Credentials(USER, password, str(dictionary))
        path = folder / "credentials.json"
        _write_private(path, json.dumps(creds.to_dict()) + "\n")
        yield RunCredentials(creds, path)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
