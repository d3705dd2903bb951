"""Zenoh plumbing shared by every service: configuration, the common flags, session helpers.

Defaults (docs/architecture.md, "Fleet"):
- peer mode on loopback, multicast scouting off, listening on ``tcp/127.0.0.1:0`` (an ephemeral
  port; gossip tells the other peers where) and connecting to the endpoints given with
  ``--connect`` (the launcher gives every service its own session's endpoint);
- client mode against ``carpush router`` for multi-machine fleets (``--mode client --connect
  tcp/HOST:7447``);
- a 1 s link lease with 4 keep-alives per lease, so that a hung process's liveliness token goes
  away in about a second (a killed process's goes at once).

Precedence: these defaults < the ``--zenoh-config`` json5 file < ``--credentials`` < explicit
flags.

Security (docs/security.md): ``--credentials FILE`` adds zenoh's user/password authentication
(``carpush run`` writes a fresh one per run, so no other process can join its fleet);
:func:`require_secure` is the gate of the real-car services (mutual TLS, access control at the
router, or ``--insecure`` with a loud warning).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import re
import signal
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Container, Iterable
from pathlib import Path
from types import FrameType
from typing import Any, TypeVar

import zenoh

from carpush_common.errors import CarpushError, DecodeError, SecurityError
from carpush_common.fleet import keys, security
from carpush_common.fleet.messages import Message
from carpush_common.fleet.tick_profile import TickProfile

log = logging.getLogger("carpush.transport")

MODES = ("peer", "client", "router")
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
LEASE_MS = 1000
KEEP_ALIVE = 4
PARENT_ENV = "CARPUSH_PARENT_PID"
RECONNECT = {
    "period_init_ms": 100,
    "period_max_ms": 1000,
    "period_increase_factor": 2,
}  # a service stops once this process is no longer its parent

GOSSIP_STRATEGY = {"peer": {"to_router": "always", "to_peer": "greater-zid"}}

M = TypeVar("M", bound=Message)


def load_credentials(path: Path) -> security.Credentials:
    """The credentials in ``path``, which must be a regular file readable by its owner only."""
    try:
        st = path.stat()
        text = path.read_text()
    except OSError as err:
        raise SecurityError(f"cannot read credentials {path}: {err.strerror}") from None
    problem = security.exposure("credentials", str(path), st.st_mode)
    if problem:
        raise SecurityError(problem)
    try:
        doc = json.loads(text)
    except ValueError as err:
        raise SecurityError(f"credentials {path} are not JSON: {err}") from None
    try:
        return security.Credentials.from_dict(doc)
    except CarpushError as err:
        raise SecurityError(f"credentials {path}: {err}") from None


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps a description's line breaks and shows every option's default."""


def plain_text(doc: str) -> str:
    """A docstring made fit for ``--help``: reStructuredText roles and literals as plain text."""
    text = re.sub(r":[a-z]+:`~?([^`]+)`", lambda m: m.group(1).rsplit(".", 1)[-1], doc)
    return text.replace("``", "")


def cli_parser(prog: str, doc: str | None, full: bool = False) -> argparse.ArgumentParser:
    """The parser of a ``carpush`` subcommand: its docstring's first paragraph (all of it with
    ``full``) as plain text, and every default shown."""
    text = (doc or "").strip()
    return argparse.ArgumentParser(
        prog=prog,
        description=plain_text(text if full else text.split("\n\n")[0]),
        formatter_class=HelpFormatter,
    )


def build_config(
    mode: str | None = None,
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    config_file: Path | None = None,
    credentials: security.Credentials | Path | None = None,
) -> zenoh.Config:
    """A zenoh configuration: project defaults, then ``config_file`` (json5), then
    ``credentials`` (user/password authentication, or a file of them), then the flags."""
    if mode is not None and mode not in MODES:
        raise CarpushError(f"zenoh mode must be one of {', '.join(MODES)}, got {mode!r}")
    if config_file is not None:
        try:
            cfg = zenoh.Config.from_file(str(config_file))
        except Exception as err:  # zenoh raises ZError with the parser's message
            raise CarpushError(f"cannot load zenoh config {config_file}: {err}") from None
    else:
        cfg = zenoh.Config()
    stock = zenoh.Config()

    def default(key: str, value: Any) -> None:
        # a setting the file changed from zenoh's stock value is the file's to keep
        if config_file is None or cfg.get_json(key) == stock.get_json(key):
            cfg.insert_json5(key, json.dumps(value))

    effective_mode = mode or json.loads(cfg.get_json("mode") or '"peer"') or "peer"
    default("scouting/multicast/enabled", False)
    default("transport/link/tx/lease", LEASE_MS)
    default("transport/link/tx/keep_alive", KEEP_ALIVE)
    # a client retries its router at least every second (zenoh's stock backoff grows to 4 s): a
    # restarted router's fleet hears a finished mission's status within 2 s (docs/safety.md)
    default("connect/retry", RECONNECT)
    if effective_mode == "peer":
        default("listen/endpoints", ["tcp/127.0.0.1:0"])
    elif effective_mode == "router":
        default("listen/endpoints", [DEFAULT_ROUTER_ENDPOINT])
    else:
        default("listen/endpoints", [])
    if isinstance(credentials, Path):
        credentials = load_credentials(credentials)
    if credentials is not None:
        cfg.insert_json5("transport/auth/usrpwd", json.dumps(credentials.usrpwd()))
        # two authenticated peers that gossip finds dialling each other at once could lose both
        # links and stay apart (seen with zenoh 1.10.2): only the greater zid dials
        default("scouting/gossip/autoconnect_strategy", GOSSIP_STRATEGY)
    if mode is not None:
        cfg.insert_json5("mode", json.dumps(mode))
    connect, listen = list(connect), list(listen)
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    return cfg


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    keys.check_fleet(args.fleet)
    return build_config(
        args.mode, args.connect, args.listen, args.zenoh_config, getattr(args, "credentials", None)
    )


