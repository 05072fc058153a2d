"""``microfab plant`` and ``microfab render`` subcommands.

``microfab plant --scenario FILE`` reads the file once, here (an invalid one exits 2 naming the file and
the field, before the process joins the bus) and passes the loaded ``Scenario`` on; without
``--scenario`` the plant reads it from the blackboard (``blackboard.scenario``, the loader the agents
share).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from bus.runtime import run_process
from bus.session import add_bus_arguments, bus_settings_from_args
from fabcore.scenario import load_scenario


def _plant(args: argparse.Namespace) -> int:
    from plant.node import PlantNodeSettings, serve_plant

    scenario = None if args.scenario is None else load_scenario(args.scenario)  # ScenarioError -> exit 2
    if args.record is not None:
        os.environ.setdefault("MUJOCO_GL", "egl")
    settings = PlantNodeSettings(
        bus=bus_settings_from_args(args, site=scenario.site if scenario else None),
        scenario=scenario,
        mode="realtime" if args.realtime else "lockstep",
        max_rtf=None if args.max_rtf <= 0 else args.max_rtf,
        max_sim_s=args.max_sim_s,
        record=args.record,
        wait_for_agents=args.wait_for_agents, wait_for_agents_s=args.wait_for_agents_s,
    )
    return run_process(lambda: serve_plant(settings), name="plant")


def build_subcommands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("plant", help="run the MuJoCo plant (postures, clock, contacts)")
    add_bus_arguments(p)
    p.add_argument("--log-level", default="INFO")
    p.add_argument("--scenario", type=Path, default=None,
                   help="scenario TOML (default: read it from the blackboard)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true", default=True,
                      help="advance a tick only when every active robot commanded it (default)")
    mode.add_argument("--realtime", action="store_true", help="pace to the wall clock")
    p.add_argument("--max-rtf", type=float, default=20.0,
                   help="lock-step: cap on simulated/wall speed (0: as fast as possible)")
    p.add_argument("--max-sim-s", type=float, default=None, help="stop after this much simulated time")
    p.add_argument("--record", type=Path, default=None, help="write a video of the run (.mp4 or .gif)")
    p.add_argument("--wait-for-agents", "--wait-for-robots", dest="wait_for_agents", action="store_true",
                   help="start the clock only once every agent of the scenario (machines, robots, orders) is alive")
    p.add_argument("--wait-for-agents-s", "--wait-for-robots-s", dest="wait_for_agents_s", type=float, default=None,
                   help="how long to wait for them (default: 60 s + 5 s per agent)")
    p.set_defaults(func=_plant, proc="plant")

    # `microfab render ...` is dispatched before this parser (deploy/cli.py): listed here for --help.
    sub.add_parser("render", help="render a scenario headless: PNG snapshots and a video (see render --help)")
