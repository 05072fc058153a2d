"""Opening zenoh sessions: settings, the zenoh config they produce, and shared CLI flags.

Requires: eclipse-zenoh. Provides ``BusSettings`` (one frozen settings object per process),
``zenoh_config(settings)``, ``open_session(settings)`` and ``add_bus_arguments`` /
``bus_settings_from_args`` so every process takes the same ``--connect/--listen/--mode/
--zenoh-config/--site`` flags (zenoh-python's ``examples/common``).

Secure mode (``--secure DIR``, a directory written by ``microfab secure init``; its layout is
``SecureDir``): every link is TLS (the site's CA verifies the router's certificate), every process
authenticates with its own zenoh user/password (``--identity``, by default derived from the process's
kind and ``--id``), and a router additionally holds its host's certificate, the password dictionary and
the generated ACL (``SecureSettings``). Plain ``tcp/`` endpoints are refused in secure mode.

Defaults differ from zenoh's on purpose (robots need to notice a lost peer quickly):
multicast scouting off (tests stay on loopback), a 2 s lease, 100-500 ms reconnect
back-off, and timestamping on for every mode (the blackboard orders writes by them).
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import zenoh

from fabcore.errors import BusError

Mode = Literal["peer", "client", "router"]
log = logging.getLogger("microfab.bus")


@dataclass(frozen=True, kw_only=True)
class BusSettings:
    """How a process joins the bus. ``connect``/``listen`` are zenoh endpoints (``tcp/HOST:PORT``)."""

    site: str = "demo"
    mode: Mode = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: Path | None = None
    multicast_scouting: bool = False
    lease_ms: int = 2000
    keep_alive: int = 4
    reconnect_init_ms: int = 100
    reconnect_max_ms: int = 500
    extra: dict[str, str] = field(default_factory=dict)
    secure: SecureSettings | None = None


@dataclass(frozen=True)
class SecureDir:
    """The files of a secure directory (written by ``deploy/secure.py``, read here): every file 0600,
    every directory 0700. On a real site each host gets only what its processes need (its certificate and
    key, the credentials of its agents, the CA certificate; a router also the dictionary and the ACL)."""

    root: Path

    @property
    def ca_cert(self) -> Path:
        return self.root / "ca" / "ca.pem"

    @property
    def ca_key(self) -> Path:
        return self.root / "ca" / "ca.key"

    def host_dir(self, host: str) -> Path:
        return self.root / "hosts" / host

    def host_cert(self, host: str) -> Path:
        return self.host_dir(host) / "cert.pem"

    def host_key(self, host: str) -> Path:
        return self.host_dir(host) / "key.pem"

    def credential(self, username: str) -> Path:
        return self.root / "credentials" / f"{username}.json"

    @property
    def users_file(self) -> Path:
        return self.root / "router" / "users.txt"

    @property
    def acl_file(self) -> Path:
        return self.root / "router" / "acl.json"

    @property
    def site_file(self) -> Path:
        return self.root / "site.json"

    def hosts(self) -> list[str]:
        d = self.root / "hosts"
        return sorted(p.name for p in d.iterdir() if p.is_dir()) if d.is_dir() else []


@dataclass(frozen=True, kw_only=True)
class SecureSettings:
    """TLS + user/password (+ for a router: its certificate, the dictionary and the ACL)."""

    root_ca: Path
    user: str
    password: str = field(repr=False)
    listen_certificate: Path | None = None
    listen_private_key: Path | None = None
    users_file: Path | None = None
    acl_json: str | None = field(default=None, repr=False)

    @property
    def is_router(self) -> bool:
        return self.listen_certificate is not None


def load_secure(root: Path, *, username: str, host: str | None = None) -> SecureSettings:
    """The secure settings of ``username`` from the secure directory ``root``; with ``host`` (a router) also
    that host's certificate, the dictionary and the ACL. BusError naming the missing file otherwise."""
    d = SecureDir(Path(root))
    if not d.ca_cert.is_file():
        raise BusError(f"{root} is not a secure directory (no {d.ca_cert}); make one with microfab secure init")
    cred_file = d.credential(username)
    try:
        cred = json.loads(cred_file.read_text(encoding="utf-8"))
        user, password = str(cred["user"]), str(cred["password"])
    except FileNotFoundError:
        raise BusError(f"no credential for {username!r} in {root} (not in the scenario it was made for? "
                       f"microfab secure init writes one per agent)") from None
    except (OSError, ValueError, KeyError) as err:
        raise BusError(f"unreadable credential {cred_file}: {err}") from None
    if host is None:
        return SecureSettings(root_ca=d.ca_cert, user=user, password=password)
    for f in (d.host_cert(host), d.host_key(host), d.users_file, d.acl_file):
        if not f.is_file():
            raise BusError(f"secure directory {root} lacks {f} (hosts in it: {', '.join(d.hosts()) or 'none'}; "
                           f"add one with microfab secure add-host)")
    return SecureSettings(root_ca=d.ca_cert, user=user, password=password, listen_certificate=d.host_cert(host),
                          listen_private_key=d.host_key(host), users_file=d.users_file,
                          acl_json=d.acl_file.read_text(encoding="utf-8"))


