"""deploy.secure: the secure directory (permissions, certificates, credentials, the generated ACL)."""

from __future__ import annotations

import json
import stat
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509

from bus.authz import Principal
from bus.keyexpr import includes
from bus.keys import Keys
from bus.session import BusSettings, SecureDir, load_secure, zenoh_config
from deploy.secure import SecureError, acl_config, add_host, init_secure, parse_host, principals_for
from fabcore.errors import BusError
from fabcore.scenario import Scenario, load_scenario
from tests.conftest import REPO


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenario(REPO / "scenarios" / "paper.toml")


def test_init_writes_private_files_one_credential_per_process(tmp_path: Path, paper: Scenario) -> None:
    out = tmp_path / "sec"
    d = init_secure(paper, out, hosts={"localhost": [], "infra": ["10.0.0.1", "infra.lan"]})
    for p in [out, *out.rglob("*")]:
        mode = stat.S_IMODE(p.stat().st_mode)
        assert mode == (0o700 if p.is_dir() else 0o600), (p, oct(mode))
    users = {Path(p).stem for p in (out / "credentials").iterdir()}
    want = {f"robot-{r.id}" for r in paper.robots} | {f"machine-{m.id}" for m in paper.machines} | \
        {f"order-{o.id}" for o in paper.orders} | {"plant", "blackboard-bb", "launcher", "viewer",
                                                   "router-localhost", "router-infra"}
    assert users == want
    passwords = [json.loads(d.credential(u).read_text())["password"] for u in users]
    assert len(set(passwords)) == len(passwords) and all(len(p) >= 24 for p in passwords)
    lines = d.users_file.read_text().splitlines()
    assert sorted(line.split(":", 1)[0] for line in lines) == sorted(want)
    with pytest.raises(SecureError, match="already holds a CA"):
        init_secure(paper, out, hosts={"localhost": []})


def test_host_certificates_are_signed_by_the_ca_for_their_addresses(tmp_path: Path, paper: Scenario) -> None:
    d = init_secure(paper, tmp_path / "sec", hosts={"localhost": [], "infra": ["10.0.0.1", "infra.lan"]})
    ca = x509.load_pem_x509_certificate(d.ca_cert.read_bytes())
    expected = {"localhost": {"localhost", "127.0.0.1", "::1"}, "infra": {"infra", "10.0.0.1", "infra.lan"}}
    for host, names in expected.items():
        cert = x509.load_pem_x509_certificate(d.host_cert(host).read_bytes())
        cert.verify_directly_issued_by(ca)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        got = {str(n) for n in san.get_values_for_type(x509.DNSName)} | \
            {str(n) for n in san.get_values_for_type(x509.IPAddress)}
        assert got == names
        assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.path_length == 0


def test_add_host_issues_a_certificate_and_regenerates_dictionary_and_acl(tmp_path: Path, paper: Scenario) -> None:
    d = init_secure(paper, tmp_path / "sec", hosts={"localhost": []})
    add_host(d.root, "robots", ["10.0.0.3"])
    assert d.hosts() == ["localhost", "robots"]
    assert any(line.startswith("router-robots:") for line in d.users_file.read_text().splitlines())
    acl = json.loads(d.acl_file.read_text())
    assert {"id": "router-robots", "usernames": ["router-robots"]} in acl["subjects"]
    with pytest.raises(SecureError, match="already"):
        add_host(d.root, "robots", [])
    d.ca_key.unlink()
    with pytest.raises(SecureError, match="CA key"):
        add_host(d.root, "plant", [])
    with pytest.raises(SecureError, match="invalid host address"):
        init_secure(paper, tmp_path / "other", hosts={"h": ["bad address"]})


def test_parse_host() -> None:
    assert parse_host("infra=10.0.0.1,infra.lan") == ("infra", ["10.0.0.1", "infra.lan"])
    assert parse_host("localhost") == ("localhost", [])


def _rules_of(acl: dict[str, Any], username: str) -> list[dict[str, Any]]:
    policies = [p for p in acl["policies"] if username in p["subjects"]]
    ids = {r for p in policies for r in p["rules"]}
    return [r for r in acl["rules"] if r["id"] in ids]


def _allowed(acl: dict[str, Any], username: str, message: str, flow: str, key: str) -> bool:
    return any(message in r["messages"] and flow in r["flows"] and any(includes(e, key) for e in r["key_exprs"])
               for r in _rules_of(acl, username))


def test_acl_default_deny_each_role_its_own_keys(paper: Scenario) -> None:
    k = Keys(paper.site)
    acl = acl_config(principals_for(paper, hosts=["localhost"]), k)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    assert _allowed(acl, "robot-R1", "put", "ingress", k.cmd("R1"))
    assert not _allowed(acl, "robot-R1", "put", "ingress", k.cmd("R2"))
    assert not _allowed(acl, "robot-R1", "put", "ingress", k.posture("R1"))
    assert _allowed(acl, "plant", "put", "ingress", k.posture("R1"))
    assert _allowed(acl, "robot-R1", "declare_queryable", "ingress", k.bid("robot", "R1"))
    assert not _allowed(acl, "robot-R1", "declare_queryable", "ingress", k.bid("robot", "R2"))
    assert not _allowed(acl, "robot-R1", "liveliness_token", "ingress", k.alive("robot", "R2"))
    assert _allowed(acl, "order-O1", "query", "ingress", k.award("machine", "M1"))
    assert not _allowed(acl, "machine-M1", "query", "ingress", k.award("robot", "R1"))
    assert _allowed(acl, "viewer", "declare_subscriber", "ingress", k.everything())
    assert not any(_allowed(acl, "viewer", m, "ingress", k.cmd("R1")) for m in ("put", "delete"))
    assert not any(_allowed(acl, u, "delete", "ingress", k.task("T1")) for u in ("order-O1", "robot-R1", "launcher"))
    # The admin space is closed to every agent (only linked routers get more than the site's keys).
    for p in principals_for(paper, hosts=["localhost"]):
        if p.role != "router":
            assert not any(_allowed(acl, p.username, m, f, "@/abc/router") for m in ("query", "put")
                           for f in ("ingress", "egress")), p
    assert _allowed(acl, "router-localhost", "put", "ingress", k.posture("R1"))


def test_the_generated_acl_and_secure_settings_make_a_valid_zenoh_config(tmp_path: Path, paper: Scenario) -> None:
    d = init_secure(paper, tmp_path / "sec", hosts={"localhost": []})
    router = load_secure(d.root, username="router-localhost", host="localhost")
    conf = zenoh_config(BusSettings(site="demo", mode="router", listen=("tls/127.0.0.1:0",), secure=router))
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    client = load_secure(d.root, username="robot-R1")
    assert "password" not in repr(client)
    c = zenoh_config(BusSettings(site="demo", connect=("tls/127.0.0.1:7447",), secure=client))
    assert json.loads(c.get_json("transport/auth/usrpwd/user")) == "robot-R1"
    with pytest.raises(BusError, match="not TLS"):
        zenoh_config(BusSettings(site="demo", connect=("tcp/127.0.0.1:7447",), secure=client))
    with pytest.raises(BusError, match="no credential"):
        load_secure(d.root, username="robot-R9")
    with pytest.raises(BusError, match="lacks"):
        load_secure(d.root, username="router-localhost", host="elsewhere")
    assert isinstance(conf, zenoh.Config)
    assert SecureDir(d.root).hosts() == ["localhost"]
    assert Principal.parse("router-localhost").role == "router"
