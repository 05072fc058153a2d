"""The ``microfab`` command line. Every process has one settings object built from its flags.

Subcommands::

    microfab router      --listen tcp/127.0.0.1:7447
    microfab blackboard  --connect tcp/127.0.0.1:7447 --site demo --db PATH
    microfab up          [--listen ENDPOINT] [--db PATH]   router + blackboard, Ctrl-C stops both
    microfab scenario generate --robots N --machines M --orders K [--seed S] [--floor WxH] [--out FILE]
    microfab scenario check FILE       exit 0 "ok" (+ warnings), exit 2 naming the element
    microfab scenario schema [--markdown]
    microfab scenario put FILE --connect tcp/HOST:PORT [--site SITE]   store it on the blackboard

Later subcommands (plant, render, machine, robot, order, run) live with their component
(a module exposing ``build_subcommands``; see ``_builders``).
Exit codes: 0 ok, 1 failed, 2 bad usage or invalid input.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from blackboard.client import Blackboard
from bus.bridge import Bus
from bus.protocol import MessageBus
from bus.runtime import EXIT_FAILED, EXIT_USAGE, run_process, setup_logging
from bus.session import BusSettings, add_bus_arguments, bus_settings_from_args
from fabcore.errors import BusTimeout, LaunchError, MicrofabError
from fabcore.scenario import Scenario

log = logging.getLogger("microfab.cli")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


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


def _scenario_check(args: argparse.Namespace) -> int:
    from fabcore.checks import check_scenario
    from fabcore.scenario import load_scenario

    scenario = load_scenario(args.file, checks=False)  # ScenarioError (exit 2): not TOML, a bad field
    report = check_scenario(scenario)
    if report.errors:
        lines = [f"microfab scenario check: invalid scenario {args.file}:"]
        lines += [f"  {f}" for f in report.errors] + [f"  warning: {f}" for f in report.warnings]
        print("\n".join(lines), file=sys.stderr)
        return EXIT_USAGE
    counts = {"machines": len(scenario.machines), "stations": len(scenario.stations),
              "robots": len(scenario.robots), "orders": len(scenario.orders)}
    print(f"{args.file}: ok ({', '.join(f'{what}: {n}' for what, n in counts.items())})")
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
    return await Blackboard(bus).put_acked(bus.keys.scenario(), scenario, deadline_s=deadline_s)


def _scenario_put(args: argparse.Namespace) -> int:
    from fabcore.scenario import load_scenario

    scenario = load_scenario(args.file)  # ScenarioError (exit 2) before joining the bus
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
    c.add_argument("file", type=Path)
    c.set_defaults(func=_scenario_check, proc="scenario")

    s = ssub.add_parser("schema", help="print the scenario's JSON Schema (or, --markdown, its field reference)")
    s.add_argument("--markdown", action="store_true", help="the field reference of docs/scenario.md")
    s.set_defaults(func=_scenario_schema, proc="scenario")

    u = ssub.add_parser("put", help="publish a scenario on the blackboard for hand-started processes")
    u.add_argument("file", type=Path)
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="microfab", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for build in _builders():
        build(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["render"]:  # has its own complete parser (plant/render.py)
        import os

        os.environ.setdefault("MUJOCO_GL", "egl")
        from plant.render import render_main

        return render_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(getattr(args, "proc", args.command), level=getattr(args, "log_level", "INFO"))
    try:
        code: int = args.func(args)
    except MicrofabError as err:
        print(f"microfab {args.command}: {err}", file=sys.stderr)
        return EXIT_USAGE
    return code


def entry() -> None:
    """Console-script entry: run, flush, and leave without waiting for zenoh's threads at interpreter
    shutdown (the session is already closed on every exit path; zenoh-python #434)."""
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    entry()