def config_endpoints(conf: zenoh.Config, section: Literal["connect", "listen"], mode: Mode) -> list[str]:
    """The endpoints ``conf`` connects to or listens on in ``mode`` (zenoh takes a list or a per-mode map)."""
    raw: object = json.loads(conf.get_json(f"{section}/endpoints"))
    if isinstance(raw, dict):
        raw = raw.get(mode, [])
    return [str(e) for e in raw] if isinstance(raw, list) else []


def _check_tls_only(conf: zenoh.Config, mode: Mode, source: str) -> None:
    sections: tuple[Literal["connect", "listen"], ...] = ("connect", "listen")
    for section in sections:
        for ep in config_endpoints(conf, section, mode):
            if not ep.startswith("tls/"):
                raise BusError(f"secure mode: {section} endpoint {ep!r} ({source}) is not TLS (use tls/HOST:PORT)")


def _secure_entries(settings: BusSettings, sec: SecureSettings) -> list[tuple[str, str]]:
    if settings.mode == "peer":
        raise BusError("secure mode: run clients of a router (peers would need a certificate each)")
    out: list[tuple[str, str]] = [
        ("transport/link/protocols", json.dumps(["tls"])),
        ("transport/link/tls/root_ca_certificate", json.dumps(str(sec.root_ca))),
        ("transport/auth/usrpwd/user", json.dumps(sec.user)),
        ("transport/auth/usrpwd/password", json.dumps(sec.password)),
        ("adminspace/enabled", "false"),
    ]
    if sec.is_router:
        assert sec.listen_private_key is not None and sec.users_file is not None and sec.acl_json is not None
        out += [
            ("transport/link/tls/listen_certificate", json.dumps(str(sec.listen_certificate))),
            ("transport/link/tls/listen_private_key", json.dumps(str(sec.listen_private_key))),
            ("transport/auth/usrpwd/dictionary_file", json.dumps(str(sec.users_file))),
            ("access_control", sec.acl_json),
        ]
    return out


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """Build the zenoh config. A config file is the base: microfab's defaults (mode, scouting, lease,
    keep-alive, retry, timestamping) fill only what the file leaves at zenoh's default, so a file's value is
    never silently replaced (a mode the file sets over another ``--mode`` is kept and logged); endpoints given
    as flags (``--connect``/``--listen``), secure mode and ``extra`` override the file."""
    try:
        conf = zenoh.Config.from_file(str(settings.config_file)) if settings.config_file else zenoh.Config()
    except Exception as err:  # zenoh raises ZError for an unreadable or invalid file
        raise BusError(f"cannot load zenoh config {settings.config_file}: {err}") from None
    retry = json.dumps(
        {
            "period_init_ms": settings.reconnect_init_ms,
            "period_max_ms": settings.reconnect_max_ms,
            "period_increase_factor": 2,
        }
    )
    soft: list[tuple[str, str]] = [
        ("mode", json.dumps(settings.mode)),
        ("scouting/multicast/enabled", json.dumps(settings.multicast_scouting)),
        ("transport/link/tx/lease", str(settings.lease_ms)),
        ("transport/link/tx/keep_alive", str(settings.keep_alive)),
        ("connect/retry", retry),
        ("listen/retry", retry),
        ("timestamping/enabled", json.dumps({"router": True, "peer": True, "client": True})),
        # zenoh 1.x maps a 16 MB shared-memory pool per session it received a large (>= 3 KB) message from:
        # a robot of a 6-robot cell carried 7 of them (275 MB resident, 112 MB of it these pools), and 30
        # processes on one host need 480 MB of /dev/shm (a container's default is 64 MB). Our messages are a
        # few KB and cross hosts anyway (``BusSettings.extra`` turns it back on).
        ("transport/shared_memory/enabled", "false"),
    ]
    entries: list[tuple[str, str]] = []
    if settings.config_file is None:
        entries += soft
    else:
        pristine = zenoh.Config()
        for key, value in soft:
            in_file = conf.get_json(key)
            if in_file == pristine.get_json(key):
                entries.append((key, value))
            elif key == "mode" and json.loads(in_file) != settings.mode:
                log.info("zenoh config %s sets mode %s: kept over %s", settings.config_file, in_file, settings.mode)
    if settings.mode == "client" and not settings.connect and not settings.config_file:
        scheme = "tls" if settings.secure is not None else "tcp"
        entries.append(("connect/endpoints", json.dumps([f"{scheme}/127.0.0.1:7447"])))
    if settings.connect:
        entries.append(("connect/endpoints", json.dumps(list(settings.connect))))
        # Keep trying in the background instead of failing the process at start-up.
        entries.append(("connect/timeout_ms", "-1" if settings.mode == "client" else "0"))
        entries.append(("connect/exit_on_failure", "false"))
    if settings.listen:
        entries.append(("listen/endpoints", json.dumps(list(settings.listen))))
    elif settings.mode == "peer" and settings.secure is None and settings.config_file is None:
        entries.append(("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"])))
    if settings.secure is not None:
        entries.extend(_secure_entries(settings, settings.secure))
    entries.extend(settings.extra.items())
    for key, value in entries:
        try:
            conf.insert_json5(key, value)
        except Exception as err:
            raise BusError(f"invalid zenoh config entry {key}={value}: {err}") from None
    if settings.secure is not None:
        _check_tls_only(conf, settings.mode, f"flags or {settings.config_file}" if settings.config_file else "flags")
    return conf