_SECURITY_PATHS = (
    "mode",
    "connect/endpoints",
    "listen/endpoints",
    "scouting/multicast/enabled",
    "access_control/enabled",
    "access_control/default_permission",
    *(
        f"transport/link/tls/{k}"
        for k in (
            "root_ca_certificate",
            "listen_certificate",
            "listen_private_key",
            "connect_certificate",
            "connect_private_key",
            "enable_mtls",
            "verify_name_on_connect",
        )
    ),
)


def link_security(cfg: zenoh.Config) -> security.LinkSecurity:
    """The settings of ``cfg`` that :func:`carpush_common.fleet.security.secure_problems` judges."""
    values: dict[str, Any] = {}
    for path in _SECURITY_PATHS:
        try:
            values[path] = json.loads(cfg.get_json(path))
        except (zenoh.ZError, ValueError):
            values[path] = None
    return security.LinkSecurity.from_settings(values)


def _file_problems(s: security.LinkSecurity) -> list[str]:
    problems = []
    for path in (s.root_ca, s.listen_certificate, s.connect_certificate, *s.private_keys()):
        if path is not None and not Path(path).is_file():
            problems.append(f"{path} does not exist (or is not a file)")
    for path in s.private_keys():
        p = Path(path)
        if p.is_file() and (problem := security.exposure("private key", path, p.stat().st_mode)):
            problems.append(problem)
    return problems


def security_problems(cfg: zenoh.Config) -> list[str]:
    """What keeps ``cfg`` from being a secure real-car configuration (settings and files)."""
    s = link_security(cfg)
    return security.secure_problems(s) + _file_problems(s)


def talks_off_machine(cfg: zenoh.Config) -> bool:
    """True if ``cfg`` connects to or listens on anything but this machine's loopback."""
    s = link_security(cfg)
    return any(not security.is_loopback_endpoint(e) for e in (*s.connect, *s.listen))


def require_secure(
    cfg: zenoh.Config,
    what: str,
    insecure: bool,
    logger: logging.Logger,
    required: bool = True,
) -> None:
    """Refuse (SecurityError) to run ``what`` with ``cfg`` unless it is secure (see
    :func:`carpush_common.fleet.security.secure_problems`); with ``insecure`` warn loudly instead.
    With ``required`` false (a service on this machine's loopback only) just log which it is."""
    problems = security_problems(cfg)
    if not problems:
        logger.info("%s: mutual TLS on (%s)", what, describe(cfg))
        return
    if not required:
        logger.info("%s: on this machine's loopback only, without mutual TLS", what)
        return
    if not insecure:
        raise SecurityError(
            f"{what} refuses to start: its zenoh configuration is not secure. Give it a "
            f"--zenoh-config with mutual TLS ({security.HOW}); or add --insecure to run "
            "anyway on a network you trust. Problems:",
            tuple(problems),
        )
    banner = "!" * 78
    logger.warning(banner)
    logger.warning(
        "INSECURE: %s runs without mutual TLS and access control (--insecure): any process "
        "that reaches the fleet can join it, drive the cars and release the e-stop.",
        what,
    )
    for p in problems:
        logger.warning("  - %s", p)
    logger.warning(banner)


def describe(cfg: zenoh.Config) -> str:
    """One line for the logs: mode, connect and listen endpoints."""
    mode = cfg.get_json("mode")
    return (
        f"zenoh mode {mode if mode != 'null' else '(default) peer'}, "
        f"connect {cfg.get_json('connect/endpoints')}, "
        f"listen {cfg.get_json('listen/endpoints')}"
    )


def open_session(args: argparse.Namespace) -> zenoh.Session:
    """Open the session the flags describe; use it as ``with open_session(args) as session:``."""
    return zenoh.open(config_from_args(args))


