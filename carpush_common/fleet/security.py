"""Who may do what on a fleet, and what makes a zenoh configuration secure (docs/security.md).

Pure: plain dicts and strings in and out, no zenoh, no files. Three parts:

- **Roles.** One certificate per role; its common name is the role's name: ``router``,
  ``coordinator``, ``world`` (``carpush mushr --world``), ``recorder``, ``operator`` and, per car
  ``N``, ``carN-controller`` (``carpush car``) and ``carN-adapter`` (``carpush mushr --id N``).
  ``deploy/make-certs.sh`` issues exactly :func:`roles`.
- **Grants.** :func:`grants` lists, for every role, the key expressions (all from
  :mod:`carpush_common.fleet.keys`) it may publish, subscribe to, serve as a queryable, query, and
  declare liveliness tokens on. :func:`access_control` turns them into zenoh's
  ``access_control`` section (default deny) for the router, which enforces it on every client's
  link; :func:`router_config` and :func:`client_config` write the rest (mutual TLS).
- **The check.** :func:`secure_problems` says what is missing from a configuration before a
  real-car service may use it: TLS-only endpoints, a CA to verify the other side, its own
  certificate and key, ``enable_mtls``, name verification, and on a router the access control.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys, topology

ROUTER = topology.ROUTER_CERTIFICATE
COORDINATOR, WORLD, RECORDER, OPERATOR = (
    topology.role(name).certificate for name in ("coordinator", "sim", "recorder", "operator")
)
BASE_ROLES = (ROUTER, *(r.certificate for r in topology.ROLES if not r.per_car))
SECURE_PROTOCOLS = ("tls", "quic")  # link protocols whose peers prove a certificate
ROUTER_PORT = 7447


def controller_role(car: int) -> str:
    """The role (certificate common name) of car ``car``'s controller (``carpush car``)."""
    return topology.role("car/{car}").certificate_of(_car_id(car))


def adapter_role(car: int) -> str:
    """The role of car ``car``'s onboard adapter (``carpush mushr --id car``)."""
    return topology.role("driver/{car}").certificate_of(_car_id(car))


def roles(n_cars: int) -> list[str]:
    """Every role of a fleet of ``n_cars`` cars, in ``deploy/make-certs.sh``'s order."""
    if isinstance(n_cars, bool) or not isinstance(n_cars, int) or n_cars < 1:
        raise CarpushError(f"a fleet needs at least one car, got {n_cars!r}")
    per_car = [r for r in topology.ROLES if r.per_car]
    return [*BASE_ROLES, *(r.certificate_of(i) for i in range(n_cars) for r in per_car)]


def _car_id(car: int) -> int:
    if isinstance(car, bool) or not isinstance(car, int) or car < 0:
        raise CarpushError(f"car id must be a non-negative integer, got {car!r}")
    return car


@dataclass(frozen=True)
class Grant:
    """What one role may do, as key expressions of one fleet.

    ``publish``: put. ``subscribe``: declare a subscriber and receive puts. ``serve``: declare a
    queryable, receive queries and reply. ``ask``: send queries and receive the replies.
    ``tokens``: declare liveliness tokens. ``watch``: subscribe to and query the fleet's
    liveliness tokens. Everyone may learn which subscribers and queryables exist (zenoh needs
    that to route a publication or a query); nobody may delete.
    """

    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    ask: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    watch: bool = False


def grants(fleet: str, n_cars: int) -> dict[str, Grant]:
    """Every role's grant on fleet ``fleet`` of ``n_cars`` cars (the router has none: it
    enforces), keyed by certificate name and read off the fleet's table
    (:mod:`carpush_common.fleet.topology`): a role publishes the put flows it sends (all cars'
    keys of a per-car flow, or its own car's when it is a car's role), subscribes to those it
    receives (``car/*``: every car's key at once) or to everything, answers the query flows it
    serves and asks those it receives; the parts only a simulated fleet has are left out.

    The plan (docs/security.md): car N's controller publishes only its command and status, car
    N's adapter only its state; the world bridge the object state and the clock; only the
    coordinator references, mission status, heartbeats, e-stop releases, resets (queries of
    ``sim/reset``) and clock acks; every member but the recorder may engage the e-stop; the
    recorder and the operator only read (the operator may also ask for missions).
    """
    root = keys.fleet_root(fleet)
    out = {
        r.certificate: _grant(fleet, root, r, None, n_cars) for r in topology.ROLES if not r.per_car
    }
    for car in range(n_cars):
        for r in (r for r in topology.ROLES if r.per_car):
            out[r.certificate_of(car)] = _grant(fleet, root, r, car, n_cars)
    return out


