"""The ``microfab`` command line. Every process has one settings object built from its flags.

Subcommands::

    microfab router      --listen tcp/127.0.0.1:7447
    microfab blackboard  --connect tcp/127.0.0.1:7447 --site demo --db PATH
    microfab up          [--listen ENDPOINT] [--db PATH]   router + blackboard, Ctrl-C stops both
    microfab scenario generate --robots N --machines M --orders K [--seed S] [--floor WxH] [--out FILE]
    microfab scenario check [--scenario] FILE    exit 0 "ok" (+ warnings), exit 2 naming the element
    microfab scenario schema [--markdown]
    microfab scenario put [--scenario] FILE --connect tcp/HOST:PORT [--site SITE]   store it on the blackboard

Later subcommands (plant, render, machine, robot, order, run, report, record, replay, view) live with their
component (a module exposing ``build_subcommands``; see ``_builders``). What this module adds to every one of
them: no abbreviated flags (``allow_abbrev=False`` through the parser class), ``--version``, an example in
every help (``EXAMPLES``), the scenario as ``--scenario FILE`` everywhere (``run`` and ``render`` keep their
positional ``SCENARIO``), endpoints checked in one line before anything starts (``check_endpoint``), and a
client that would join a bus with no router answering exits 1 after ``--router-wait-s`` (default
``ROUTER_WAIT_S``) with "no zenoh router at ENDPOINT: start one with `microfab router`" (``wait_for_router``:
a TCP probe of the endpoints, before the zenoh session is opened).
Exit codes: 0 ok, 1 failed (or no router), 2 bad usage or invalid input, 130 interrupted.
"""

from __future__ import annotations

import os
import signal
import sys


def _interrupted_while_starting(signum: int, frame: object) -> None:
    """Ctrl-C while this module's imports run (seconds on a loaded machine): the same one line and exit code as
    later (``main``), no stack."""
    print("microfab: interrupted", file=sys.stderr)
    os._exit(130)


if __name__ == "__main__" or os.path.basename(sys.argv[0]) == "microfab":
    signal.signal(signal.SIGINT, _interrupted_while_starting)

import argparse  # noqa: E402
import logging  # noqa: E402
import re  # noqa: E402
import socket  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterable, Sequence  # noqa: E402
from pathlib import Path  # noqa: E402

from blackboard.client import Blackboard  # noqa: E402
from bus.bridge import Bus  # noqa: E402
from bus.protocol import MessageBus  # noqa: E402
from bus.runtime import EXIT_FAILED, EXIT_USAGE, run_process, setup_logging  # noqa: E402
from bus.session import BusSettings, add_bus_arguments, bus_settings_from_args  # noqa: E402
from fabcore.errors import BusError, BusTimeout, LaunchError, MicrofabError  # noqa: E402
from fabcore.scenario import Scenario  # noqa: E402

log = logging.getLogger("microfab.cli")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: How long a client waits for a router to answer on its endpoints before it exits (``--router-wait-s``).
ROUTER_WAIT_S = 5.0

EXIT_INTERRUPTED = 130
#: Commands that start their own router (their ``--connect`` names peers, not a router to wait for).
_STARTS_ROUTER = frozenset({"router", "up", "run"})


class EndpointError(BusError):
    """A zenoh endpoint that is not ``PROTOCOL/ADDRESS`` (e.g. ``127.0.0.1:7447`` without ``tcp/``)."""


class NoRouter(BusError):
    """No router answered on any endpoint a client was told to connect to, within the stated time."""

    def __init__(self, endpoints: Sequence[str], wait_s: float) -> None:
        listen = endpoints[0] if endpoints else DEFAULT_ENDPOINT
        super().__init__(f"no zenoh router at {', '.join(endpoints)} (nothing answered within {wait_s:g} s): "
                         f"start one with `microfab router --listen {listen}`")
        self.endpoints = tuple(endpoints)


# --- endpoints and the router probe --------------------------------------------------------------------------
#: zenoh's link protocols; those over TCP or UDP name HOST:PORT.
_HOST_PORT_PROTOCOLS = frozenset({"tcp", "tls", "udp", "quic", "ws"})
_OTHER_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe", "serial", "vsock"})
_ENDPOINT = re.compile(r"^(?P<proto>[a-z][a-z0-9-]*)/(?P<addr>[^#?\s]+)(?:[?#].*)?$")
_HOST_PORT = re.compile(r"^(?P<host>\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]{1,5})$")


