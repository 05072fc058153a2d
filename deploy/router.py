"""The router process: a zenoh session in router mode (there is no zenohd binary here).

Requires: listen endpoints — ``--listen`` flags, or the ``--zenoh-config`` file's (never overridden when
no flag is given), or ``tcp/127.0.0.1:7447`` when neither says. Provides the bus for a cell that spans
hosts, and a liveliness token ``fab/<site>/alive/router/<id>`` that launchers wait on.

Safety rules (``check_listen``): a router listening on an address other than loopback refuses to start
without ``--secure DIR`` unless ``--insecure`` is given. With ``--secure DIR`` it listens on TLS with its
host's certificate (``--host``, default: the only host of DIR), authenticates every client by user/password
against DIR's dictionary and enforces DIR's ACL (default deny). Each denied message is logged as one line
``ACL denied <username>: <message> (<flow>) on <key>``, rate-limited per (user, message, key)
(``bus.authz.RateLimitedLog``): zenoh reports ACL decisions only as trace events on stdout, so a secure
router captures its own stdout and keeps the denials (``DenialLog``). That trace is one line per message
and hop, written by zenoh's routing threads: ``--acl-log off`` enforces the same ACL without it
(bench/bus.py measures both).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import fcntl
import ipaddress
import logging
import os
import re
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from bus.authz import RateLimitedLog
from bus.bridge import Bus
from bus.runtime import run_process
from bus.session import BusSettings, SecureDir, config_endpoints, load_secure, zenoh_config
from fabcore.errors import BusError, MicrofabError

log = logging.getLogger("microfab.router")
acl_log = logging.getLogger("microfab.router.acl")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ACL_TRACE_FILTER = "warn,zenoh::net::routing::interceptor=trace"


class InsecureListen(MicrofabError):
    """A router would listen on a non-loopback address without TLS, credentials and ACL."""


@dataclass(frozen=True, kw_only=True)
class RouterSettings:
    bus: BusSettings
    router_id: str = "router"
    insecure: bool = False
    log_denials: bool = True
    denial_interval_s: float = 10.0


def _endpoint_host(endpoint: str) -> str:
    """The address part of ``proto/ADDR:PORT[#...]`` (brackets of an IPv6 address removed)."""
    addr = endpoint.split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
    if addr.startswith("["):
        return addr[1:].split("]", 1)[0]
    return addr.rsplit(":", 1)[0]


def is_loopback_endpoint(endpoint: str) -> bool:
    host = _endpoint_host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a DNS name: may resolve anywhere


def effective_listen(conf: zenoh.Config) -> list[str]:
    """The endpoints a router with config ``conf`` listens on."""
    return config_endpoints(conf, "listen", "router")


def check_listen(settings: RouterSettings, conf: zenoh.Config) -> list[str]:
    """The effective listen endpoints; InsecureListen if one is not loopback and the router is neither
    secure nor explicitly ``insecure``."""
    endpoints = effective_listen(conf)
    exposed = [e for e in endpoints if not is_loopback_endpoint(e)]
    if exposed and settings.bus.secure is None and not settings.insecure:
        raise InsecureListen(f"refusing to listen on {', '.join(exposed)} without TLS, credentials and ACL: "
                             f"run with --secure DIR (microfab secure init), or --insecure to accept the risk")
    return endpoints


# --- ACL denials out of zenoh's trace output ------------------------------------------------------------
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_THREAD = re.compile(r"ThreadId\((\d+)\)")
_SUBJECT = re.compile(r"(?P<zid>[0-9a-f]{2,32}) on \S*Username\((?P<user>[^)]*)\)")
_DECISION = re.compile(r"(?P<zid>[0-9a-f]{2,32})(?: on \S+)? is unauthorized to (?P<msg>.+?) "
                       r"\((?P<flow>ingress|egress)\) on (?P<key>\S+)")


@dataclass(frozen=True, slots=True)
class Denial:
    user: str
    message: str
    flow: str
    key: str


class DenialLog:
    """Reads zenoh's log lines and reports the ACL denials.

    zenoh traces every ACL decision ("is authorized" / "is unauthorized"), also while it caches the
    permissions of a new key for every kind of message; a message actually dropped is followed, on the same
    thread, by "Msg intercepted!". So an "unauthorized" line is a denial only when that line comes next.
    A decision taken from zenoh's cache names the remote's zenoh id only: the username is the one an
    earlier line gave that id. Other lines that are not ACL traces go to ``passthrough``."""

    def __init__(self, limiter: RateLimitedLog, *, passthrough: Any = None) -> None:
        self.limiter = limiter
        self.passthrough = passthrough
        self._pending: dict[str, Denial] = {}
        self._users: dict[str, str] = {}  # zenoh id -> username
        self.denials: list[Denial] = []

    def feed(self, raw: str) -> Denial | None:
        if " is authorized to " in raw or "caching permissions" in raw:
            return None  # the bulk of the trace (one line per message and hop): cheap to drop first
        line = _ANSI.sub("", raw).rstrip("\n")
        m = _THREAD.search(line)
        thread = m.group(1) if m else ""
        if "Msg intercepted!" in line:
            d = self._pending.pop(thread, None)
            if d is not None:
                self.denials.append(d)
                self.limiter.log(f"{d.user}|{d.message}|{d.flow}|{d.key}", "ACL denied %s: %s (%s) on %s",
                                 d.user, d.message, d.flow, d.key)
            return d
        if "zenoh::net::routing::interceptor" in line:
            sm = _SUBJECT.search(line)
            if sm is not None:
                self._users[sm.group("zid")] = sm.group("user")
            dm = _DECISION.search(line)
            if dm is not None:
                user = self._users.get(dm.group("zid"), f"(zenoh id {dm.group('zid')})")
                self._pending[thread] = Denial(user, dm.group("msg"), dm.group("flow"), dm.group("key"))
            else:
                self._pending.pop(thread, None)
            return None
        if self.passthrough is not None and line:
            self.passthrough(raw if raw.endswith("\n") else raw + "\n")
        return None


F_SETPIPE_SZ = 1031  # fcntl.F_SETPIPE_SZ (Linux; the constant is in fcntl from Python 3.10 on some builds only)
PIPE_BYTES = 1 << 20
READ_EVERY_S = 0.05


@contextlib.contextmanager
def capture_zenoh_log(denials: DenialLog, *, read_every_s: float = READ_EVERY_S) -> Iterator[None]:
    """Route this process's stdout (where zenoh's tracing writes) through ``denials`` on a reader thread;
    the original stdout gets every other line. Restored on exit.

    zenoh writes a line per message and hop: the reader drains the pipe in batches every ``read_every_s``
    (non-blocking reads into a 1 MiB pipe) instead of waking on every line, so a line costs zenoh's thread
    a copy into the pipe, not a wake-up of this one."""
    saved = os.dup(1)
    r, w = os.pipe()
    with contextlib.suppress(OSError):  # a smaller pipe only means more frequent batches
        fcntl.fcntl(w, F_SETPIPE_SZ, PIPE_BYTES)
    os.dup2(w, 1)
    os.close(w)
    os.set_blocking(r, False)
    out = os.fdopen(saved, "w", buffering=1, closefd=False)
    denials.passthrough = out.write
    stop = threading.Event()

    def feed(text: str) -> None:
        try:
            denials.feed(text)
        except Exception:  # never let a log line kill the reader: zenoh would block on a full pipe
            log.exception("unparsable zenoh log line")

    def pump() -> None:
        tail = b""
        eof = False
        while not eof:
            stopping = stop.wait(read_every_s)
            while True:
                try:
                    chunk = os.read(r, PIPE_BYTES)
                except BlockingIOError:
                    break
                if not chunk:
                    eof = True
                    break
                *lines, tail = (tail + chunk).split(b"\n")
                for line in lines:
                    feed(line.decode(errors="replace") + "\n")
            if stopping and not eof:
                continue  # drain until the write end is closed (EOF)
        if tail:
            feed(tail.decode(errors="replace"))
        os.close(r)

    t = threading.Thread(target=pump, name="zenoh-log", daemon=True)
    t.start()
    try:
        yield
    finally:
        os.dup2(saved, 1)  # closes the pipe's last write end: the reader sees EOF
        stop.set()
        t.join(timeout=2.0)
        denials.limiter.flush()
        out.close()
        os.close(saved)


async def serve_router(settings: BusSettings, *, router_id: str = "router") -> int:
    async with Bus.open(settings) as bus:
        bus.declare_token(bus.keys.alive("router", router_id))
        log.info("router %s listening on %s", router_id, ", ".join(settings.listen) or "(the config file's endpoints)")
        await asyncio.Event().wait()  # until cancelled by a signal
    return 0


async def serve_router_checked(rs: RouterSettings) -> int:
    """Check the effective listen endpoints (``check_listen``), then serve; a secure router logs its ACL
    denials (see the module docstring)."""
    conf = zenoh_config(rs.bus)
    endpoints = check_listen(rs, conf)
    if rs.bus.secure is None or not rs.log_denials:
        return await serve_router(rs.bus, router_id=rs.router_id)
    limiter = RateLimitedLog(acl_log, interval_s=rs.denial_interval_s)
    with capture_zenoh_log(DenialLog(limiter)):
        zenoh.init_log_from_env_or(ACL_TRACE_FILTER)
        log.info("secure router %s (user %s): TLS, user/password, ACL default deny, on %s", rs.router_id,
                 rs.bus.secure.user, ", ".join(endpoints))
        return await serve_router(rs.bus, router_id=rs.router_id)


def router_settings_from_args(args: argparse.Namespace) -> RouterSettings:
    """Settings of ``microfab router``: flags override the config file; without ``--listen`` and without a
    config file the router listens on ``tcp/127.0.0.1:7447`` (``tls/`` with ``--secure``)."""
    listen: tuple[str, ...] = tuple(args.listen)
    secure = None
    if args.secure is not None:
        hosts = SecureDir(Path(args.secure)).hosts()
        host = args.host or (hosts[0] if len(hosts) == 1 else None)
        if host is None:
            raise BusError(f"{args.secure} has hosts {', '.join(hosts) or '(none)'}: pass --host NAME")
        secure = load_secure(args.secure, username=args.identity or f"router-{host}", host=host)
    if not listen and args.zenoh_config is None:
        listen = (DEFAULT_ENDPOINT if secure is None else DEFAULT_ENDPOINT.replace("tcp/", "tls/", 1),)
    bus = BusSettings(site=args.site or "demo", mode="router", listen=listen, connect=tuple(args.connect),
                      config_file=args.zenoh_config, multicast_scouting=args.multicast_scouting, secure=secure)
    return RouterSettings(bus=bus, router_id=args.id, insecure=bool(getattr(args, "insecure", False)),
                          log_denials=getattr(args, "acl_log", "denials") != "off")


def router_command(args: argparse.Namespace) -> int:
    rs = router_settings_from_args(args)
    check_listen(rs, zenoh_config(rs.bus))  # InsecureListen: exit 2 before anything starts
    return run_process(lambda: serve_router_checked(rs), name=f"router {rs.router_id}")


def install_router_command(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Make ``microfab router`` (declared in deploy/cli.py) run ``router_settings_from_args`` +
    ``serve_router_checked``: the config file's endpoints are kept, the listen check and ``--secure`` apply."""
    parser = sub.choices.get("router")
    if parser is not None:
        parser.set_defaults(func=router_command)


if __name__ == "__main__":
    import sys

    from deploy.cli import main

    sys.exit(main(["router", *sys.argv[1:]]))