def open_session(settings: BusSettings) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(settings))
    except BusError:
        raise
    except Exception as err:
        raise BusError(f"cannot open zenoh session ({settings.mode}, connect={settings.connect}, "
                       f"listen={settings.listen}): {err}") from None


def add_bus_arguments(parser: argparse.ArgumentParser, *, default_mode: Mode = "client") -> None:
    g = parser.add_argument_group("bus")
    g.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", "-l", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on (repeatable)")
    g.add_argument("--mode", "-m", choices=("peer", "client", "router"), default=default_mode)
    g.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="JSON5 zenoh config file (its values win over microfab's defaults; --connect/--listen "
                        "override its endpoints)")
    g.add_argument("--site", default=None, help="site id (keys live under fab/<site>/)")
    g.add_argument("--multicast-scouting", action="store_true", help="enable multicast scouting")
    g.add_argument("--secure", type=Path, default=None, metavar="DIR",
                   help="TLS + this process's credentials from DIR (microfab secure init); endpoints must be tls/")
    g.add_argument("--identity", default=None, metavar="USERNAME",
                   help="secure mode: the credential to use (default: from the process's kind and --id, "
                        "e.g. robot-R1, plant, blackboard-bb)")
    if default_mode == "router":
        g.add_argument("--host", default=None, metavar="NAME",
                       help="secure mode: the host whose certificate the router presents (default: the only one)")
        g.add_argument("--insecure", action="store_true",
                       help="allow listening on a non-loopback address without --secure")
        g.add_argument("--acl-log", choices=("denials", "off"), default="denials",
                       help="secure mode: log each denied message, rate-limited (zenoh's ACL trace costs the "
                            "router about a write per message; off: enforce without logging)")


# The username a process authenticates as, by its subcommand (``proc``): agents by kind and id.
_IDENTITY_BY_PROC = {"plant": "plant", "scenario": "launcher", "run": "launcher", "up": "launcher",
                     "view": "viewer", "record": "viewer"}


def identity_from_args(args: argparse.Namespace) -> str:
    """The username of the process ``args`` describe: ``--identity`` if given, else ``<kind>-<id>`` for
    robots, machines, orders, blackboards and routers (``router-<host>``), the role for the singletons."""
    if getattr(args, "identity", None):
        return str(args.identity)
    proc = str(getattr(args, "proc", "") or "")
    if proc in _IDENTITY_BY_PROC:
        return _IDENTITY_BY_PROC[proc]
    if proc == "router":
        host = getattr(args, "host", None)
        if host:
            return f"router-{host}"
    ident = getattr(args, "id", None)
    if proc in ("robot", "machine", "order", "blackboard", "router") and ident:
        return f"{proc}-{ident}"
    raise BusError(f"secure mode: cannot tell which credential a {proc or 'process'} uses; pass --identity")


def bus_settings_from_args(args: argparse.Namespace, *, site: str | None = None) -> BusSettings:
    secure: SecureSettings | None = None
    if getattr(args, "secure", None) is not None:
        secure = load_secure(args.secure, username=identity_from_args(args))
    return BusSettings(
        site=args.site or site or "demo",
        mode=args.mode,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        config_file=args.zenoh_config,
        multicast_scouting=args.multicast_scouting,
        secure=secure,
    )