def check_endpoint(endpoint: str) -> tuple[str, str, int | None]:
    """``(protocol, host, port)`` of a zenoh endpoint (port None for a protocol without one);
    ``EndpointError`` in one line otherwise."""
    example = "e.g. tcp/127.0.0.1:7447"
    m = _ENDPOINT.match(endpoint)
    if m is None:
        hint = f" (did you mean tcp/{endpoint}?)" if _HOST_PORT.match(endpoint) else ""
        raise EndpointError(f"invalid endpoint {endpoint!r}: expected PROTOCOL/HOST:PORT, {example}{hint}")
    proto, addr = m["proto"], m["addr"]
    if proto in _OTHER_PROTOCOLS:
        return proto, addr, None
    if proto not in _HOST_PORT_PROTOCOLS:
        known = ", ".join(sorted(_HOST_PORT_PROTOCOLS | _OTHER_PROTOCOLS))
        raise EndpointError(f"invalid endpoint {endpoint!r}: unknown protocol {proto!r} (one of {known})")
    hp = _HOST_PORT.match(addr)
    if hp is None or not 0 <= int(hp["port"]) <= 65535:
        raise EndpointError(f"invalid endpoint {endpoint!r}: {proto}/ needs HOST:PORT with a port 0-65535, {example}")
    return proto, hp["host"].strip("[]"), int(hp["port"])


def wait_for_router(endpoints: Iterable[str], *, wait_s: float, poll_s: float = 0.2) -> str | None:
    """The first endpoint (over TCP: ``tcp/``, ``tls/``, ``ws/``) where something accepts a connection, trying
    every ``poll_s`` for ``wait_s``; None if none did. Endpoints of other protocols cannot be probed: they
    count as answering (zenoh itself will tell)."""
    probes: list[tuple[str, str, int]] = []
    for ep in endpoints:
        proto, host, port = check_endpoint(ep)
        if proto not in ("tcp", "tls", "ws") or port is None:
            return ep
        probes.append((ep, host, port))
    deadline = time.monotonic() + wait_s
    while True:
        for ep, host, port in probes:
            left = deadline - time.monotonic()
            try:
                with socket.create_connection((host, port), timeout=max(0.05, min(0.5, left))):
                    return ep
            except OSError:
                continue
        if time.monotonic() >= deadline:
            return None
        time.sleep(min(poll_s, max(0.0, deadline - time.monotonic())))


def _check_bus_args(args: argparse.Namespace) -> None:
    """Endpoints well-formed (``EndpointError``) and, for a client that will join a router, one answering
    within ``--router-wait-s`` (``NoRouter``)."""
    connect: list[str] = list(getattr(args, "connect", None) or [])
    for ep in (*connect, *(getattr(args, "listen", None) or [])):
        check_endpoint(ep)
    if getattr(args, "mode", None) != "client" or args.command in _STARTS_ROUTER:
        return
    if getattr(args, "from_recording", None) is not None:
        return  # `microfab view --recording FILE.mcap --rrd OUT.rrd` reads a file, it joins no bus
    if getattr(args, "zenoh_config", None) is not None and not connect:
        return  # the endpoints are in the file
    if not connect:
        scheme = "tls" if getattr(args, "secure", None) else "tcp"
        connect = [f"{scheme}/127.0.0.1:7447"]  # what bus.session uses for a client without --connect
    wait_s = float(getattr(args, "router_wait_s", ROUTER_WAIT_S))
    if wait_for_router(connect, wait_s=wait_s) is None:
        raise NoRouter(connect, wait_s)


def _router(args: argparse.Namespace) -> int:
    from deploy.router import serve_router

    listen = tuple(args.listen) or (DEFAULT_ENDPOINT,)
    settings = BusSettings(site=args.site or "demo", mode="router", listen=listen,
                           connect=tuple(args.connect), config_file=args.zenoh_config)
    return run_process(lambda: serve_router(settings, router_id=args.id), name=f"router {args.id}")


def _blackboard(args: argparse.Namespace) -> int:
    from blackboard.server import BlackboardSettings, serve_blackboard

    settings = BlackboardSettings(bus=bus_settings_from_args(args), db=args.db, server_id=args.id)
    return run_process(lambda: serve_blackboard(settings), name=f"blackboard {args.id}")