def _flow_keys(root: str, flow: topology.Flow, car: int | None, n: int) -> list[str]:
    """The keys of ``flow`` a role of car ``car`` (None: of none, so every car's) uses."""
    if not flow.per_car:
        return [f"{root}/{flow.key}"]
    if car is not None:
        return [f"{root}/{flow.key.replace(topology.CAR, str(car))}"]
    return [f"{root}/{flow.key.replace(topology.CAR, str(i))}" for i in range(n)]


def _grant(fleet: str, root: str, r: topology.Role, car: int | None, n: int) -> Grant:
    publish: list[str] = []
    subscribe: list[str] = []
    serve: list[str] = []
    ask: list[str] = []
    for flow in topology.FLOWS:
        if r.name in flow.sim_only:
            continue
        sends = r.name in flow.senders or (flow.senders == (topology.ANY_MEMBER,) and r.seals)
        if flow.query:
            if sends:
                serve += _flow_keys(root, flow, car, n)
            if r.name in flow.receivers:
                ask += _flow_keys(root, flow, car, n)
            continue
        if sends:
            publish += _flow_keys(root, flow, car, n)
        if r.reads_all:
            continue
        every_car = f"{r.name.split('/')[0]}/{topology.EVERY_CAR}"
        if r.per_car and every_car in flow.receivers:
            subscribe.append(f"{root}/{flow.key.replace(topology.CAR, topology.EVERY_CAR)}")
        elif r.name in flow.receivers:
            subscribe += _flow_keys(root, flow, car, n)
    token = (f"{keys.alive_root(fleet)}/{topology.expand(r.token, car)}",) if r.token else ()
    return Grant(
        publish=tuple(publish),
        subscribe=(keys.fleet_all(fleet),) if r.reads_all else tuple(subscribe),
        serve=tuple(serve),
        ask=tuple(ask),
        tokens=token,
        watch=True,
    )


def _rule(
    role: str, what: str, flows: Sequence[str], messages: Sequence[str], key_exprs: Iterable[str]
) -> dict[str, Any]:
    return {
        "id": f"{role}/{what}",
        "permission": "allow",
        "flows": list(flows),
        "messages": list(messages),
        "key_exprs": list(dict.fromkeys(key_exprs)),
    }


def access_control(fleet: str, n_cars: int) -> dict[str, Any]:
    """zenoh's ``access_control`` section for the router: default deny, one subject per role
    (matched by the certificate's common name), one policy joining it to its rules.

    Flows are seen from the router: ``ingress`` is what a client sends in, ``egress`` what the
    router forwards to it. A publisher is also told of the subscribers (``declare_subscriber``
    egress) and a querier of the queryables, on the whole fleet: zenoh drops a publication
    locally when it knows of no matching subscriber.
    """
    keys.check_fleet(fleet)
    every_key = keys.fleet_all(fleet)
    alive = keys.alive_all(fleet)
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, g in grants(fleet, n_cars).items():
        mine: list[dict[str, Any]] = []
        if g.publish:
            mine.append(_rule(role, "publish", ["ingress"], ["put"], g.publish))
        if g.subscribe:
            mine.append(_rule(role, "subscribe", ["ingress"], ["declare_subscriber"], g.subscribe))
            mine.append(_rule(role, "receive", ["egress"], ["put"], g.subscribe))
        if g.serve:
            mine.append(_rule(role, "serve", ["ingress"], ["declare_queryable", "reply"], g.serve))
            mine.append(_rule(role, "serve-queries", ["egress"], ["query"], g.serve))
        if g.ask:
            mine.append(_rule(role, "ask", ["ingress"], ["query"], g.ask))
            mine.append(_rule(role, "ask-replies", ["egress"], ["reply"], g.ask))
        if g.tokens:
            mine.append(_rule(role, "tokens", ["ingress"], ["liveliness_token"], g.tokens))
        if g.watch:
            mine.append(
                _rule(
                    role,
                    "watch",
                    ["ingress"],
                    ["declare_liveliness_subscriber", "liveliness_query"],
                    [alive],
                )
            )
            mine.append(_rule(role, "watch-tokens", ["egress"], ["liveliness_token"], [alive]))
        mine.append(
            _rule(
                role, "routes", ["egress"], ["declare_subscriber", "declare_queryable"], [every_key]
            )
        )
        rules += mine
        subjects.append({"id": role, "cert_common_names": [role]})
        policies.append({"id": role, "rules": [r["id"] for r in mine], "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _common(lease_ms: int, keep_alive: int) -> dict[str, Any]:
    return {
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tx": {"lease": lease_ms, "keep_alive": keep_alive},
            }
        },
    }


