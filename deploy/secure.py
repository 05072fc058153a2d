"""``microfab secure init|add-host|acl``: the site's CA, host certificates, agent credentials and the ACL.

Requires: a scenario (its site id and the ids of its robots, machines and orders) and the ``cryptography``
library. Provides a secure directory (layout: ``bus.session.SecureDir``; every file 0600, every directory
0700) that ``--secure DIR`` reads:

- ``ca/ca.pem``, ``ca/ca.key``: the site's certificate authority (EC P-256). The key only signs host
  certificates (``add-host``); keep it off the cell's hosts;
- ``hosts/<host>/{cert,key}.pem``: one certificate per host, presented by that host's router; its subject
  alternative names are the host's addresses (``localhost`` gets 127.0.0.1 and ::1);
- ``credentials/<username>.json``: one zenoh user/password per process (``robot-R1``, ``machine-M2``,
  ``order-O1``, ``plant``, ``blackboard-bb``, ``launcher``, ``viewer``, ``router-<host>``);
- ``router/users.txt`` (the routers' password dictionary) and ``router/acl.json`` (the zenoh
  ``access_control`` section generated from ``bus.authz.rights_for``: default deny, a subject per
  username, each role exactly its rights);
- ``site.json``: the site, the scenario's name, the hosts and their addresses and the principals (what
  ``add-host`` regenerates the dictionary and the ACL from).

Why user/password over server-authenticated TLS rather than mutual TLS: the ACL must tell the agents of a
host apart (R1 and R2 on the same host have different rights), so an identity is per process, not per host.
zenoh's ACL matches ``usernames`` on every link type, a credential is a small file an agent reads at start
and is revoked by dropping its line from the dictionary; TLS (the routers' certificates, verified against
the site CA) still encrypts every link and authenticates the router to the client, so a password is never
sent to an impostor or in clear (zenoh's usrpwd is a challenge-response inside the TLS session). mTLS would
need a key pair and a certificate per process (ACL by ``cert_common_names``), i.e. the CA's key on every
host that starts an agent, and zenoh's TLS links carry no per-agent identity otherwise. The cost: the
routers hold every password (the dictionary), so a router host is as trusted as the CA's operator.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import secrets
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from bus.authz import Principal, Rights, rights_for
from bus.keys import Keys
from bus.session import SecureDir
from fabcore.errors import MicrofabError
from fabcore.scenario import Scenario

CA_DAYS = 3650
HOST_DAYS = 825
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                "liveliness_query", "declare_liveliness_subscriber")
LOCAL_ADDRESSES = ("localhost", "127.0.0.1", "::1")


class SecureError(MicrofabError):
    """A secure directory cannot be made or changed (exists already, lacks the CA key, a bad address)."""


# --- files with restrictive permissions ----------------------------------------------------------
def _mkdir_private(path: Path) -> None:
    """Create ``path`` and every missing parent as 0700 (``Path.mkdir(parents=True)`` would give the parents
    the umask's mode)."""
    missing = [p for p in (path, *path.parents) if not p.exists()]
    for p in reversed(missing):
        p.mkdir(mode=0o700)
        os.chmod(p, 0o700)  # mkdir's mode is filtered by the umask


def write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` as 0600 (its directories 0700), atomically: a temporary file created 0600
    in the same directory, then renamed over ``path``."""
    _mkdir_private(path.parent)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# --- certificates -----------------------------------------------------------------------------------
def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem_cert(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def make_ca(site: str, *, now: datetime.datetime | None = None) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A self-signed CA for ``site`` (may sign end-entity certificates only: path length 0)."""
    now = now or datetime.datetime.now(datetime.UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "microfab"),
                      x509.NameAttribute(NameOID.COMMON_NAME, f"microfab {site} CA")])
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _san(addresses: Iterable[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for a in addresses:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(a)))
        except ValueError:
            if not a or any(c in a for c in " /:@"):
                raise SecureError(f"invalid host address {a!r}: an IP address or a DNS name") from None
            out.append(x509.DNSName(a))
    return out


def host_addresses(name: str, addresses: Sequence[str]) -> list[str]:
    """The names a host's certificate is valid for: its name, the given addresses, and for ``localhost``
    the loopback addresses; deduplicated, in order."""
    out = [name, *addresses, *(LOCAL_ADDRESSES if name == "localhost" else ())]
    return list(dict.fromkeys(out))


def issue_host_cert(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate, host: str,
                    addresses: Sequence[str], *, now: datetime.datetime | None = None,
                    ) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A key and a certificate for ``host`` (CN = host, SAN = its addresses), signed by the CA; valid for
    TLS servers and clients (a router both listens and connects to other routers)."""
    now = now or datetime.datetime.now(datetime.UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "microfab"),
                                     x509.NameAttribute(NameOID.COMMON_NAME, host)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=HOST_DAYS))
            .add_extension(x509.SubjectAlternativeName(_san(host_addresses(host, addresses))), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


# --- principals and the ACL ---------------------------------------------------------------------------
def principals_for(scenario: Scenario, *, hosts: Iterable[str],
                   blackboards: Sequence[str] = ("bb",)) -> list[Principal]:
    """Every identity of a cell: its robots, machines and orders, the plant, the blackboard(s), the launcher,
    a read-only viewer and one router per host."""
    out = [Principal("robot", r.id) for r in scenario.robots]
    out += [Principal("machine", m.id) for m in scenario.machines]
    out += [Principal("order", o.id) for o in scenario.orders]
    out += [Principal("plant", "plant"), *(Principal("blackboard", b) for b in blackboards),
            Principal("launcher", "launcher"), Principal("viewer", "viewer")]
    out += [Principal("router", h) for h in hosts]
    return out


def _rule(rule_id: str, messages: Sequence[str], flow: str, keys: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(dict.fromkeys(keys))}


def acl_config(principals: Sequence[Principal], keys: Keys) -> dict[str, Any]:
    """The zenoh ``access_control`` section: default deny; a subject per username; reads shared by every
    reading role, each principal's own keys in its own rules (``bus.authz.rights_for``)."""
    alive = keys.all_alive()
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    shared_done = False
    for p in principals:
        r: Rights = rights_for(p, keys)
        name = p.username
        subjects.append({"id": name, "usernames": [name]})
        mine: list[str] = []
        if r.everything:
            # A linked router is known by its username where it connected to us, and by the common name of
            # the certificate it presented (checked against the site CA) where we connected to it: usrpwd only
            # authenticates the connecting side.
            subjects.append({"id": f"{name}/cert", "cert_common_names": [p.id]})
            rid = f"{name}/all"
            rules.append({"id": rid, "permission": "allow", "flows": ["ingress", "egress"],
                          "messages": list(ALL_MESSAGES), "key_exprs": list(r.read_keys)})
            policies.append({"id": name, "rules": [rid], "subjects": [name, f"{name}/cert"]})
            continue
        if r.reads:
            if not shared_done:
                rules += [
                    _rule("read/subscribe", ["declare_subscriber"], "ingress", r.read_keys),
                    # Liveliness is read site-wide (alive/** now; any other token family a reader may watch).
                    _rule("read/liveliness", ["declare_liveliness_subscriber", "liveliness_query"], "ingress",
                          r.read_keys),
                    _rule("read/query", ["query"], "ingress", r.read_queries),
                    # What the router sends a reader: samples, replies, declarations and interests (zenoh's
                    # routers tell a client what the others subscribe to, serve and hold tokens on).
                    _rule("read/receive", ["put", "delete", "reply", "declare_subscriber", "declare_queryable",
                                           "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
                          "egress", r.read_keys),
                    # Queries routed to a client: only liveliness ones here (its queryables: its own rule).
                    _rule("read/tokens", ["query"], "egress", [alive]),
                ]
                shared_done = True
            mine += ["read/subscribe", "read/liveliness", "read/query", "read/receive", "read/tokens"]
        own: list[tuple[str, Sequence[str], str, tuple[str, ...]]] = [
            ("put", ["put"], "ingress", r.put),
            ("queryable", ["declare_queryable"], "ingress", r.declare_queryable),
            ("reply", ["reply"], "ingress", r.reply),
            ("serve", ["query"], "egress", r.serves),
            ("query", ["query"], "ingress", r.query),
            ("token", ["liveliness_token"], "ingress", r.liveliness_token),
        ]
        for suffix, messages, flow, exprs in own:
            if exprs:
                rid = f"{name}/{suffix}"
                rules.append(_rule(rid, messages, flow, exprs))
                mine.append(rid)
        policies.append({"id": name, "rules": mine, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# --- the directory ------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class SiteFile:
    """``site.json``: what ``add-host`` regenerates the dictionary and the ACL from."""

    site: str
    scenario: str
    hosts: dict[str, list[str]]
    principals: list[str]  # usernames, routers excluded (one per host)

    def all_principals(self) -> list[Principal]:
        return [Principal.parse(u) for u in self.principals] + [Principal("router", h) for h in self.hosts]

    def dump(self) -> bytes:
        return json.dumps({"site": self.site, "scenario": self.scenario, "hosts": self.hosts,
                           "principals": self.principals}, indent=2).encode() + b"\n"

    @classmethod
    def load(cls, path: Path) -> SiteFile:
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
            return cls(site=d["site"], scenario=d["scenario"], hosts={k: list(v) for k, v in d["hosts"].items()},
                       principals=list(d["principals"]))
        except (OSError, ValueError, KeyError, AttributeError) as err:
            raise SecureError(f"unreadable {path}: {err}") from None


def _write_credential(d: SecureDir, p: Principal, site: str) -> str:
    password = secrets.token_urlsafe(24)
    write_private(d.credential(p.username), json.dumps(
        {"user": p.username, "password": password, "site": site}, indent=2).encode() + b"\n")
    return password


def _read_password(d: SecureDir, username: str) -> str:
    try:
        return str(json.loads(d.credential(username).read_text(encoding="utf-8"))["password"])
    except (OSError, ValueError, KeyError) as err:
        raise SecureError(f"unreadable credential {d.credential(username)}: {err}") from None


def _write_router_files(d: SecureDir, site: SiteFile) -> None:
    principals = site.all_principals()
    lines = [f"{p.username}:{_read_password(d, p.username)}" for p in principals]
    write_private(d.users_file, ("\n".join(lines) + "\n").encode())
    write_private(d.acl_file, json.dumps(acl_config(principals, Keys(site.site)), indent=2).encode() + b"\n")
    write_private(d.site_file, site.dump())


def init_secure(scenario: Scenario, out: Path, *, hosts: dict[str, list[str]],
                blackboards: Sequence[str] = ("bb",)) -> SecureDir:
    """Make the secure directory of ``scenario`` in ``out`` (see the module docstring). SecureError if
    ``out`` already holds a CA (never overwritten: every credential signed by it would be orphaned)."""
    d = SecureDir(out)
    if d.ca_cert.exists() or d.ca_key.exists():
        raise SecureError(f"{out} already holds a CA; choose another directory (or add hosts with add-host)")
    if not hosts:
        raise SecureError("at least one host is needed (its router presents the host's certificate)")
    _mkdir_private(out)
    ca_key, ca_cert = make_ca(scenario.site)
    write_private(d.ca_key, _pem_key(ca_key))
    write_private(d.ca_cert, _pem_cert(ca_cert))
    for host, addresses in hosts.items():
        _issue_host(d, ca_key, ca_cert, host, addresses)
    principals = principals_for(scenario, hosts=hosts, blackboards=blackboards)
    for p in principals:
        _write_credential(d, p, scenario.site)
    site = SiteFile(site=scenario.site, scenario=scenario.name, hosts=dict(hosts),
                    principals=[p.username for p in principals if p.role != "router"])
    _write_router_files(d, site)
    return d


def _issue_host(d: SecureDir, ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate, host: str,
                addresses: Sequence[str]) -> None:
    Principal("router", host)  # a host's name is an id: it names the router's credential
    key, cert = issue_host_cert(ca_key, ca_cert, host, addresses)
    write_private(d.host_key(host), _pem_key(key))
    write_private(d.host_cert(host), _pem_cert(cert))


def add_host(root: Path, host: str, addresses: Sequence[str]) -> SecureDir:
    """Issue ``host``'s certificate and its router's credential, and regenerate the dictionary and the ACL
    (routers must be restarted to read them). SecureError without the CA key, or if the host exists."""
    d = SecureDir(root)
    site = SiteFile.load(d.site_file)
    if host in site.hosts:
        raise SecureError(f"host {host!r} is already in {root}")
    from bus.keys import check_id

    check_id("host name", host)
    try:
        ca_key = serialization.load_pem_private_key(d.ca_key.read_bytes(), password=None)
        ca_cert = x509.load_pem_x509_certificate(d.ca_cert.read_bytes())
    except FileNotFoundError as err:
        raise SecureError(f"add-host needs the CA key and certificate in {root}: {err.filename} is missing") from None
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise SecureError(f"{d.ca_key} is not an EC private key")
    _issue_host(d, ca_key, ca_cert, host, addresses)
    _write_credential(d, Principal("router", host), site.site)
    hosts = {**site.hosts, host: list(addresses)}
    _write_router_files(d, SiteFile(site=site.site, scenario=site.scenario, hosts=hosts, principals=site.principals))
    return d


# --- CLI ----------------------------------------------------------------------------------------------------
def parse_host(spec: str) -> tuple[str, list[str]]:
    """``NAME`` or ``NAME=ADDR[,ADDR...]`` (addresses: IPs or DNS names its router is reached at)."""
    name, _, rest = spec.partition("=")
    return name, [a for a in rest.split(",") if a]


def _init(args: argparse.Namespace) -> int:
    from fabcore.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    hosts = dict(parse_host(h) for h in (args.host or ([] if args.site_plan else ["localhost"])))
    blackboards = list(args.blackboard)
    if args.site_plan is not None:
        from deploy.site import host_addresses, load_plan

        plan, _ = load_plan(args.site_plan)
        for name, addresses in host_addresses(plan).items():
            hosts[name] = [*hosts.get(name, []), *addresses]
        blackboards += [h.blackboard for h in plan.hosts if h.blackboard and h.blackboard not in blackboards]
    d = init_secure(scenario, args.out, hosts=hosts, blackboards=tuple(blackboards or ["bb"]))
    site = SiteFile.load(d.site_file)
    print(f"wrote {args.out}: CA, {len(hosts)} host certificate(s) ({', '.join(hosts)}), "
          f"{len(site.all_principals())} credentials, router/acl.json (site {scenario.site})")
    return 0


def _add_host(args: argparse.Namespace) -> int:
    add_host(args.dir, args.name, list(args.address))
    print(f"added host {args.name} to {args.dir}: hosts/{args.name}/, credentials/router-{args.name}.json; "
          f"router/users.txt and router/acl.json regenerated (restart the routers)")
    return 0


def _acl(args: argparse.Namespace) -> int:
    from fabcore.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    hosts = [parse_host(h)[0] for h in (args.host or ["localhost"])]
    principals = principals_for(scenario, hosts=hosts, blackboards=tuple(args.blackboard or ["bb"]))
    sys.stdout.write(json.dumps(acl_config(principals, Keys(scenario.site)), indent=2) + "\n")
    return 0


def build_subcommands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("secure", help="make the site's CA, host certificates, agent credentials and ACL")
    ssub = p.add_subparsers(dest="secure_command", required=True)

    i = ssub.add_parser("init", help="a secure directory for a scenario (files 0600, directories 0700)")
    i.add_argument("scenario", type=Path)
    i.add_argument("--out", type=Path, required=True, metavar="DIR")
    i.add_argument("--host", action="append", default=[], metavar="NAME[=ADDR,...]",
                   help="a host whose router gets a certificate (repeatable; default: localhost)")
    i.add_argument("--blackboard", action="append", default=[], metavar="ID",
                   help="a blackboard id to make a credential for (repeatable; default: bb)")
    i.add_argument("--site-plan", type=Path, default=None, metavar="SITE.toml",
                   help="a certificate for every host of the plan (its router's address) and its blackboards")
    i.set_defaults(func=_init, proc="secure")

    a = ssub.add_parser("add-host", help="a certificate for one more host (needs the CA key in DIR)")
    a.add_argument("dir", type=Path)
    a.add_argument("--name", required=True)
    a.add_argument("--address", action="append", default=[], metavar="ADDR",
                   help="an IP address or DNS name of the host (repeatable)")
    a.set_defaults(func=_add_host, proc="secure")

    c = ssub.add_parser("acl", help="print the zenoh access_control section a scenario gets")
    c.add_argument("scenario", type=Path)
    c.add_argument("--host", action="append", default=[], metavar="NAME")
    c.add_argument("--blackboard", action="append", default=[], metavar="ID")
    c.set_defaults(func=_acl, proc="secure")

    # `microfab router` runs deploy/router.py's checked entry (the config file's endpoints kept, the listen
    # check, --secure); `microfab host` lives in deploy/site.py (deploy/cli.py's builders do not list it).
    from deploy.router import install_router_command
    from deploy.site import build_subcommands as build_site

    install_router_command(sub)
    build_site(sub)