def _up(args: argparse.Namespace) -> int:
    from deploy.launcher import Launcher, ProcSpec, python_module_argv

    endpoint = (args.listen or [DEFAULT_ENDPOINT])[0]
    site = args.site or "demo"

    async def main() -> int:
        launcher = Launcher(None)
        keys_site = BusSettings(site=site, mode="client", connect=(endpoint,))
        try:
            await launcher.start(ProcSpec(name="router", infrastructure=True, argv=python_module_argv(
                "router", "--listen", endpoint, "--site", site)))
            async with Bus.open(keys_site) as bus:
                launcher.bus = bus
                await bus.wait_alive([bus.keys.alive("router", "router")], timeout_s=30)
                await launcher.start(ProcSpec(
                    name="blackboard", infrastructure=True,
                    argv=python_module_argv("blackboard", "--connect", endpoint, "--site", site,
                                            "--db", str(args.db)),
                    ready_key=bus.keys.alive("blackboard", "bb"),
                ))
                log.info("router and blackboard are up on %s (site %s); Ctrl-C stops them", endpoint, site)
                await launcher.watch()
        except LaunchError as err:
            log.error("%s", err)
            return EXIT_FAILED
        finally:
            await launcher.stop()
        return 0

    return run_process(main, name="up")


# --- microfab scenario generate|check|schema|put ------------------------------------------------------------
def _scenario_generate(args: argparse.Namespace) -> int:
    from fabcore.generate import GenerateParams, generate_toml, parse_floor

    params = GenerateParams(robots=args.robots, machines=args.machines, orders=args.orders, seed=args.seed,
                            floor_m=None if args.floor is None else parse_floor(args.floor),
                            max_quantity=args.max_quantity, name=args.name)
    text = generate_toml(params)  # ScenarioError (exit 2): counts out of range, floor too small
    if args.out is None or str(args.out) == "-":
        sys.stdout.write(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, encoding="utf-8")
        print(f"wrote {args.out} ({params.scenario_name})")
    return 0


def add_scenario_file(p: argparse.ArgumentParser, *, default_shipped: bool) -> None:
    """``[FILE]`` or ``--scenario FILE`` (the same flag as every process's); ``default_shipped``: without either,
    the scenario installed with microfab (``scenarios/paper.toml``)."""
    default = "the shipped scenarios/paper.toml" if default_shipped else "required"
    p.add_argument("file", type=Path, nargs="?", default=None, metavar="FILE", help=f"scenario TOML ({default})")
    p.add_argument("--scenario", type=Path, default=None, dest="scenario_flag", metavar="FILE",
                   help="the same as FILE")
    p.set_defaults(scenario_default_shipped=default_shipped)


def _scenario_file(args: argparse.Namespace) -> Path:
    """The scenario file of ``add_scenario_file``'s arguments (``EndpointError``-like usage errors as
    ``ScenarioError``: exit 2)."""
    from fabcore.errors import ScenarioError

    given = [f for f in (args.file, args.scenario_flag) if f is not None]
    if len(given) == 2 and given[0] != given[1]:
        raise ScenarioError(f"two scenarios given ({given[0]} and --scenario {given[1]}): give one")
    if given:
        return Path(given[0])
    if args.scenario_default_shipped:
        return shipped_scenario()
    raise ScenarioError("no scenario given: name a FILE (or --scenario FILE)")


def shipped_scenario(name: str = "paper.toml") -> Path:
    """A scenario installed with microfab (the ``scenarios`` package data; in a clone: the tree's)."""
    from deploy.run import DEFAULT_SCENARIO

    return DEFAULT_SCENARIO.parent / name


def _scenario_check(args: argparse.Namespace) -> int:
    from fabcore.checks import check_scenario
    from fabcore.scenario import load_scenario

    path = _scenario_file(args)
    scenario = load_scenario(path, checks=False)  # ScenarioError (exit 2): not TOML, a bad field
    report = check_scenario(scenario)
    if report.errors:
        lines = [f"microfab scenario check: invalid scenario {path}:"]
        lines += [f"  {f}" for f in report.errors] + [f"  warning: {f}" for f in report.warnings]
        print("\n".join(lines), file=sys.stderr)
        return EXIT_USAGE
    counts = {"machines": len(scenario.machines), "stations": len(scenario.stations),
              "robots": len(scenario.robots), "orders": len(scenario.orders)}
    print(f"{path}: ok ({', '.join(f'{what}: {n}' for what, n in counts.items())})")
    for f in report.warnings:
        print(f"warning: {f}")
    return 0