def free_tcp_port() -> int:
    """A currently free TCP port on 127.0.0.1 (for the launcher's hub endpoint)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def payload_bytes(sample: zenoh.Sample) -> bytes:
    return bytes(sample.payload.to_bytes())


class DropCounter:
    """Counts dropped samples per key expression; thread-safe (callbacks run on zenoh threads).

    ``what`` names them in the log ("malformed sample", "sample from a stranger", ...). At most
    ``MAX_KEYS`` keys are counted apart (a wildcard subscription can see any number of keys);
    the rest share the entry "(other keys)".
    """

    MAX_KEYS = 64

    def __init__(self, logger: logging.Logger, what: str = "malformed sample") -> None:
        self._log = logger
        self._what = what
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self.profile: TickProfile | None = None  # times the decodes when set (FleetLink does)

    def decode(self, cls: type[M], sample: zenoh.Sample) -> M | None:
        """The decoded message, or None after logging key and reason and counting the drop."""
        return self.decode_payload(cls, str(sample.key_expr), payload_bytes(sample))

    def decode_payload(self, cls: type[M], key: str, data: bytes) -> M | None:
        """``decode`` for a payload already taken off its sample."""
        t0 = time.perf_counter()
        try:
            return cls.decode(data)
        except DecodeError as err:
            self.drop(key, str(err))
            return None
        finally:
            if self.profile is not None:
                self.profile.add("decode", time.perf_counter() - t0)

    def drop(self, key: str, reason: str) -> None:
        with self._lock:
            if key not in self._counts and len(self._counts) >= self.MAX_KEYS:
                key = "(other keys)"
            self._counts[key] += 1
            n = self._counts[key]
        # the first few in full, then only at every power of two so a flood cannot fill the log
        if n <= 3 or (n & (n - 1)) == 0:
            self._log.warning("dropped %s #%d on %s: %s", self._what, n, key, reason)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def by_key(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


class LivelinessWatch:
    """The set of live services of a fleet ("sim", "coordinator", "car/<id>"), kept current.

    ``on_change(service, alive)`` (optional) is called from zenoh's thread on every change.
    ``members`` (optional): the declared members; a token of anything else is ignored and
    counted in ``strangers`` (a token for a car that does not exist must not fail a mission).
    """

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        on_change: Callable[[str, bool], None] | None = None,
        members: Container[str] | None = None,
        strangers: DropCounter | None = None,
    ) -> None:
        self._fleet = fleet
        self._alive: set[str] = set()
        self._cond = threading.Condition()
        self._on_change = on_change
        self._members = members
        self.strangers = strangers if strangers is not None else DropCounter(log, "stranger token")
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_all(fleet), self._callback, history=True
        )

    def _callback(self, sample: zenoh.Sample) -> None:
        service = keys.service_of_token(self._fleet, str(sample.key_expr))
        if service is None or (self._members is not None and service not in self._members):
            self.strangers.drop(str(sample.key_expr), "not a token of a declared member")
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            changed = (service in self._alive) != alive
            if alive:
                self._alive.add(service)
            else:
                self._alive.discard(service)
            self._cond.notify_all()
        if changed and self._on_change is not None:
            self._on_change(service, alive)

    def alive(self) -> set[str]:
        with self._cond:
            return set(self._alive)

    def is_alive(self, service: str) -> bool:
        with self._cond:
            return service in self._alive

    def wait_for(self, services: Iterable[str], timeout: float) -> set[str]:
        """Wait until every one of ``services`` is live or ``timeout`` (s) passed; the missing."""
        want = set(services)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                missing = want - self._alive
                left = deadline - time.monotonic()
                if not missing or left <= 0:
                    return missing
                self._cond.wait(left)

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()


def car_services(n_cars: int) -> list[str]:
    return [f"car/{i}" for i in range(n_cars)]


def driver_services(n_cars: int) -> list[str]:
    """The onboard adapters' services ("driver/<id>") a real fleet needs."""
    return [f"driver/{i}" for i in range(n_cars)]


def about_file(path: object, err: object) -> str:
    """``err`` about the file ``path``, naming the file once: ``PATH: ERR`` unless the error's
    text already starts with it."""
    text = str(err)
    return text if text.startswith(str(path)) else f"{path}: {text}"


class StopFlag:
    """Set by SIGINT or SIGTERM, or once the launcher named by ``$CARPUSH_PARENT_PID`` is gone
    (``carpush run`` sets it, so that a launcher killed outright leaves no fleet behind);
    services poll it (or wait on it) in their main loops."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None

    def install(self) -> StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)
        parent = os.environ.get(PARENT_ENV, "")
        if parent.isdigit():
            threading.Thread(
                target=self._watch_parent, args=(int(parent),), name="parent-watch", daemon=True
            ).start()
        return self

    def _watch_parent(self, pid: int) -> None:
        # an orphan is re-parented (to init or a subreaper): its parent pid changes
        while not self.event.wait(0.5):
            if os.getppid() != pid:
                self.event.set()

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signum
        self.event.set()

    def __bool__(self) -> bool:
        return self.event.is_set()


def setup_logging(name: str, verbose: bool = False) -> logging.Logger:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )
    return logging.getLogger(f"carpush.{name}")


def limit_torch_threads() -> None:
    """One torch (and OpenMP) thread per process: several controllers share two cores."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)
