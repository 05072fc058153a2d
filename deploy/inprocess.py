"""The whole cell in one event loop: every agent of a scenario on an in-process memory bus.

Requires: a scenario. Provides ``run_in_process``: a ``bus.memory.MemoryNetwork`` (one bus per agent,
as one zenoh session per process), the real blackboard server on SQLite ``:memory:``, the real plant
node in lock-step on a plant body — ``plant.kinematic.KinematicSim`` by default (no physics, fast) or
the MuJoCo ``plant.sim.PlantSim`` —, and the real machine, order and robot agents (robots on the bus
drivetrain, as in the cell). It runs until every order is done or failed, or ``max_sim_s`` of simulated
time passed, and returns an ``InProcessResult``: the final blackboard (task records, order states), the
minimum robot-robot separation sampled at every physics sub-step, the contacts and the time taken.

This is the middle test tier (tests/cell): minutes of multiprocess cell become seconds, with the same
agents, protocol and blackboard. What it does not exercise: zenoh itself, process start-up, signals.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from agents.base import AgentContext, AgentSettings, SimClock
from agents.machine import MachineAgent
from agents.order import OrderAgent
from agents.robot.agent import RobotAgent
from agents.robot.params import RobotParams
from blackboard.client import Blackboard
from blackboard.memory import memory_blackboard
from bus.memory import MemoryBus, MemoryNetwork
from bus.messages import OrderState, TaskRecord
from bus.session import BusSettings
from fabcore.scenario import Scenario
from plant.node import PlantNode, PlantNodeSettings

log = logging.getLogger("microfab.inprocess")

PlantKind = Literal["kinematic", "mujoco"]


@dataclass(frozen=True, kw_only=True)
class InProcessSettings:
    """``max_rtf``: simulated seconds per wall second at most (auctions and planning take wall time while
    idle robots do not hold the lock-step clock); ``max_sim_s``: give up after this much simulated time."""

    seed: int = 0
    plant: PlantKind = "kinematic"
    max_rtf: float | None = 30.0
    max_sim_s: float = 1800.0
    robot_params: RobotParams | None = None  # default: the scenario's, solving inline (one loop for all)


@dataclass
class InProcessResult:
    scenario: Scenario
    orders: dict[str, OrderState]
    tasks: dict[str, TaskRecord]
    min_separation_m: float
    min_separation_pair: tuple[str, str] | None
    contacts: list[tuple[str, str, float]]
    sim_s: float
    wall_s: float
    timed_out: bool
    failed_agents: dict[str, str] = field(default_factory=dict)

    @property
    def all_orders_done(self) -> bool:
        return len(self.orders) == len(self.scenario.orders) and all(o.status == "done" for o in self.orders.values())

    @property
    def robot_contacts(self) -> list[tuple[str, str, float]]:
        robots = {r.id for r in self.scenario.robots}
        return [c for c in self.contacts if c[0] in robots and c[1] in robots]


class _Separation:
    """Wraps a plant body: the minimum robot-robot distance after every sub-step of ``step_for``."""

    def __init__(self, sim: Any) -> None:
        self.sim = sim
        self.min_m = math.inf
        self.pair: tuple[str, str] | None = None
        self.contacts: list[tuple[str, str, float]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.sim, name)

    def step_for(self, duration_s: float) -> list[Any]:
        seen = list(self.sim.step_for(duration_s))
        ps = self.sim.postures()
        for a, b in itertools.combinations(sorted(ps), 2):
            d = math.hypot(ps[a].x_m - ps[b].x_m, ps[a].y_m - ps[b].y_m)
            if d < self.min_m:
                self.min_m, self.pair = d, (a, b)
        self.contacts.extend((c.a, c.b, c.t_s) for c in seen)
        return seen


def _make_sim(scenario: Scenario, kind: PlantKind) -> Any:
    if kind == "mujoco":
        from plant.sim import PlantSim

        return PlantSim(scenario)
    from plant.kinematic import KinematicSim

    return KinematicSim(scenario)


@contextlib.asynccontextmanager
async def _agent_bus(net: MemoryNetwork, site: str) -> AsyncIterator[MemoryBus]:
    bus = net.open(site)
    try:
        yield bus
    finally:
        await bus.close()


async def run_in_process(scenario: Scenario, *, settings: InProcessSettings | None = None,
                         on_ready: Callable[[MemoryNetwork], Any] | None = None) -> InProcessResult:
    """Run ``scenario`` in this event loop (see the module docstring)."""
    st = settings or InProcessSettings()
    site = scenario.site
    net = MemoryNetwork()
    t_wall = time.perf_counter()
    sim = _Separation(_make_sim(scenario, st.plant))
    failed: dict[str, str] = {}
    async with contextlib.AsyncExitStack() as stack:
        await stack.enter_async_context(memory_blackboard(net, site))
        observer = await stack.enter_async_context(_agent_bus(net, site))
        plant_bus = await stack.enter_async_context(_agent_bus(net, site))
        node = PlantNode(plant_bus, sim, scenario, settings=PlantNodeSettings(
            bus=BusSettings(site=site), mode="lockstep", max_rtf=st.max_rtf, max_sim_s=st.max_sim_s,
            wait_for_robots_s=60.0))
        bb = Blackboard(observer)
        orders_sub = observer.subscribe(observer.keys.all_states("order"), OrderState, mode="latest")
        agents: list[tuple[str, Any, AgentContext]] = []
        for kind, ids in (("machine", [m.id for m in scenario.machines]), ("robot", [r.id for r in scenario.robots]),
                          ("order", [o.id for o in scenario.orders])):
            for agent_id in ids:
                bus = await stack.enter_async_context(_agent_bus(net, site))
                ctx = AgentContext(settings=AgentSettings(kind=kind, agent_id=agent_id,  # type: ignore[arg-type]
                                                          bus=BusSettings(site=site), seed=st.seed),
                                   bus=bus, bb=Blackboard(bus), scenario=scenario, clock=SimClock(bus))
                agent: Any
                if kind == "machine":
                    agent = MachineAgent(ctx=ctx, spec=scenario.machine(agent_id))
                elif kind == "robot":
                    params = st.robot_params or replace(RobotParams.from_scenario(scenario), solve_off_loop=False)
                    agent = RobotAgent(ctx, scenario.robot(agent_id), params=params)
                else:
                    agent = OrderAgent(ctx=ctx, spec=scenario.order(agent_id))
                agents.append((f"{kind}-{agent_id}", agent, ctx))
        if on_ready is not None:
            on_ready(net)

        async def run_agent(name: str, agent: Any, ctx: AgentContext) -> None:
            ctx.bus.declare_token(ctx.bus.keys.alive(ctx.settings.kind, ctx.settings.agent_id))
            try:
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(ctx.clock.run())
                    await agent.run()
                    raise _Done
            except* _Done:
                pass
            except* Exception as eg:  # an agent that dies is a finding, not the harness's crash
                failed[name] = "; ".join(repr(e) for e in eg.exceptions)
                log.error("%s died: %s", name, failed[name])

        orders: dict[str, OrderState] = {}

        async def until_orders_end() -> None:
            async for r in orders_sub:
                orders[r.v.order_id] = r.v
                if len(orders) == len(scenario.orders) and all(o.status in ("done", "failed")
                                                               for o in orders.values()):
                    return

        timed_out = False
        try:
            async with asyncio.TaskGroup() as tg:
                plant_task = tg.create_task(node.run())
                runners = [tg.create_task(run_agent(n, a, c)) for n, a, c in agents]
                waiter = tg.create_task(until_orders_end())
                done, _ = await asyncio.wait({plant_task, waiter}, return_when=asyncio.FIRST_COMPLETED)
                timed_out = waiter not in done
                for t in [plant_task, waiter, *runners]:
                    t.cancel()
        except* asyncio.CancelledError:
            pass
        tasks = {k.rsplit("/", 1)[-1]: v.v for k, v in (await bb.get_many(observer.keys.all_tasks(),
                                                                            TaskRecord)).items()}
        stored = await bb.get_many(observer.keys.all_states("order"), OrderState)
        for r in stored.values():
            orders[r.v.order_id] = r.v
    return InProcessResult(scenario=scenario, orders=orders, tasks=tasks, min_separation_m=sim.min_m,
                           min_separation_pair=sim.pair, contacts=sim.contacts, sim_s=float(sim.time_s),
                           wall_s=time.perf_counter() - t_wall, timed_out=timed_out, failed_agents=failed)


class _Done(Exception):
    """Ends an agent's task group when its ``run`` returned."""
