"""The deployment bundle without a network: the CA and certificates, the generated Zenoh configurations and access
rules, `teleserver certs`, the router's configuration and its parser of Zenoh's access-control log."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
import zenoh
from cryptography import x509

from teleserver.cli import main as teleserver_main
from teleproto.keys import Keys
from teleserver.security.acl import access_control
from teleserver.security.ca import CertificateAuthority, CertSpec, common_name
from teleserver.security.denials import DenialLog
from teleserver.security.deployment import DeploymentSpec, create, load_spec
from teleserver.security.limits import RateLimits
from teleserver.security.roles import Identity, Rule, may_speak_as
from teleserver.security.router import RouterConfig, describe, zenoh_router_config
from teleserver.security.zconfig import check_client_id, identity_of, own_client_id


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _json5(path: Path) -> dict:
    """Our JSON5 files are JSON after a `//` comment header."""
    return json.loads("".join(ln for ln in path.read_text().splitlines(True) if not ln.startswith("//")))


def test_ca_issues_leaf_certificates_it_signed_with_the_names_they_are_dialled_by(tmp_path):
    ca = CertificateAuthority.create(tmp_path / "ca")
    leaf = ca.issue(CertSpec("router", dns_names=("localhost", "robot-pc"), ip_addresses=("127.0.0.1",)), tmp_path)
    cert = x509.load_pem_x509_certificate(leaf.certificate.read_bytes())
    cert.verify_directly_issued_by(ca.cert)  # raises if not signed by the CA
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["localhost", "robot-pc"]
    assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert common_name(leaf.certificate) == "router"
    assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert _mode(leaf.private_key) == 0o600 and _mode(tmp_path / "ca" / "ca.key") == 0o600
    other = CertificateAuthority.create(tmp_path / "other")
    with pytest.raises(Exception):
        cert.verify_directly_issued_by(other.cert)
    again = CertificateAuthority.load(tmp_path / "ca")  # the same CA back from its files
    again.issue(CertSpec("operator"), tmp_path)
    x509.load_pem_x509_certificate((tmp_path / "operator.pem").read_bytes()).verify_directly_issued_by(ca.cert)
    for bad in ({"common_name": ""}, {"common_name": "x", "ip_addresses": ("robot-pc",)},
                {"common_name": "x", "validity_days": 0}, {"common_name": "x", "dns_names": ("a b",)}):
        with pytest.raises(ValueError):
            CertSpec(**bad)
    with pytest.raises(FileNotFoundError, match="certs init"):
        CertificateAuthority.load(tmp_path / "nowhere")


def test_deployment_writes_one_zenoh_config_per_identity_that_zenoh_loads(tmp_path):
    dep = create(DeploymentSpec(port=7555, router_hosts=("robot-pc", "192.0.2.10")), tmp_path / "d")
    assert load_spec(dep.folder) == dep.spec
    for ident in dep.spec.identities:
        path = dep.config(ident.name)
        zenoh.Config.from_file(str(path))  # Zenoh accepts the file
        conf = _json5(path)
        assert conf["mode"] == "client" and conf["connect"]["endpoints"] == ["tls/robot-pc:7555"]
        assert conf["listen"]["endpoints"] == [] and conf["scouting"]["multicast"]["enabled"] is False
        tls = conf["transport"]["link"]["tls"]
        assert tls["enable_mtls"] and tls["verify_name_on_connect"]
        assert common_name(Path(tls["connect_certificate"])) == ident.name
        assert Path(tls["root_ca_certificate"]).read_bytes() == (dep.folder / "ca" / "ca.pem").read_bytes()
        assert conf["transport"]["auth"]["usrpwd"] == {"user": ident.name, "password": dep.passwords[ident.name]}
        assert _mode(path) == 0o600  # it holds a password
        assert not (dep.folder / ident.name / "ca.key").exists()  # the CA key stays in ca/
    zenoh.Config.from_file(str(dep.router_config))
    router = _json5(dep.router_config)
    assert router["mode"] == "router" and router["listen"]["endpoints"] == ["tls/0.0.0.0:7555"]
    assert router["transport"]["link"]["protocols"] == ["tls"]  # plain TCP is not even accepted
    users = Path(router["transport"]["auth"]["usrpwd"]["dictionary_file"])
    assert _mode(users) == 0o600
    assert sorted(users.read_text().split()) == sorted(f"{n}:{p}" for n, p in dep.passwords.items())
    san = x509.load_pem_x509_certificate(Path(router["transport"]["link"]["tls"]["listen_certificate"]).read_bytes())
    names = san.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert names.get_values_for_type(x509.DNSName) == ["robot-pc"]
    acl = router["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {s["id"]: (s["cert_common_names"], s["usernames"]) for s in acl["subjects"]} == {
        i.name: ([i.name], [i.name]) for i in dep.spec.identities}
    assert len(set(dep.passwords.values())) == len(dep.passwords)  # one secret each


def _allowed(acl: dict, name: str, message: str, flow: str) -> set[str]:
    rules = {r["id"]: r for r in acl["rules"]}
    (policy,) = [p for p in acl["policies"] if p["id"] == f"identity.{name}"]
    return {k for rid in policy["rules"] for k in rules[rid]["key_exprs"]
            if message in rules[rid]["messages"] and flow in rules[rid]["flows"]}


def test_access_rules_give_each_identity_only_its_own_writes_under_its_own_ids():
    keys = Keys("lab2")
    ids = [Identity(n, r) for n, r in (("alice", "operator"), ("bob", "operator"), ("act", "policy"),
                                       ("screen", "viewer"), ("logger", "recorder"), ("robot", "server"))]
    acl = access_control(ids, keys, by_certificate=True, by_username=False)
    p = "tele/lab2"
    own = lambda base, n: {f"{p}/{base}/{n}", f"{p}/{base}/{n}-$*"}  # noqa: E731  (N and N-*)
    puts = {i.name: _allowed(acl, i.name, "put", "ingress") for i in ids}
    assert puts == {
        "alice": own("operator/hand", "alice") | own("heartbeat", "alice"),
        "bob": own("operator/hand", "bob") | own("heartbeat", "bob"),
        "act": own("policy/action", "act") | own("heartbeat", "act"),
        "screen": own("heartbeat", "screen"),
        "logger": set(),
        "robot": {f"{p}/twin/setpoint", f"{p}/robot/state", f"{p}/glove/haptics", f"{p}/camera/*",
                  f"{p}/server/status"},
    }
    queries = {i.name: _allowed(acl, i.name, "query", "ingress") for i in ids}
    assert queries == {
        "alice": own("control/request", "alice") | own("recorder/request", "alice") | own("scene/reset", "alice")
        | own("scene/status", "alice"),
        "bob": own("control/request", "bob") | own("recorder/request", "bob") | own("scene/reset", "bob")
        | own("scene/status", "bob"),
        "act": own("scene/status", "act"), "screen": own("scene/status", "screen"),
        "logger": own("scene/status", "logger"), "robot": set()}  # the simulation's score: a read for everyone
    served = {f"{p}/control/request/**", f"{p}/recorder/request/**", f"{p}/scene/reset/**", f"{p}/scene/status/**"}
    assert _allowed(acl, "robot", "declare_queryable", "ingress") == served
    assert _allowed(acl, "robot", "query", "egress") == served
    assert _allowed(acl, "screen", "declare_queryable", "ingress") == set()
    assert _allowed(acl, "alice", "liveliness_token", "ingress") == own("alive/operator", "alice") | own(
        "alive/viewer", "alice")  # and a viewer of its own
    assert _allowed(acl, "screen", "liveliness_token", "ingress") == own("alive/viewer", "screen")
    for i in ids:  # everyone reads the robot's keys
        assert _allowed(acl, i.name, "declare_subscriber", "ingress") == {f"{p}/**"}
        assert _allowed(acl, i.name, "put", "egress") == {f"{p}/**"}
        assert _allowed(acl, i.name, "delete", "ingress") == set()
    (alice,) = [x for x in acl["policies"] if x["id"] == "identity.alice"]
    assert alice["subjects"] == ["alice"]
    assert acl["subjects"][0] == {"id": "alice", "cert_common_names": ["alice"]}  # by certificate only
    with pytest.raises(ValueError, match="authenticated identity"):
        access_control(ids, keys, by_certificate=False, by_username=False)
    with pytest.raises(ValueError, match="unique"):
        access_control([*ids, Identity("alice", "viewer")], keys, by_certificate=True, by_username=True)
    with pytest.raises(ValueError, match="could then act as"):  # alice-2 would be one of alice's own ids
        access_control([*ids, Identity("alice-2", "operator")], keys, by_certificate=True, by_username=True)
    with pytest.raises(ValueError, match="could then act as"):
        DeploymentSpec(identities=(Identity("op", "operator"), Identity("op-b", "operator")))
    assert may_speak_as("alice", "alice") and may_speak_as("alice", "alice-quest-2")
    assert not any(may_speak_as("alice", c) for c in ("alicex", "bob", "x-alice"))
    with pytest.raises(ValueError, match="valid"):
        Rule("x", ("publish",), ("ingress",), ("a",))
    with pytest.raises(ValueError, match="role"):
        Identity("eve", "admin")  # type: ignore[arg-type]


def test_rate_and_size_limits_in_the_router_config(tmp_path):
    dep = create(DeploymentSpec(port=7556), tmp_path / "d")
    router = _json5(dep.router_config)
    (streams,) = router["downsampling"]  # queries are not downsampled (see teleserver/security/limits.py)
    assert streams["flows"] == ["ingress"] and streams["messages"] == ["put", "delete"]
    assert {r["key_expr"]: r["freq"] for r in streams["rules"]} == {
        "tele/xarm7/operator/hand/**": 250.0, "tele/xarm7/policy/action/**": 250.0, "tele/xarm7/heartbeat/*": 50.0}
    (size,) = router["low_pass_filter"]
    assert size["size_limit"] == 64 * 1024 and "tele/xarm7/camera/*" not in size["key_exprs"]  # the server's own
    assert "tele/xarm7/operator/hand/**" in size["key_exprs"]
    with pytest.raises(ValueError, match="hand_hz"):
        RateLimits(hand_hz=0)
    assert identity_of(dep.config("viewer")) == ("viewer", "viewer")
    assert identity_of(dep.router_config) is None and identity_of(None) is None
    check_client_id(dep.config("operator"), "operator-1")  # the clients' defaults fit the default identities
    check_client_id(dep.config("policy"), "policy-1")
    check_client_id(None, "anything")  # unsecured: any id
    with pytest.raises(ValueError, match="--client-id operator-1"):
        check_client_id(dep.config("operator"), "quest-1")
    assert own_client_id(dep.config("operator"), "recorder-cli") == "operator-recorder-cli"
    assert own_client_id(dep.config("operator"), "operator-1") == "operator-1"
    assert own_client_id(None, "recorder-cli") == "recorder-cli"


def test_certs_command_init_add_show_and_its_errors(tmp_path, capsys):
    folder = tmp_path / "deploy"
    assert teleserver_main(["certs", "init", str(folder), "--robot", "lab2", "--router-host", "10.0.0.5",
                            "--identity", "alice:operator", "--identity", "robot:server",
                            "--mount-path", "/deploy"]) == 0
    out = capsys.readouterr().out
    assert "alice    : role operator" in out and "teleserver router --config" in out
    conf = _json5(folder / "alice" / "alice.json5")
    assert conf["connect"]["endpoints"] == ["tls/10.0.0.5:7447"]
    assert conf["transport"]["link"]["tls"]["connect_certificate"] == "/deploy/alice/alice.pem"  # as mounted
    assert teleserver_main(["certs", "init", str(folder)]) == 2  # never overwrites a CA by accident
    assert "already holds a deployment" in capsys.readouterr().err
    before = (folder / "router" / "users.txt").read_text()
    assert teleserver_main(["certs", "add", str(folder), "viewer1:viewer"]) == 0
    users = (folder / "router" / "users.txt").read_text()
    assert users.startswith(before) and "viewer1:" in users  # existing passwords kept
    acl = _json5(folder / "router" / "router.json5")["access_control"]
    assert ["viewer1"] == [p["subjects"] for p in acl["policies"] if p["id"] == "identity.viewer1"][0]
    cert = x509.load_pem_x509_certificate((folder / "viewer1" / "viewer1.pem").read_bytes())
    cert.verify_directly_issued_by(CertificateAuthority.load(folder / "ca").cert)  # the same CA
    assert teleserver_main(["certs", "add", str(folder), "alice:viewer"]) == 2
    assert "exists already" in capsys.readouterr().err
    assert teleserver_main(["certs", "show", str(folder)]) == 0
    assert "viewer1  : role viewer" in capsys.readouterr().out
    assert teleserver_main(["certs", "remove", str(folder), "alice"]) == 0  # withdrawn: no user, no subject
    router = _json5(folder / "router" / "router.json5")
    assert "alice" not in {s["id"] for s in router["access_control"]["subjects"]}
    assert not any(p["subjects"] == ["alice"] for p in router["access_control"]["policies"])
    assert "alice:" not in (folder / "router" / "users.txt").read_text() and not (folder / "alice").exists()
    assert teleserver_main(["certs", "remove", str(folder), "alice"]) == 2
    with pytest.raises(SystemExit):
        teleserver_main(["certs", "init", str(tmp_path / "x"), "--identity", "eve:admin"])
    assert "roles: operator" in capsys.readouterr().err
    with pytest.raises(ValueError, match="mtls needs tls"):
        DeploymentSpec(tls=False, mtls=True)
    with pytest.raises(ValueError, match="authenticate"):
        DeploymentSpec(mtls=False, usrpwd=False)


def test_plain_tcp_deployment_tells_identities_apart_by_username(tmp_path):
    dep = create(DeploymentSpec(tls=False, mtls=False), tmp_path)
    conf = _json5(dep.config("operator"))
    assert conf["connect"]["endpoints"] == ["tcp/localhost:7447"] and "tls" not in conf["transport"]["link"]
    router = _json5(dep.router_config)
    assert router["access_control"]["subjects"][0] == {"id": "operator", "usernames": ["operator"]}
    assert not (tmp_path / "ca").exists()


def test_router_config_from_flags_or_a_file(tmp_path):
    conf = zenoh_router_config(RouterConfig())
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]  # loopback by default
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert "no access control" in describe(conf)
    dep = create(DeploymentSpec(), tmp_path)
    conf = zenoh_router_config(RouterConfig(config_file=dep.router_config, listen=("tls/127.0.0.1:7999",)))
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/127.0.0.1:7999"]
    line = describe(conf)
    assert "mutual TLS" in line and "user/password" in line and "default deny, 5 identities" in line
    with pytest.raises(ValueError, match="not a file"):
        RouterConfig(config_file=tmp_path / "missing.json5")
    with pytest.raises(ValueError, match="proto/address"):
        RouterConfig(listen=("127.0.0.1:7447",))
    assert teleserver_main(["router", "--config", str(tmp_path / "missing.json5")]) == 2


# Lines in the shapes Zenoh 1.10 logs them (ANSI colours and Zenoh ids included, shortened).
_Z = "\x1b[2m2026-01-01T00:00:00Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-0 ThreadId(08) \x1b[2mzenoh::net::routing::interceptor" \
     "::access_control\x1b[0m\x1b[2m:\x1b[0m "
_SUBJECT = "aa11 on Interface(lo)+CertCommonName(viewer)+Username(viewer)+Transport(Tls)+aa11"


def test_denial_log_counts_real_denials_not_key_evaluations():
    log = DenialLog()
    lines = [
        _Z + "ACL (ingress): caching permissions for `tele/xarm7/operator/hand` ...",
        _Z + f"{_SUBJECT} is unauthorized to Query (ingress) on tele/xarm7/operator/hand",  # evaluation
        _Z + f"{_SUBJECT} is unauthorized to Put (ingress) on tele/xarm7/operator/hand",  # evaluation
        _Z + f"{_SUBJECT} is authorized to Declare/Undeclare Subscriber (ingress) on tele/xarm7/operator/hand",
        _Z + "Using cached result: aa11 is unauthorized to Put (ingress) on tele/xarm7/operator/hand",  # a message
        _Z + "Using cached result: aa11 is unauthorized to Put (ingress) on tele/xarm7/operator/hand",
        _Z + "Using cached result: bb22 is authorized to Put (ingress) on tele/xarm7/twin/setpoint",
        _Z + f"{_SUBJECT} is unauthorized to Query (ingress) on tele/xarm7/control/request",  # a real query
        _Z.replace("TRACE", "INFO") + "cc33 did not match any configured ACL subject. Default permission `Deny` "
                                      "will be applied on all messages",
    ]
    reports = [log.feed(ln) for ln in lines]
    assert reports[:4] == [None] * 4
    assert reports[4] == "DENIED put on tele/xarm7/operator/hand from viewer (ingress)"
    assert reports[5] is None and reports[6] is None  # counted, not printed again; authorized: nothing
    assert reports[7] == "DENIED query on tele/xarm7/control/request from viewer (ingress)"
    assert "matches no identity" in reports[8] and log.unmatched == ["cc33"]
    assert log.total == 3
    assert log.summary()[0].split() == ["2", "x", "DENIED", "put", "on", "tele/xarm7/operator/hand", "from",
                                        "viewer", "(ingress)"]
    assert log.feed("some other log line about access_control but in no known shape") is None
    assert log.feed("") is None


def test_denial_log_reports_refused_connections():
    log = DenialLog()
    tls = "\x1b[33m WARN\x1b[0m acc-0 ThreadId(05) \x1b[2mzenoh_link_tls::unicast\x1b[0m\x1b[2m:\x1b[0m "
    acc = " DEBUG acc-0 ThreadId(05) zenoh_transport::unicast::establishment::accept: "
    assert log.feed(" DEBUG acc-0 ThreadId(05) zenoh_link_tls::unicast: Accepted TLS connection on 127.0.0.1:7447: "
                    "127.0.0.1:51836. Common Name: operator.") is None
    assert log.feed(acc + "UsrPwd extension - Recv OpenSyn. Invalid password. at /src/usrpwd.rs:424.") == (
        "REFUSED a connection from 127.0.0.1:51836 (cert operator): wrong user/password")
    assert "no user/password" in log.feed(acc + "UsrPwd extension - Recv InitSyn. Expected extension. at /x.rs:1.")
    assert "no client certificate" in log.feed(tls + "peer sent no certificates. Hint: increase the system open "
                                                     "file limit.")
    assert "not signed by this deployment's CA" in log.feed(tls + "invalid peer certificate: BadSignature. Hint: x")
    assert "not TLS" in log.feed(tls + "received corrupt message of type InvalidContentType. Hint: x")
    assert sum(log.refused.values()) == 5 and log.total == 0


def test_a_viewer_beyond_loopback_must_be_asked_for(capsys):
    assert teleserver_main(["serve", "--viewer-host", "0.0.0.0"]) == 2  # refused before anything starts
    assert "--viewer-expose" in capsys.readouterr().err
    assert teleserver_main(["view", "--viewer-host", "192.0.2.7", "--duration", "0"]) == 2
    assert "anyone who reaches the page" in capsys.readouterr().err
