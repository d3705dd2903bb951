"""The fleet's security policy without a network: role grants, the generated access control,
the secure-configuration check, endpoints, credentials (real sessions: test_security_zenoh.py)."""

from __future__ import annotations

import inspect
import json
import re
from pathlib import Path

import pytest
import zenoh

from carpush_common.errors import CarpushError
from carpush_common.fleet import keys, security
from services import transport
from services.cli.zenoh_config import main as zenoh_config_main
from services.zenoh_config import flow_table, permission_table

F = "lab"
N = 2
ROOT = Path(__file__).resolve().parents[2]


def publishers_of(key: str) -> set[str]:
    """The roles whose grant lets them put on ``key`` (a concrete key)."""
    k = zenoh.KeyExpr(key)
    return {
        role
        for role, g in security.grants(F, N).items()
        if any(zenoh.KeyExpr(p).includes(k) for p in g.publish)
    }


def readers_of(key: str) -> set[str]:
    k = zenoh.KeyExpr(key)
    return {
        role
        for role, g in security.grants(F, N).items()
        if any(zenoh.KeyExpr(p).includes(k) for p in g.subscribe)
    }


MEMBERS_BUT_RECORDER = set(security.roles(N)) - {security.ROUTER, security.RECORDER}
# The access-control plan (docs/security.md): who may put on each data key of a 2-car fleet.
PLAN: dict[str, set[str]] = {
    keys.car_state(F, 0): {"car0-adapter"},
    keys.car_state(F, 1): {"car1-adapter"},
    keys.car_cmd(F, 0): {"car0-controller"},
    keys.car_cmd(F, 1): {"car1-controller"},
    keys.car_status(F, 0): {"car0-controller"},
    keys.car_status(F, 1): {"car1-controller"},
    keys.car_reference(F, 0): {"coordinator"},
    keys.car_reference(F, 1): {"coordinator"},
    keys.object_state(F): {"world"},
    keys.clock(F): {"world"},
    keys.clock_ack(F): {"coordinator"},
    keys.estop(F): MEMBERS_BUT_RECORDER,
    keys.estop_release(F): {"coordinator"},
    keys.mission_heartbeat(F): {"coordinator"},
    keys.coordinator_leader(F): {"coordinator"},
    keys.mission_status(F): {"coordinator"},
    # a simulator's exact states (scoring): a real fleet has none, and a simulated one runs on
    # carpush run's per-run credential rather than this access control
    keys.sim_truth_car(F, 0): set(),
    keys.sim_truth_car(F, 1): set(),
    keys.sim_truth_object(F): set(),
    # queried, not put: nobody publishes on them
    keys.mission(F): set(),
    keys.sim_reset(F): set(),
    keys.sim_stats(F): set(),
}


def every_concrete_key() -> dict[str, str]:
    """Every key keys.py builds for a 2-car fleet, by function name (wildcards and roots left out)."""
    out = {}
    for name, fn in inspect.getmembers(keys, inspect.isfunction):
        params = list(inspect.signature(fn).parameters)
        if fn.__module__ != keys.__name__ or name.startswith("_") or params[:1] != ["fleet"]:
            continue
        if name.endswith(("_all", "_root", "_of")) or name.startswith(("service_", "check_")):
            continue
        if params == ["fleet"]:
            out[name] = fn(F)
        elif params == ["fleet", "car"]:
            for i in range(N):
                out[f"{name}({i})"] = fn(F, i)
    return out


def test_every_key_of_keys_py_is_in_the_plan() -> None:
    # a new key needs a line in PLAN and a grant in security.grants (or this fails)
    data = {n: k for n, k in every_concrete_key().items() if not k.startswith(keys.ALIVE_ROOT)}
    assert set(data.values()) == set(PLAN), set(data.values()) ^ set(PLAN)


@pytest.mark.parametrize("key", sorted(PLAN))
def test_only_the_planned_roles_may_publish(key: str) -> None:
    assert publishers_of(key) == PLAN[key]


def test_the_recorder_and_the_operator_only_read() -> None:
    g = security.grants(F, N)
    assert g[security.RECORDER].publish == () and g[security.RECORDER].serve == ()
    assert g[security.RECORDER].ask == () and g[security.RECORDER].tokens == ()
    assert g[security.OPERATOR].publish == (keys.estop(F),)
    # everything the fleet publishes has a reader
    for key, pubs in PLAN.items():
        if pubs:
            assert readers_of(key) - {security.RECORDER, security.OPERATOR}, key