def _scenario_schema(args: argparse.Namespace) -> int:
    import json

    from fabcore.scenario import Scenario, scenario_reference_markdown

    if args.markdown:
        sys.stdout.write(scenario_reference_markdown())
    else:
        print(json.dumps(Scenario.model_json_schema(), indent=2, ensure_ascii=False))
    return 0


async def put_scenario(bus: MessageBus, scenario: Scenario, *, deadline_s: float = 30.0) -> str:
    """Store ``scenario`` on the blackboard under ``fab/<site>/scenario`` of ``bus``'s site, acknowledged (the
    blackboard committed it); returns the stored version. ``BusTimeout`` if no blackboard answered within
    ``deadline_s``."""
    return await Blackboard(bus, writer="launcher").put_acked(bus.keys.scenario(), scenario, deadline_s=deadline_s)


def _scenario_put(args: argparse.Namespace) -> int:
    from fabcore.scenario import load_scenario

    scenario = load_scenario(_scenario_file(args))  # ScenarioError (exit 2) before joining the bus
    settings = bus_settings_from_args(args, site=scenario.site)

    async def main() -> int:
        async with Bus.open(settings) as bus:
            try:
                version = await put_scenario(bus, scenario, deadline_s=args.timeout_s)
            except BusTimeout:
                log.error("no blackboard of site %s committed the scenario within %g s (is it running, on the "
                          "same router and site?)", settings.site, args.timeout_s)
                return EXIT_FAILED
            print(f"stored scenario {scenario.name!r} at {bus.keys.scenario()} (version {version})")
        return 0

    return run_process(main, name="scenario put")


