"""The fleet declared once: its roles, and for every key who sends what to whom.

Everything else is derived from the two tables here: the key builders of
:mod:`carpush_common.fleet.keys`, the access plan that verifies every sealed sample
(:func:`carpush_common.fleet.membership.allowed`), the real fleet's zenoh access control
(:func:`carpush_common.fleet.security.grants`), the Foxglove layout's channels and the key tables
of docs/safety.md and docs/security.md (``tests/fleet/test_topology.py`` keeps them equal).

One role vocabulary: the membership roles ``coordinator``, ``sim``, ``operator``, ``car/N`` and
``driver/N`` (plus ``recorder``, which seals nothing). On a real fleet each role holds a
certificate whose common name is :attr:`Role.certificate` (``world``, ``carN-controller``, ...:
the names ``deploy/make-certs.sh`` issues). Keys are written below ``carpush/<fleet>/``;
``{car}`` stands for a car's id, in keys and in role names. Python 3.8, no numpy: the car's
onboard adapter imports this module.
"""

from __future__ import annotations

from dataclasses import dataclass

CAR = "{car}"
ANY_MEMBER = "*"  # every sealing role may send (the e-stop: stopping is always allowed)
EVERY_CAR = "*"  # in a receiver, ``car/*``: every car's controller, on every car's key


@dataclass(frozen=True)
class Role:
    """One member kind. ``name``: its membership role (``car/{car}`` per car); ``certificate``:
    its certificate's common name on a real fleet; ``token``: its liveliness token below
    ``carpush-alive/<fleet>/`` (None: it holds none); ``reads_all``: it subscribes to every data
    key of the fleet; ``seals``: it seals what it sends (a member of the fleet)."""

    name: str
    certificate: str
    runs: str
    token: str | None = None
    reads_all: bool = False
    seals: bool = True

    @property
    def per_car(self) -> bool:
        return CAR in self.name

    def named(self, car: int | None = None) -> str:
        return self.name.replace(CAR, str(car)) if self.per_car else self.name

    def certificate_of(self, car: int | None = None) -> str:
        return self.certificate.replace(CAR, str(car)) if self.per_car else self.certificate


@dataclass(frozen=True)
class Flow:
    """One key and what travels on it. ``key`` below ``carpush/<fleet>/`` (``{car}``: per car);
    ``message``: the :mod:`~carpush_common.fleet.messages` class of its payloads (for a query,
    of its request, ``""`` for an empty one, and ``reply`` of its answer). A put flow's ``senders`` publish and its ``receivers`` subscribe; a query
    flow's ``senders`` answer (the queryable) and its ``receivers`` ask. ``sim_only``: the roles
    whose part in this flow exists only in a simulated fleet (the simulator's own car states and
    exact poses, the launcher's resets): the access plan allows them, a real fleet's router does
    not. A receiver ``car/*`` is every controller, subscribed to every car's key."""

    key: str
    message: str
    senders: tuple[str, ...]
    receivers: tuple[str, ...] = ()
    query: bool = False
    sim_only: tuple[str, ...] = ()
    reply: str = ""

    @property
    def per_car(self) -> bool:
        return CAR in self.key


ROLES: tuple[Role, ...] = (
    Role("coordinator", "coordinator", "carpush coordinator", token="coordinator", reads_all=True),
    Role("sim", "world", "carpush sim, or carpush mushr --world on a real fleet", token="sim"),
    Role("recorder", "recorder", "carpush record", reads_all=True, seals=False),
    Role("operator", "operator", "carpush mission, carpush estop, carpush run", reads_all=True),
    Role("car/{car}", "car{car}-controller", "carpush car --id N", token="car/{car}"),
    Role("driver/{car}", "car{car}-adapter", "carpush mushr --id N", token="driver/{car}"),
)
ROUTER_CERTIFICATE = "router"  # the real fleet's router: it enforces the plan, it has no grant

_EVERY_MEMBER_LISTENS = ("sim", "car/*", "driver/{car}")

FLOWS: tuple[Flow, ...] = (
    Flow("car/{car}/state", "CarState", ("sim", "driver/{car}"), ("car/*",), sim_only=("sim",)),
    Flow("car/{car}/cmd", "CarCommand", ("car/{car}",), ("driver/{car}",)),
    Flow("car/{car}/status", "CarStatus", ("car/{car}",)),
    Flow("car/{car}/reference", "SegmentReference", ("coordinator",), ("car/{car}",)),
    Flow("object/state", "ObjectState", ("sim",), ("car/*",)),
    Flow("clock", "ClockTick", ("sim",), ("car/*", "driver/{car}")),
    Flow("clock/ack", "TickAck", ("coordinator",), ("car/*",)),
    Flow("estop", "EmergencyStop", (ANY_MEMBER,), _EVERY_MEMBER_LISTENS),
    Flow("estop/release", "EmergencyStop", ("coordinator",), _EVERY_MEMBER_LISTENS),
    Flow("mission/heartbeat", "MissionHeartbeat", ("coordinator",), _EVERY_MEMBER_LISTENS),
    Flow("mission/status", "MissionStatus", ("coordinator",)),
    Flow("coordinator/leader", "LeaderClaim", ("coordinator",)),
    Flow("sim/truth/car/{car}", "CarState", ("sim",), sim_only=("sim",)),
    Flow("sim/truth/object", "ObjectState", ("sim",), sim_only=("sim",)),
    Flow("mission", "MissionRequest", ("coordinator",), ("operator",), True, reply="MissionStatus"),
    Flow("mission/status", "", ("coordinator",), ("operator",), True, reply="MissionStatus"),
    Flow(
        "sim/reset",
        "ResetRequest",
        ("sim",),
        ("operator", "coordinator"),
        query=True,
        sim_only=("operator",),
        reply="ClockTick",
    ),
    Flow("sim/stats", "", ("sim",), ("operator", "coordinator"), True, reply="SimStats"),
)


def role(name: str) -> Role:
    """The :class:`Role` of a role name (``car/3`` or ``car/{car}``); KeyError if none."""
    kind = name.split("/", 1)[0]
    for r in ROLES:
        if r.name.split("/", 1)[0] == kind:
            return r
    raise KeyError(name)


def match(rest: str) -> list[tuple[Flow, int | None]]:
    """The flows whose key is ``rest`` (a key below ``carpush/<fleet>/``), with the car id a
    per-car key names (None for the others)."""
    parts = rest.split("/")
    out: list[tuple[Flow, int | None]] = []
    for flow in FLOWS:
        pattern = flow.key.split("/")
        if len(pattern) != len(parts):
            continue
        car: int | None = None
        for want, got in zip(pattern, parts):
            if want == CAR:
                if not got.isdigit() or (got != "0" and got.startswith("0")):
                    break
                car = int(got)
            elif want != got:
                break
        else:
            out.append((flow, car))
    return out


def expand(name: str, car: int | None) -> str:
    """A role name of a flow with ``{car}`` filled in (the flow's own car)."""
    return name.replace(CAR, str(car)) if car is not None else name