def test_each_role_declares_only_its_own_liveliness_token() -> None:
    tokens = {role: g.tokens for role, g in security.grants(F, N).items()}
    assert tokens["coordinator"] == (keys.alive_coordinator(F),)
    assert tokens["world"] == (keys.alive_sim(F),)
    assert tokens["car1-controller"] == (keys.alive_car(F, 1),)
    assert tokens["car1-adapter"] == (keys.alive_driver(F, 1),)
    alive = {k for n, k in every_concrete_key().items() if k.startswith(keys.ALIVE_ROOT)}
    assert {t for ts in tokens.values() for t in ts} == alive


def test_access_control_is_default_deny_with_one_subject_per_role() -> None:
    acl = security.access_control(F, N)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    roles = [r for r in security.roles(N) if r != security.ROUTER]
    assert [s["cert_common_names"] for s in acl["subjects"]] == [[r] for r in roles]
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids))
    assert all(r["permission"] == "allow" for r in acl["rules"])
    used = {rid for p in acl["policies"] for rid in p["rules"]}
    assert used == set(ids)
    # no rule lets anyone delete, and only the publish rules allow put in
    assert not any("delete" in r["messages"] for r in acl["rules"])
    puts_in = [r for r in acl["rules"] if "put" in r["messages"] and "ingress" in r["flows"]]
    assert all(r["id"].endswith("/publish") for r in puts_in)
    # zenoh accepts it
    zenoh.Config.from_json5(json.dumps({"access_control": acl}))


def test_roles_and_their_names() -> None:
    assert security.roles(1) == [
        "router",
        "coordinator",
        "world",
        "recorder",
        "operator",
        "car0-controller",
        "car0-adapter",
    ]
    for bad in (0, -1, True, 1.5):
        with pytest.raises(CarpushError):
            security.roles(bad)  # type: ignore[arg-type]
    with pytest.raises(CarpushError):
        security.controller_role(-1)


def test_make_certs_script_knows_the_same_roles() -> None:
    text = (ROOT / "deploy" / "make-certs.sh").read_text()
    base = re.search(r"^ROLES=\((.*)\)$", text, re.M)
    assert base is not None and base.group(1).split() == list(security.BASE_ROLES)
    assert '"car$i-controller" "car$i-adapter"' in text
    assert security.controller_role(3) == "car3-controller"
    assert security.adapter_role(3) == "car3-adapter"


def secure_client() -> security.LinkSecurity:
    cfg = security.client_config("car0-adapter", "/etc/carpush/certs", ["tls/base.lab:7447"])
    return transport.link_security(zenoh.Config.from_json5(json.dumps(cfg)))


def secure_router() -> security.LinkSecurity:
    cfg = security.router_config(F, N, "/etc/carpush/certs")
    return transport.link_security(zenoh.Config.from_json5(json.dumps(cfg)))


def test_generated_configurations_are_secure() -> None:
    assert security.secure_problems(secure_client()) == []
    assert security.secure_problems(secure_router()) == []
    s = secure_client()
    assert s.connect_private_key == "/etc/carpush/certs/car0-adapter.key"
    assert s.private_keys() == ["/etc/carpush/certs/car0-adapter.key"]


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"mode": "peer"}, 'mode is "peer"'),
        ({"connect": ("tcp/base.lab:7447",)}, "endpoints without TLS: tcp/base.lab:7447"),
        ({"connect": ()}, "no connect endpoint"),
        ({"root_ca": None}, "root_ca_certificate"),
        ({"connect_private_key": None}, "connect_certificate and connect_private_key"),
        ({"enable_mtls": False}, "enable_mtls"),
        ({"verify_name_on_connect": False}, "verify_name_on_connect"),
        ({"multicast_scouting": True}, "multicast"),
    ],
)
def test_each_missing_piece_of_a_client_is_named(change: dict, needle: str) -> None:
    import dataclasses

    problems = security.secure_problems(dataclasses.replace(secure_client(), **change))
    assert len(problems) == 1 and needle in problems[0], problems


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"acl_enabled": False}, "access_control is not enabled"),
        ({"acl_default_permission": "allow"}, 'default_permission must be "deny"'),
        ({"listen": ("tcp/0.0.0.0:7447",)}, "endpoints without TLS"),
        ({"listen": ()}, "no listen endpoint"),
        ({"listen_certificate": None}, "listen_certificate and listen_private_key"),
    ],
)
def test_each_missing_piece_of_a_router_is_named(change: dict, needle: str) -> None:
    import dataclasses

    problems = security.secure_problems(dataclasses.replace(secure_router(), **change))
    assert len(problems) == 1 and needle in problems[0], problems


def test_the_defaults_are_not_secure_and_say_what_to_do() -> None:
    problems = transport.security_problems(transport.build_config("client", ["tcp/1.2.3.4:7447"]))
    assert len(problems) == 4
    text = "\n".join(problems)
    assert "tls/HOST:PORT" in text and "ca.crt" in text and "mutual TLS" in text


