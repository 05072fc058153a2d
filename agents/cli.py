"""``microfab machine|robot|order --id ID [--scenario FILE] --connect ...``: one agent per process."""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path

from agents.base import AgentContext, AgentSettings, SimClock, load_agent_scenario
from blackboard.client import Blackboard
from bus.bridge import Bus
from bus.runtime import run_process
from bus.session import add_bus_arguments, bus_settings_from_args
from fabcore.scenario import load_scenario


async def serve_agent(settings: AgentSettings) -> int:
    async with Bus.open(settings.bus) as bus:
        scenario = await load_agent_scenario(bus, settings.scenario_path)
        ctx = AgentContext(settings=settings, bus=bus, bb=Blackboard(bus), scenario=scenario, clock=SimClock(bus))
        if settings.kind == "machine":
            from agents.machine import MachineAgent

            agent: object = MachineAgent(ctx=ctx, spec=scenario.machine(settings.agent_id))
        elif settings.kind == "order":
            from agents.order import OrderAgent

            agent = OrderAgent(ctx=ctx, spec=scenario.order(settings.agent_id))
        else:
            from agents.robot.agent import RobotAgent

            agent = RobotAgent(ctx=ctx, spec=scenario.robot(settings.agent_id))
        bus.declare_token(bus.keys.alive(settings.kind, settings.agent_id))
        clock_task = asyncio.create_task(ctx.clock.run())
        try:
            code = await agent.run()  # type: ignore[attr-defined]
        finally:
            clock_task.cancel()
        return int(code or 0)


def _agent(kind: str):  # type: ignore[no-untyped-def]
    def handler(args: argparse.Namespace) -> int:
        site = None
        if args.scenario is not None:
            scen = load_scenario(args.scenario)  # ScenarioError -> exit 2 naming the file and field
            site = scen.site
            {"machine": scen.machine, "robot": scen.robot, "order": scen.order}[kind](args.id)
        settings = AgentSettings(kind=kind, agent_id=args.id, bus=bus_settings_from_args(args, site=site),  # type: ignore[arg-type]
                                 scenario_path=args.scenario, seed=args.seed)
        return run_process(lambda: serve_agent(settings), name=f"{kind} {args.id}")

    return handler


def build_subcommands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    for kind, text in (("machine", "a machine tool agent"), ("robot", "a transport robot agent"),
                       ("order", "an order agent")):
        p = sub.add_parser(kind, help=f"run {text}")
        add_bus_arguments(p)
        p.add_argument("--log-level", default="INFO")
        p.add_argument("--id", required=True, help=f"the {kind}'s id in the scenario")
        p.add_argument("--scenario", type=Path, default=None,
                       help="scenario TOML (default: read it from the blackboard)")
        p.add_argument("--seed", type=int, default=0, help="seed of the random priority tie-break")
        p.set_defaults(func=_agent(kind), proc=kind)
