"""Opening zenoh sessions: settings, the zenoh config they produce, and shared CLI flags.

Requires: eclipse-zenoh. Provides ``BusSettings`` (one frozen settings object per process),
``zenoh_config(settings)``, ``open_session(settings)`` and ``add_bus_arguments`` /
``bus_settings_from_args`` so every process takes the same ``--connect/--listen/--mode/
--zenoh-config/--site`` flags (zenoh-python's ``examples/common``).

Defaults differ from zenoh's on purpose (robots need to notice a lost peer quickly):
multicast scouting off (tests stay on loopback), a 2 s lease, 100-500 ms reconnect
back-off, and timestamping on for every mode (the blackboard orders writes by them).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import zenoh

from fabcore.errors import BusError

Mode = Literal["peer", "client", "router"]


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


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """Build the zenoh config; a config file is the base, flags override it."""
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
    entries: list[tuple[str, str]] = [
        ("mode", json.dumps(settings.mode)),
        ("scouting/multicast/enabled", json.dumps(settings.multicast_scouting)),
        ("transport/link/tx/lease", str(settings.lease_ms)),
        ("transport/link/tx/keep_alive", str(settings.keep_alive)),
        ("connect/retry", retry),
        ("listen/retry", retry),
        ("timestamping/enabled", json.dumps({"router": True, "peer": True, "client": True})),
    ]
    if settings.mode == "client" and not settings.connect and not settings.config_file:
        entries.append(("connect/endpoints", json.dumps(["tcp/127.0.0.1:7447"])))
    if settings.connect:
        entries.append(("connect/endpoints", json.dumps(list(settings.connect))))
        # Keep trying in the background instead of failing the process at start-up.
        entries.append(("connect/timeout_ms", "-1" if settings.mode == "client" else "0"))
        entries.append(("connect/exit_on_failure", "false"))
    if settings.listen:
        entries.append(("listen/endpoints", json.dumps(list(settings.listen))))
    elif settings.mode == "peer":
        entries.append(("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"])))
    entries.extend(settings.extra.items())
    for key, value in entries:
        try:
            conf.insert_json5(key, value)
        except Exception as err:
            raise BusError(f"invalid zenoh config entry {key}={value}: {err}") from None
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
                   help="JSON5 zenoh config file (flags override it)")
    g.add_argument("--site", default=None, help="site id (keys live under fab/<site>/)")
    g.add_argument("--multicast-scouting", action="store_true", help="enable multicast scouting")


def bus_settings_from_args(args: argparse.Namespace, *, site: str | None = None) -> BusSettings:
    return BusSettings(
        site=args.site or site or "demo",
        mode=args.mode,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        config_file=args.zenoh_config,
        multicast_scouting=args.multicast_scouting,
    )
