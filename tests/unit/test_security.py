"""The secure profile's policy table and settings: built from the topic list, deny by default, only control
commands, only the owner serves a verb, viewers and the recorder read only; BusOptions/make_config wiring."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dronestab import security
from dronestab.bus import BusError, BusOptions, make_config
from dronestab.certs import make_certs
from schemas import topics


def _rules_of(acl: dict, role: str) -> list[dict]:
    ids = [r for p in acl["policies"] if role in p["subjects"] for r in p["rules"]]
    return [r for r in acl["rules"] if r["id"] in ids]


def _may(acl: dict, role: str, message: str, key: str) -> bool:
    """Whether an ingress rule of `role` (or of every authenticated role) allows `message` on exactly `key`."""
    import zenoh

    for r in _rules_of(acl, role) + _rules_of(acl, "authenticated"):
        applies = message in r["messages"] and "ingress" in r["flows"]
        if applies and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"]):
            return True
    return False


def test_policy_denies_by_default_and_only_control_commands() -> None:
    acl = security.access_control()
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    cmd = topics.key("ardrone", topics.CONTROL_COMMAND)
    assert [role for role in security.ROLES if _may(acl, role, "put", cmd)] == ["control"]
    for role in ("viewer", "recorder"):
        assert not any(_may(acl, role, "put", topics.key("d1", t)) for t in topics.TOPICS), role
        assert not any(_may(acl, role, "query", topics.ops_key("d1", v)) for v in topics.OPS_VERBS), role
        assert _may(acl, role, "declare_subscriber", topics.key("d1", topics.LINK_VIDEO))


def test_every_topic_has_a_publisher_and_every_verb_one_server() -> None:
    acl = security.access_control()
    for t in topics.TOPICS:
        assert any(_may(acl, r, "put", topics.key("ardrone", t)) for r in security.ROLES), f"nobody may publish {t}"
    for v in topics.OPS_VERBS:
        servers = [r for r in security.ROLES if _may(acl, r, "declare_queryable", topics.ops_key("ardrone", v))]
        assert len(servers) == (0 if v == "status" else 1), f"ops/{v} served by {servers}"  # nobody serves status
        askers = [r for r in security.ROLES if _may(acl, r, "query", topics.ops_key("ardrone", v))]
        assert "operator" in askers and "viewer" not in askers
    land = topics.ops_key("ardrone", "land")
    assert _may(acl, "supervisor", "query", land) and not _may(acl, "supervisor", "query", land[:-4] + "takeoff")


def test_liveliness_tokens_only_under_ones_own_names() -> None:
    acl = security.access_control()
    alive = lambda s: topics.alive_key("ardrone", s)  # noqa: E731
    assert _may(acl, "control", "liveliness_token", alive("control"))
    assert not _may(acl, "viewer", "liveliness_token", alive("control"))
    assert _may(acl, "operator", "liveliness_token", alive("ctl-1234"))
    assert not _may(acl, "operator", "liveliness_token", alive("link"))
    assert _may(acl, "vision", "liveliness_token", alive("mapper"))


def test_bad_grant_tables_refused() -> None:
    with pytest.raises(security.SecurityError, match="not a topic"):
        security.access_control({"link": security.Grant(publish=("link/nowhere",))})
    with pytest.raises(security.SecurityError, match="not an ops verb"):
        security.access_control({"link": security.Grant(serve=("fly",))})
    with pytest.raises(security.SecurityError, match="served by both"):
        security.access_control({"link": security.Grant(serve=("land",)), "sim": security.Grant(serve=("land",))})
    with pytest.raises(security.SecurityError, match="unknown role"):
        security.access_control({"pilot": security.Grant()})


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("c") / "bus"
    make_certs(d, services=("link", "control"))
    return d


def test_secure_options_switch_to_mutual_tls(certs: Path) -> None:
    conf = make_config(BusOptions(connect=("tcp/127.0.0.1:7447",), secure_dir=certs, identity="control"))
    get = lambda k: json.loads(conf.get_json(k))  # noqa: E731
    assert get("connect/endpoints") == ["tls/127.0.0.1:7447"]
    assert get("transport/link/protocols") == ["tls"]
    assert get("transport/link/tls/connect_certificate") == str(certs / "control.crt")
    assert get("transport/link/tls/connect_private_key") == str(certs / "control.key")
    assert get("transport/link/tls/root_ca_certificate") == str(certs / "ca.crt")
    assert get("transport/link/tls/enable_mtls") is True and get("transport/link/tls/verify_name_on_connect") is True
    assert get("access_control/enabled") is False  # a client: the router enforces the policy
    router = make_config(BusOptions(mode="router", connect=(), listen=("tcp/127.0.0.1:7447",), secure_dir=certs,
                                    identity="router"))  # fmt: skip
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(router.get_json("access_control/default_permission")) == "deny"
    assert json.loads(router.get_json("access_control/enabled")) is True


def test_default_options_stay_plain_loopback_tcp() -> None:
    conf = make_config(BusOptions())
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("transport/link/protocols")) is None
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) is None
    assert json.loads(conf.get_json("access_control/enabled")) is False


def test_secure_options_refused_clearly(certs: Path, tmp_path) -> None:
    with pytest.raises(BusError, match="go together"):
        BusOptions(secure_dir=certs)
    with pytest.raises(BusError, match="no such folder"):
        BusOptions(secure_dir=tmp_path / "none", identity="link")
    with pytest.raises(BusError, match=r"viewer.crt missing \(identities there: control, link, operator, router\)"):
        BusOptions(secure_dir=certs, identity="viewer")
    with pytest.raises(BusError, match="TLS"):
        BusOptions(connect=("udp/127.0.0.1:7447",), secure_dir=certs, identity="link")
    with pytest.raises(BusError, match="bad identity"):
        BusOptions(secure_dir=certs, identity="../link")


def test_cli_default_identity_is_the_commands_role(certs: Path) -> None:
    from dronestab.cli import _bus_options, build_parser

    opts = _bus_options(build_parser().parse_args(["control", "--secure", str(certs)]))
    assert isinstance(opts, BusOptions) and opts.identity == "control"
    opts = _bus_options(build_parser().parse_args(["ctl", "status", "--secure", str(certs)]))
    assert isinstance(opts, BusOptions) and opts.identity == "operator"
    with pytest.raises(BusError, match="needs --secure"):
        _bus_options(build_parser().parse_args(["control", "--identity", "control"]))
