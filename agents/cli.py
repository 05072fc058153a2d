"""``microfab machine|robot|order --id ID [--scenario FILE] --connect ...``: one agent per process.

The scenario file is read once, here: an invalid file or an id it does not name exits 2 (naming the
file and the field) before the process joins the bus, and the loaded ``Scenario`` travels on in
``AgentSettings``. Without ``--scenario`` the process reads it from the blackboard
(``blackboard.scenario.load_scenario_for_process``, the loader the plant shares).
"""

from __future__ import annotations

import argparse
import asyncio
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

from agents.base import AgentContext, AgentSettings, Kind, SimClock
from blackboard.client import Blackboard
from blackboard.scenario import load_scenario_for_process
from bus.bridge import Bus
from bus.runtime import run_process
from bus.session import add_bus_arguments, bus_settings_from_args
from fabcore.scenario import Scenario, load_scenario

KINDS: tuple[tuple[Kind, str], ...] = (("machine", "a machine tool agent"), ("robot", "a transport robot agent"),
                                       ("order", "an order agent"))


class Agent(Protocol):
    async def run(self) -> int | None: ...


def build_agent(ctx: AgentContext) -> Agent:
    """The agent of ``ctx.settings`` (kind and id) on ``ctx``; ScenarioError if the scenario lacks it."""
    kind, agent_id, scenario = ctx.settings.kind, ctx.settings.agent_id, ctx.scenario
    if kind == "machine":
        from agents.machine import MachineAgent

        return MachineAgent(ctx=ctx, spec=scenario.machine(agent_id))
    if kind == "order":
        from agents.order import OrderAgent

        return OrderAgent(ctx=ctx, spec=scenario.order(agent_id))
    from agents.robot.agent import RobotAgent

    return RobotAgent(ctx=ctx, spec=scenario.robot(agent_id))


async def serve_agent(settings: AgentSettings) -> int:
    async with Bus.open(settings.bus) as bus:
        scenario = await load_scenario_for_process(bus, settings.scenario, timeout_s=settings.scenario_timeout_s)
        bb = Blackboard(bus, writer=f"{settings.kind}-{settings.agent_id}")  # its own acknowledged-put key (ACL)
        ctx = AgentContext(settings=settings, bus=bus, bb=bb, scenario=scenario,
                           clock=SimClock(bus, kind=settings.kind, agent_id=settings.agent_id))
        agent = build_agent(ctx)
        bus.declare_token(bus.keys.alive(settings.kind, settings.agent_id))
        async with asyncio.TaskGroup() as tg:
            clock = tg.create_task(ctx.clock.run(), name="sim clock")
            code = await agent.run()
            clock.cancel()
        return int(code or 0)


def check_agent(scenario: Scenario, kind: Kind, agent_id: str) -> None:
    """ScenarioError (exit 2) unless ``scenario`` has a ``kind`` named ``agent_id``."""
    {"machine": scenario.machine, "robot": scenario.robot, "order": scenario.order}[kind](agent_id)


def _agent(kind: Kind) -> Callable[[argparse.Namespace], int]:
    def handler(args: argparse.Namespace) -> int:
        scenario: Scenario | None = None
        if args.scenario is not None:
            scenario = load_scenario(args.scenario)  # ScenarioError -> exit 2 naming the file and field
            check_agent(scenario, kind, args.id)
        settings = AgentSettings(kind=kind, agent_id=args.id,
                                 bus=bus_settings_from_args(args, site=scenario.site if scenario else None),
                                 scenario=scenario, seed=args.seed)
        return run_process(lambda: serve_agent(settings), name=f"{kind} {args.id}")

    return handler


def build_subcommands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    for kind, text in KINDS:
        p = sub.add_parser(kind, help=f"run {text}")
        add_bus_arguments(p)
        p.add_argument("--log-level", default="INFO")
        p.add_argument("--id", required=True, help=f"the {kind}'s id in the scenario")
        p.add_argument("--scenario", type=Path, default=None,
                       help="scenario TOML (default: read it from the blackboard)")
        p.add_argument("--seed", type=int, default=0, help="seed of the random priority tie-break")
        p.set_defaults(func=_agent(kind), proc=kind)