@pytest.mark.parametrize(
    ("endpoint", "host", "loopback"),
    [
        ("tcp/127.0.0.1:7447", "127.0.0.1", True),
        ("tls/localhost:7447", "localhost", True),
        ("tcp/[::1]:7447", "::1", True),
        ("tcp/127.3.0.1:0#iface=lo", "127.3.0.1", True),
        ("tcp/0.0.0.0:7447", "0.0.0.0", False),
        ("tcp/[::]:7447", "::", False),
        ("tls/192.168.1.10:7447?prio=1", "192.168.1.10", False),
        ("tls/base.lab:7447", "base.lab", False),
    ],
)
def test_endpoint_hosts(endpoint: str, host: str, loopback: bool) -> None:
    assert security.endpoint_host(endpoint) == host
    assert security.is_loopback_endpoint(endpoint) is loopback


def test_talks_off_machine() -> None:
    assert not transport.talks_off_machine(transport.build_config())  # peer on loopback
    assert not transport.talks_off_machine(transport.build_config("router"))
    assert transport.talks_off_machine(transport.build_config("client", ["tcp/10.0.0.2:7447"]))
    assert transport.talks_off_machine(
        transport.build_config("router", listen=["tcp/0.0.0.0:7447"])
    )
    with pytest.raises(CarpushError):
        security.endpoint_host("127.0.0.1:7447")


def test_credentials_are_validated() -> None:
    c = security.Credentials.from_dict({"user": "u", "password": "p", "dictionary_file": "/d"})
    assert c.usrpwd() == {"user": "u", "password": "p", "dictionary_file": "/d"}
    bad: object
    for bad in (
        [],
        {"user": "u", "password": "p"},
        {"user": "u:x", "password": "p", "dictionary_file": "/d"},
        {"user": "u", "password": "p\n", "dictionary_file": "/d"},
        {"user": "", "password": "p", "dictionary_file": "/d"},
        {"user": "u", "password": 3, "dictionary_file": "/d"},
    ):
        with pytest.raises(CarpushError):
            security.Credentials.from_dict(bad)


def test_load_credentials_refuses_a_file_others_can_read(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"user": "u", "password": "p", "dictionary_file": "/d"}))
    path.chmod(0o644)
    with pytest.raises(CarpushError, match="chmod 600"):
        transport.load_credentials(path)
    path.chmod(0o600)
    assert transport.load_credentials(path).user == "u"
    path.write_text("not json")
    with pytest.raises(CarpushError, match="not JSON"):
        transport.load_credentials(path)
    with pytest.raises(CarpushError, match="cannot read"):
        transport.load_credentials(tmp_path / "missing.json")


def test_zenoh_config_writes_every_role(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = zenoh_config_main(
        [
            "--fleet",
            F,
            "--cars",
            "3",
            "--certs",
            "/etc/c",
            "--router",
            "tls/10.0.0.1:7447",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    names = sorted(p.stem for p in tmp_path.glob("*.json5"))
    assert names == sorted(security.roles(3))
    for p in tmp_path.glob("*.json5"):
        cfg = zenoh.Config.from_file(str(p))
        assert security.secure_problems(transport.link_security(cfg)) == [], p.name
    car2 = zenoh.Config.from_file(str(tmp_path / "car2-adapter.json5"))
    assert (
        json.loads(car2.get_json("transport/link/tls/connect_certificate"))
        == "/etc/c/car2-adapter.crt"
    )
    assert zenoh_config_main(["--out", str(tmp_path), "--router", "tcp/10.0.0.1:7447"]) == 2
    assert "tls/HOST:PORT" in capsys.readouterr().err
    assert zenoh_config_main(["--out", str(tmp_path)]) == 2


def test_docs_show_the_generated_permission_table() -> None:
    docs = (ROOT / "docs" / "security.md").read_text()
    assert permission_table(F, N) in docs, "regenerate: carpush zenoh-config --table"


def test_the_systemd_units_and_onboard_script_name_generated_role_files() -> None:
    used = []
    for unit in (ROOT / "deploy" / "systemd").glob("*.service"):
        used += re.findall(r"CARPUSH_ZENOH_DIR\}?/([\w%-]+)\.json5", unit.read_text())
    used += re.findall(
        r"CARPUSH_ZENOH_DIR/([\w$-]+)\.json5", (ROOT / "deploy" / "onboard.sh").read_text()
    )
    # router, coordinator, world, car@, mushr@ (its dry run and the adapter), onboard.sh x2
    assert len(used) == 8, used
    roles = set(security.roles(1))
    for name in used:
        assert name.replace("%i", "0").replace("$ID", "0") in roles, name


def test_docs_show_the_fleet_s_table() -> None:
    docs = (ROOT / "docs" / "safety.md").read_text()
    assert flow_table() in docs, "regenerate: carpush zenoh-config --flows"