def _tls(cert_dir: str, role: str, side: str) -> dict[str, Any]:
    d = cert_dir.rstrip("/")
    return {
        "root_ca_certificate": f"{d}/ca.crt",
        f"{side}_private_key": f"{d}/{role}.key",
        f"{side}_certificate": f"{d}/{role}.crt",
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


def router_config(
    fleet: str,
    n_cars: int,
    cert_dir: str,
    listen: Sequence[str] = (f"tls/0.0.0.0:{ROUTER_PORT}",),
    lease_ms: int = 1000,
    keep_alive: int = 4,
) -> dict[str, Any]:
    """The router's zenoh configuration: TLS listeners, mutual TLS, the fleet's access control.

    ``cert_dir`` is where ``ca.crt``, ``router.key`` and ``router.crt`` are on the router.
    """
    cfg = _common(lease_ms, keep_alive)
    cfg["mode"] = "router"
    cfg["listen"] = {"endpoints": list(listen)}
    cfg["transport"]["link"]["tls"] = _tls(cert_dir, ROUTER, "listen")
    cfg["access_control"] = access_control(fleet, n_cars)
    return cfg


def client_config(
    role: str,
    cert_dir: str,
    connect: Sequence[str],
    lease_ms: int = 1000,
    keep_alive: int = 4,
) -> dict[str, Any]:
    """A role's client configuration: TLS to the router (``connect``), its own certificate."""
    if role == ROUTER:
        raise CarpushError("the router's configuration comes from router_config()")
    cfg = _common(lease_ms, keep_alive)
    cfg["mode"] = "client"
    cfg["connect"] = {"endpoints": list(connect)}
    cfg["listen"] = {"endpoints": []}
    cfg["transport"]["link"]["tls"] = _tls(cert_dir, role, "connect")
    return cfg


# ------------------------------------------------------------------------------------------
# the check


@dataclass(frozen=True)
class LinkSecurity:
    """The settings of a zenoh configuration that decide whether it is secure (see
    :func:`secure_problems`). Paths are as written in the configuration (None: not set)."""

    mode: str
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    root_ca: str | None = None
    listen_certificate: str | None = None
    listen_private_key: str | None = None
    connect_certificate: str | None = None
    connect_private_key: str | None = None
    enable_mtls: bool = False
    verify_name_on_connect: bool = True
    acl_enabled: bool = False
    acl_default_permission: str = "deny"
    multicast_scouting: bool = False

    @classmethod
    def from_settings(cls, get: Mapping[str, Any]) -> LinkSecurity:
        """From a mapping of zenoh config paths (``"transport/link/tls/enable_mtls"``, ...) to
        decoded JSON values (None where unset); see ``services.transport.link_security``."""

        def text(path: str) -> str | None:
            v = get.get(path)
            return v if isinstance(v, str) and v else None

        def endpoints(path: str) -> tuple[str, ...]:
            v = get.get(path)
            if isinstance(v, list):
                return tuple(str(e) for e in v)
            if isinstance(v, dict):  # per-mode form: {router: [...], peer: [...], client: [...]}
                return tuple(str(e) for lst in v.values() for e in (lst or []))
            return ()

        tls = "transport/link/tls/"
        return cls(
            mode=text("mode") or "peer",
            connect=endpoints("connect/endpoints"),
            listen=endpoints("listen/endpoints"),
            root_ca=text(tls + "root_ca_certificate"),
            listen_certificate=text(tls + "listen_certificate"),
            listen_private_key=text(tls + "listen_private_key"),
            connect_certificate=text(tls + "connect_certificate"),
            connect_private_key=text(tls + "connect_private_key"),
            enable_mtls=get.get(tls + "enable_mtls") is True,
            verify_name_on_connect=get.get(tls + "verify_name_on_connect") is not False,
            acl_enabled=get.get("access_control/enabled") is True,
            acl_default_permission=str(get.get("access_control/default_permission") or "deny"),
            multicast_scouting=get.get("scouting/multicast/enabled") is True,
        )

    def private_keys(self) -> list[str]:
        """The private key files this configuration uses (to check their permissions)."""
        return [p for p in (self.listen_private_key, self.connect_private_key) if p]


def _protocol(endpoint: str) -> str:
    return endpoint.split("/", 1)[0].lower() if "/" in endpoint else ""


HOW = (
    "make the certificates with deploy/make-certs.sh and the configurations with "
    "`carpush zenoh-config`, docs/security.md"
)


def secure_problems(s: LinkSecurity) -> list[str]:
    """What keeps ``s`` from being a secure real-car configuration, each with what to do; [] if
    none.

    Secure means: client mode (behind the router, which enforces the access control) or router
    mode; every connect and listen endpoint ``tls/`` or ``quic/``; a CA certificate to verify the
    other side; the side's own certificate and private key (``connect_*`` for a client,
    ``listen_*`` for a router); ``enable_mtls: true``; ``verify_name_on_connect`` not turned
    off; no multicast scouting; and on a router ``access_control`` enabled with
    ``default_permission: "deny"``. A peer-mode configuration is never accepted: a peer mesh has
    no single place that enforces the access control.
    """
    problems: list[str] = []
    if s.mode not in ("client", "router"):
        problems.append(
            f'mode is "{s.mode}": use mode "client" (connected to the fleet\'s router) or '
            '"router"; a peer mesh has no router to enforce the access control'
        )
    plain = [e for e in (*s.connect, *s.listen) if _protocol(e) not in SECURE_PROTOCOLS]
    if plain:
        problems.append(
            f"endpoints without TLS: {', '.join(plain)}; use tls/HOST:PORT "
            "(and --connect tls/..., not tcp/...)"
        )
    if s.mode == "client" and not s.connect:
        problems.append("no connect endpoint: give the router's, e.g. --connect tls/base.lab:7447")
    if s.mode == "router" and not s.listen:
        problems.append("no listen endpoint: e.g. listen: {endpoints: ['tls/0.0.0.0:7447']}")
    if s.root_ca is None:
        problems.append(
            "transport/link/tls/root_ca_certificate is not set: name the fleet's ca.crt"
        )
    side = "listen" if s.mode == "router" else "connect"
    cert = s.listen_certificate if side == "listen" else s.connect_certificate
    key = s.listen_private_key if side == "listen" else s.connect_private_key
    if cert is None or key is None:
        problems.append(
            f"transport/link/tls/{side}_certificate and {side}_private_key must name this "
            "role's certificate and key"
        )
    if not s.enable_mtls:
        problems.append("transport/link/tls/enable_mtls is not true: mutual TLS is required")
    if not s.verify_name_on_connect:
        problems.append(
            "transport/link/tls/verify_name_on_connect is false: the router's certificate must "
            "match its address (add the address with make-certs.sh --router-host)"
        )
    if s.multicast_scouting:
        problems.append("scouting/multicast/enabled is true: turn it off")
    if s.mode == "router":
        if not s.acl_enabled:
            problems.append(
                "access_control is not enabled: generate the router's configuration with "
                "`carpush zenoh-config`"
            )
        elif s.acl_default_permission != "deny":
            problems.append('access_control/default_permission must be "deny"')
    return problems


# ------------------------------------------------------------------------------------------
# endpoints and credentials


def exposure(what: str, path: str, mode: int) -> str:
    """Why a secret file (a key, the fleet secret, run credentials) of permission bits ``mode``
    (``st_mode``) is not private: "" when only its owner may read or write it, else the
    problem and the fix. Group- and world-readable are both refused, as ssh refuses its keys."""
    if not mode & 0o077:
        return ""
    who = (
        "its group and others"
        if mode & 0o070 and mode & 0o007
        else ("its group" if mode & 0o070 else "others")
    )
    return f"{what} {path} is open to {who} (mode {mode & 0o777:o}): chmod 600 {path}"


RUN_DIR_PREFIX = "carpush-run-"


def run_dir_prefix(pid: int, start: int) -> str:
    """The name prefix of the credential directory of a run by process ``pid`` that started at
    ``start`` (clock ticks since boot; 0 unknown): what :func:`stale_run_dirs` reads back."""
    return f"{RUN_DIR_PREFIX}{pid}-{start}-"


def stale_run_dirs(names: Iterable[str], started: Callable[[int], int | None]) -> list[str]:
    """The credential directories among ``names`` whose run is over: ``started(pid)`` is the
    start time of process ``pid`` now (None: no such process; 0: unknown, then the pid alone
    decides). A directory of the old unnamed form (no pid) is left alone: its run is unknown."""
    out = []
    for name in names:
        parts = name[len(RUN_DIR_PREFIX) :].split("-") if name.startswith(RUN_DIR_PREFIX) else []
        if len(parts) < 3 or not parts[0].isdigit() or not parts[1].isdigit():
            continue
        pid, start = int(parts[0]), int(parts[1])
        now = started(pid)
        if now is None or (now and start and now != start):
            out.append(name)
    return out


def endpoint_host(endpoint: str) -> str:
    """The host part of a zenoh endpoint ``proto/host:port[?...][#...]`` (brackets of an IPv6
    address removed); raises CarpushError for an endpoint without ``proto/``."""
    if "/" not in endpoint:
        raise CarpushError(f"zenoh endpoint {endpoint!r} has no protocol (e.g. tls/HOST:7447)")
    addr = endpoint.split("/", 1)[1].split("#", 1)[0].split("?", 1)[0]
    if addr.startswith("["):
        return addr[1:].split("]", 1)[0]
    return addr.rsplit(":", 1)[0] if ":" in addr else addr


def is_loopback_endpoint(endpoint: str) -> bool:
    """True if ``endpoint`` reaches or listens on this machine only (127.0.0.0/8, ::1,
    localhost); 0.0.0.0, [::] and every other address or name are not."""
    import ipaddress

    host = endpoint_host(endpoint).lower()
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class Credentials:
    """zenoh user/password authentication (``transport/auth/usrpwd``): this process's ``user``
    and ``password`` and the ``dictionary_file`` of ``user:password`` lines it accepts."""

    user: str
    password: str
    dictionary_file: str

    @classmethod
    def from_dict(cls, doc: Any) -> Credentials:
        """From the JSON document ``carpush run`` writes; CarpushError naming what is wrong."""
        if not isinstance(doc, dict):
            raise CarpushError(
                "credentials must be a JSON object {user, password, dictionary_file}"
            )
        values: dict[str, str] = {}
        for name in ("user", "password", "dictionary_file"):
            v = doc.get(name)
            if not isinstance(v, str) or not v or "\n" in v or "\r" in v:
                raise CarpushError(f"credentials: {name} must be a non-empty one-line string")
            if name != "dictionary_file" and ":" in v:
                raise CarpushError(f"credentials: {name} must not contain ':'")
            values[name] = v
        return cls(**values)

    def usrpwd(self) -> dict[str, str]:
        """The value of zenoh's ``transport/auth/usrpwd``."""
        return {
            "user": self.user,
            "password": self.password,
            "dictionary_file": self.dictionary_file,
        }

    def to_dict(self) -> dict[str, str]:
        return self.usrpwd()
