"""The ``microfab`` command line. Every process has one settings object built from its flags.

Subcommands::

    microfab router      --listen tcp/127.0.0.1:7447
    microfab blackboard  --connect tcp/127.0.0.1:7447 --site demo --db PATH
    microfab up          [--listen ENDPOINT] [--db PATH]   router + blackboard, Ctrl-C stops both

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

from bus.bridge import Bus
from bus.runtime import EXIT_FAILED, EXIT_USAGE, run_process, setup_logging
from bus.session import BusSettings, add_bus_arguments, bus_settings_from_args
from fabcore.errors import LaunchError, MicrofabError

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


def _add_common(p: argparse.ArgumentParser, *, default_mode: str = "client") -> None:
    add_bus_arguments(p, default_mode=default_mode)  # type: ignore[arg-type]
    p.add_argument("--log-level", default="INFO")


Builder = Callable[[argparse._SubParsersAction], None]  # type: ignore[type-arg]


def _build_core(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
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

    out: list[Builder] = [_build_core]
    for mod in ("plant.cli", "agents.cli", "deploy.run"):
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