def _build_scenario(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("scenario", help="generate, check, describe and publish scenario files")
    ssub = p.add_subparsers(dest="scenario_command", required=True)

    g = ssub.add_parser("generate", help="write a random valid floor (deterministic by seed)")
    g.add_argument("--robots", type=int, required=True)
    g.add_argument("--machines", type=int, required=True)
    g.add_argument("--orders", type=int, required=True)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--floor", default=None, metavar="WxH", help="floor size in metres (default: the smallest "
                   "that fits the robots and machines)")
    g.add_argument("--max-quantity", type=int, default=2, help="parts per order: 1..this")
    g.add_argument("--name", default=None, help="scenario name (default gen-r<N>-m<M>-o<K>-s<S>)")
    g.add_argument("--out", type=Path, default=None, metavar="FILE", help="output file (default: stdout)")
    g.set_defaults(func=_scenario_generate, proc="scenario")

    c = ssub.add_parser("check", help="validate a scenario and run the floor checks (exit 2 naming the element)")
    add_scenario_file(c, default_shipped=True)
    c.set_defaults(func=_scenario_check, proc="scenario")

    s = ssub.add_parser("schema", help="print the scenario's JSON Schema (or, --markdown, its field reference)")
    s.add_argument("--markdown", action="store_true", help="the field reference of docs/scenario.md")
    s.set_defaults(func=_scenario_schema, proc="scenario")

    u = ssub.add_parser("put", help="publish a scenario on the blackboard for hand-started processes")
    add_scenario_file(u, default_shipped=False)
    _add_common(u)
    u.add_argument("--timeout-s", type=float, default=30.0, help="how long to wait for the blackboard's commit")
    u.set_defaults(func=_scenario_put, proc="scenario")


def _add_common(p: argparse.ArgumentParser, *, default_mode: str = "client") -> None:
    add_bus_arguments(p, default_mode=default_mode)  # type: ignore[arg-type]
    p.add_argument("--log-level", default="INFO")


Builder = Callable[[argparse._SubParsersAction], None]


def _build_core(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="run the zenoh router")
    _add_common(p, default_mode="router")
    p.add_argument("--id", default="router")
    p.set_defaults(func=_router, proc="router")

    p = sub.add_parser("blackboard", help="run the blackboard storage")
    _add_common(p)
    p.add_argument("--db", type=Path, default=Path("blackboard.sqlite3"), help="SQLite file")
    p.add_argument("--id", default="bb")
    p.set_defaults(func=_blackboard, proc="blackboard")

    p = sub.add_parser("up", help="run a router and a blackboard together (Ctrl-C stops both)")
    _add_common(p)
    p.add_argument("--db", type=Path, default=Path("blackboard.sqlite3"))
    p.set_defaults(func=_up, proc="up")


def _builders() -> list[Builder]:
    """The core subcommands plus those that live with their component (plant, agents, run)."""
    import importlib

    out: list[Builder] = [_build_core, _build_scenario]
    for mod in ("plant.cli", "agents.cli", "deploy.run", "deploy.secure", "deploy.record", "deploy.view"):
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as err:
            if err.name == mod:
                continue
            raise
        out.append(m.build_subcommands)
    return out


class Parser(argparse.ArgumentParser):
    """Every microfab parser (subparsers inherit the class): no abbreviated flags (``--realtim`` is an error,
    not ``--realtime``), and help texts keep the line breaks of their examples."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]


#: The examples shown under every subcommand's help (``microfab CMD --help``), by command path; each line is
#: a command that parses (tests/unit/test_cli.py parses every one).
EXAMPLES: dict[str, tuple[str, ...]] = {
    "": ("microfab run", "microfab run --scenario scenarios/cell.toml --out out/cell",
         "microfab router --listen tcp/127.0.0.1:7447", "microfab view --connect tcp/127.0.0.1:7447",
         "microfab robot --help"),
    "router": ("microfab router --listen tcp/127.0.0.1:7447", "microfab router --listen tcp/0.0.0.0:7447 --insecure",
               "microfab router --secure secure/ --listen tls/0.0.0.0:7447"),
    "blackboard": ("microfab blackboard --connect tcp/127.0.0.1:7447 --site demo --db bb.sqlite3",),
    "up": ("microfab up", "microfab up --listen tcp/127.0.0.1:7447 --site demo --db bb.sqlite3"),
    "scenario": ("microfab scenario check scenarios/paper.toml", "microfab scenario generate --robots 4 "
                 "--machines 3 --orders 5 --seed 1 --out floor.toml"),
    "scenario generate": ("microfab scenario generate --robots 4 --machines 3 --orders 5 --seed 1 --out floor.toml",
                          "microfab scenario generate --robots 20 --machines 12 --orders 30 --floor 24x16"),
    "scenario check": ("microfab scenario check", "microfab scenario check scenarios/cell.toml",
                       "microfab scenario check --scenario floor.toml"),
    "scenario schema": ("microfab scenario schema", "microfab scenario schema --markdown"),
    "scenario put": ("microfab scenario put --scenario scenarios/paper.toml --connect tcp/127.0.0.1:7447",),
    "plant": ("microfab plant --connect tcp/127.0.0.1:7447 --scenario scenarios/paper.toml",
              "microfab plant --connect tcp/127.0.0.1:7447 --realtime --record run.mp4"),
    "render": ("microfab render --scenario scenarios/paper.toml --out out/render",
               "microfab render out/paper/run.mcap --out out/paper/render   # a recorded run"),
    "machine": ("microfab machine --connect tcp/127.0.0.1:7447 --id M2 --scenario scenarios/paper.toml",
                "microfab machine --connect tcp/ROUTER:7447 --id M2   # the scenario from the blackboard"),
    "robot": ("microfab robot --connect tcp/127.0.0.1:7447 --id R1 --scenario scenarios/paper.toml",
              "microfab robot --connect tcp/ROUTER:7447 --id R1   # the scenario from the blackboard"),
    "order": ("microfab order --connect tcp/127.0.0.1:7447 --id O1 --scenario scenarios/paper.toml",),
    "run": ("microfab run", "microfab run --scenario scenarios/cell.toml --out out/cell",
            "microfab run scenarios/paper.toml --realtime", "microfab run --max-sim-s 60 --record out/paper.mp4"),
    "secure": ("microfab secure init scenarios/paper.toml --out secure/ --host cell=127.0.0.1",
               "microfab secure acl scenarios/paper.toml"),
    "secure init": ("microfab secure init scenarios/paper.toml --out secure/ --host cell=127.0.0.1",),
    "secure add-host": ("microfab secure add-host secure/ --name line2 --address 10.0.0.12",),
    "secure acl": ("microfab secure acl scenarios/paper.toml",),
    "host": ("microfab host site.toml --name cell", "microfab host site.toml --name cell --secure secure/"),
    "report": ("microfab report out/paper", "microfab report out/paper/run.mcap --out out/paper-replayed"),
}


def _examples(path: str) -> str | None:
    lines = EXAMPLES.get(path)
    if lines is None:
        return None
    return "examples:\n" + "\n".join(f"  {ln}" for ln in lines)


def _subparsers(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _finish(parser: argparse.ArgumentParser, path: str = "") -> None:
    """Examples for every help that has none of its own; ``--router-wait-s`` wherever ``--connect`` is; and
    ``--scenario FILE`` for ``run`` (whose scenario is positional)."""
    if parser.epilog is None:
        parser.epilog = _examples(path)
    if "--connect" in parser._option_string_actions and path not in _STARTS_ROUTER:
        parser.add_argument("--router-wait-s", type=float, default=ROUTER_WAIT_S, metavar="S",
                            help=f"exit (code 1) if no router answers on --connect within S seconds "
                            f"(default {ROUTER_WAIT_S:g})")
    if path == "run" and "--scenario" not in parser._option_string_actions:
        parser.add_argument("--scenario", type=Path, default=None, dest="scenario_flag", metavar="FILE",
                            help="the scenario, as every process takes it (the same as SCENARIO)")
    for name, child in _subparsers(parser).items():
        _finish(child, f"{path} {name}".strip())


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"microfab {version('microfab')}"
    except PackageNotFoundError:  # run from a tree that was never installed
        return "microfab (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="microfab", description="microfab: a flexible microproduction cell run by a multi-agent "
                    "system over Eclipse Zenoh. `microfab COMMAND --help` shows each command's flags and examples.")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for build in _builders():
        build(sub)
    _finish(parser)
    return parser


def _check_scenario_file(args: argparse.Namespace) -> None:
    """Load (and so check) the scenario file a process was given, raising ScenarioError (exit 2) for a bad one."""
    from fabcore.scenario import load_scenario

    if not hasattr(args, "mode"):  # no bus to join: the command checks its file itself
        return
    for name in ("scenario", "scenario_flag", "file"):
        path = getattr(args, name, None)
        if isinstance(path, Path) and path.suffix == ".toml" and args.command != "run":
            load_scenario(path)


def _run_scenario(args: argparse.Namespace) -> None:
    """``microfab run --scenario FILE`` is ``microfab run FILE``."""
    from fabcore.errors import ScenarioError

    flag = getattr(args, "scenario_flag", None)
    if args.command != "run" or flag is None:
        return
    from deploy.run import DEFAULT_SCENARIO

    if Path(args.scenario) != DEFAULT_SCENARIO and Path(args.scenario) != flag:
        raise ScenarioError(f"two scenarios given ({args.scenario} and --scenario {flag}): give one")
    args.scenario = flag


def render_argv(argv: Sequence[str]) -> list[str]:
    """``render --scenario FILE ...`` as plant/render.py's parser takes it (``render FILE ...``)."""
    out = list(argv)
    for i, a in enumerate(out):
        if a == "--":
            break
        if a == "--scenario" and i + 1 < len(out):
            value = out[i + 1]
            del out[i:i + 2]
            return [value, *out]
        if a.startswith("--scenario="):
            del out[i]
            return [a.split("=", 1)[1], *out]
    return out


def _main(argv: list[str]) -> int:
    if argv[:1] == ["render"]:  # has its own complete parser (plant/render.py; a recording: deploy/record.py)
        os.environ.setdefault("MUJOCO_GL", "egl")
        if any(a.endswith(".mcap") and not a.startswith("-") for a in argv[1:]):
            from deploy.record import render_main as render_recording_main

            return render_recording_main(argv[1:])
        from plant.render import render_main

        return render_main(render_argv(argv[1:]))
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(getattr(args, "proc", args.command), level=getattr(args, "log_level", "INFO"))
    try:
        _run_scenario(args)
        _check_scenario_file(args)  # a bad file is exit 2 naming the element, before any bus is tried
        _check_bus_args(args)
        code: int = args.func(args)
    except NoRouter as err:
        print(f"microfab {args.command}: {err}", file=sys.stderr)
        return EXIT_FAILED
    except MicrofabError as err:
        print(f"microfab {args.command}: {err}", file=sys.stderr)
        return EXIT_USAGE
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """The ``microfab`` command (see the module docstring); returns the exit code."""
    if signal.getsignal(signal.SIGINT) is _interrupted_while_starting:
        signal.signal(signal.SIGINT, signal.default_int_handler)  # from here on Ctrl-C is KeyboardInterrupt
    try:
        return _main(list(sys.argv[1:] if argv is None else argv))
    except KeyboardInterrupt:  # Ctrl-C before a process's own signal handling started (e.g. the router probe)
        print("microfab: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def entry() -> None:
    """Console-script entry: run, flush, and leave without waiting for zenoh's threads at interpreter
    shutdown (the session is already closed on every exit path; zenoh-python #434)."""
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    entry()
