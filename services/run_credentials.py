"""A fresh zenoh credential for each ``carpush run``, so that no other process can join its fleet.

The launcher makes a private directory (mode 0700, under ``$XDG_RUNTIME_DIR`` when set, else
the system's temporary directory) holding a random password (256 bits from ``secrets``) in a
zenoh user/password dictionary and the JSON credentials file the services get with
``--credentials`` (both mode 0600). Every session of the run, the launcher's own included,
authenticates each zenoh link with it, in both directions: a process without the password
cannot open a link to any of them, so it can neither publish, subscribe nor query, and gossip
never tells it anything. The directory is removed when the run ends.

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

from carpush_common.security import Credentials

USER = "carpush-run"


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
    """A fresh credential in a private directory, removed on exit (also after an error)."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    try:
        folder = Path(tempfile.mkdtemp(prefix="carpush-run-", dir=base or None))
    except OSError:  # an unusable $XDG_RUNTIME_DIR: the system's temporary directory
        folder = Path(tempfile.mkdtemp(prefix="carpush-run-"))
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
