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
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from agents.base import AgentContext, AgentSettings, SimClock
from agents.machine import MachineAgent
from agents.order import OrderAgent
from agents.robot.agent import RobotAgent
from agents.robot.params import RobotParams
from blackboard.client import Blackboard
from blackboard.memory import serving_blackboard
from blackboard.store import Store
from bus.memory import MemoryBus, MemoryNetwork
from bus.messages import AgentEvent, OrderState, Posture, TaskRecord
from bus.session import BusSettings
from fabcore.scenario import Machine, Scenario, Station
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
    linger_s: float = 0.0  # simulated seconds the cell runs on after the last order ended (robots park)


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
    faults: list[FaultRecord] = field(default_factory=list)
    final_postures: dict[str, Posture] = field(default_factory=dict)
    dock_crowd: dict[str, int] = field(default_factory=dict)  # most robots on one dock at once, per place
    events: list[AgentEvent] = field(default_factory=list)  # every agent event of the run, in order

    def agent_events(self, what: str) -> list[AgentEvent]:
        return [e for e in self.events if e.what == what]

    @property
    def all_orders_done(self) -> bool:
        return len(self.orders) == len(self.scenario.orders) and all(o.status == "done" for o in self.orders.values())

    @property
    def robot_contacts(self) -> list[tuple[str, str, float]]:
        robots = {r.id for r in self.scenario.robots}
        return [c for c in self.contacts if c[0] in robots and c[1] in robots]


class _Separation:
    """Wraps a plant body: after every control period, the minimum robot-robot distance and which robots
    stand on which dock (within ``dock_radius_m``); the most robots seen on one dock at once."""

    def __init__(self, sim: Any, docks: dict[str, tuple[float, float]], dock_radius_m: float) -> None:
        self.sim = sim
        self.min_m = math.inf
        self.pair: tuple[str, str] | None = None
        self.contacts: list[tuple[str, str, float]] = []
        self.docks = docks
        self.dock_radius_m = dock_radius_m
        self.dock_crowd: dict[str, int] = dict.fromkeys(docks, 0)
        self._dock_xy = np.array(list(docks.values()), dtype=float).reshape(-1, 2)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.sim, name)

    def step_for(self, duration_s: float) -> list[Any]:
        seen = list(self.sim.step_for(duration_s))
        xy = self.sim.positions_m()
        ids = self.sim.robot_ids
        if len(ids) > 1:
            d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
            d[np.tril_indices(len(ids))] = math.inf
            i, j = np.unravel_index(int(np.argmin(d)), d.shape)
            if d[i, j] < self.min_m:
                self.min_m, self.pair = float(d[i, j]), (ids[i], ids[j])
        self.contacts.extend((c.a, c.b, c.t_s) for c in seen)
        if self._dock_xy.size:
            gap = np.hypot(xy[:, None, 0] - self._dock_xy[None, :, 0], xy[:, None, 1] - self._dock_xy[None, :, 1])
            for place, n in zip(self.docks, (gap < self.dock_radius_m).sum(axis=0), strict=True):
                if n > self.dock_crowd[place]:
                    self.dock_crowd[place] = int(n)
        return seen


def _make_sim(scenario: Scenario, kind: PlantKind) -> Any:
    if kind == "mujoco":
        from plant.sim import PlantSim

        return PlantSim(scenario)
    from plant.kinematic import KinematicSim

    return KinematicSim(scenario)


FaultAction = Literal["kill", "restart", "cut"]


@dataclass(frozen=True, kw_only=True)
class Fault:
    """One fault: at simulated time ``at_sim_s``, ``target`` ("robot-R1", "machine-M2", "order-O1", "blackboard" or
    "plant" — the plant only ``cut``) is killed (``kill``: its task cancelled and its bus closed, as kill -9 does;
    it stays dead), killed and started again with the same id after ``duration_s`` of wall time (``restart``), or
    cut off the network for ``duration_s`` of wall time and joined again (``cut``: its liveliness tokens vanish and
    come back; nothing passes either way meanwhile — a paused process or a lost link). ``on_dock`` (robots): not at
    ``at_sim_s`` but at the first tick from then on where the robot stands on a dock (within the dock radius, slower
    than 5 cm/s) — loading or unloading there. ``off_dock`` (robots): the first tick from ``at_sim_s`` on where the
    robot is not within ``dock_clear_m`` of a dock (a robot killed for good there blocks it: an order that needs
    that dock fails, with its reason — a separate test). ``carrying`` (robots): the first tick from ``at_sim_s``
    on where the robot carries a part away from every dock."""

    at_sim_s: float
    target: str
    action: FaultAction
    duration_s: float = 3.0
    on_dock: bool = False
    off_dock: bool = False
    carrying: bool = False


@dataclass
class FaultRecord:
    fault: Fault
    applied_sim_s: float
    applied_wall_s: float
    ended_wall_s: float | None = None


class _Slot:
    """One agent (or the blackboard) of the cell: what ``Fault`` acts on. Its memory is a cache: a restart
    builds a new instance with the same id, which resumes from the blackboard."""

    def __init__(self, cell: _Cell, name: str, kind: str, agent_id: str) -> None:
        self.cell = cell
        self.name = name
        self.kind = kind
        self.agent_id = agent_id
        self.bus: MemoryBus | None = None
        self.task: asyncio.Task[None] | None = None
        self.starts = 0

    def start(self, tg: asyncio.TaskGroup) -> None:
        self.starts += 1
        self.bus = self.cell.net.open(self.cell.site)
        self.task = tg.create_task(self._run(self.bus), name=self.name)

    async def _run(self, bus: MemoryBus) -> None:
        try:
            if self.kind == "blackboard":
                async with serving_blackboard(bus, store=Store(self.cell.db_path)):
                    await asyncio.Event().wait()
            agent, ctx = self.cell.make_agent(self.kind, self.agent_id, bus)
            bus.declare_token(bus.keys.alive(self.kind, self.agent_id))
            async with asyncio.TaskGroup() as tg:
                tg.create_task(ctx.clock.run())
                await agent.run()
                raise _Done
        except* _Done:
            pass
        except* Exception as eg:  # an agent that dies is a finding, not the harness's crash
            self.cell.failed[self.name] = "; ".join(repr(e) for e in eg.exceptions)
            log.error("%s died: %s", self.name, self.cell.failed[self.name])

    async def kill(self) -> None:
        task, bus = self.task, self.bus
        self.task = self.bus = None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if bus is not None:
            await bus.close()


class _Cell:
    def __init__(self, scenario: Scenario, settings: InProcessSettings, db_path: Path | None) -> None:
        self.scenario = scenario
        self.settings = settings
        self.site = scenario.site
        self.net = MemoryNetwork()
        self.db_path = db_path
        self.plant_bus: MemoryBus | None = None
        self.failed: dict[str, str] = {}
        self.slots: dict[str, _Slot] = {"blackboard": _Slot(self, "blackboard", "blackboard", "bb")}
        for kind, ids in (("machine", [m.id for m in scenario.machines]), ("robot", [r.id for r in scenario.robots]),
                          ("order", [o.id for o in scenario.orders])):
            for agent_id in ids:
                self.slots[f"{kind}-{agent_id}"] = _Slot(self, f"{kind}-{agent_id}", kind, agent_id)

    def make_agent(self, kind: str, agent_id: str, bus: MemoryBus) -> tuple[Any, AgentContext]:
        sc, st = self.scenario, self.settings
        ctx = AgentContext(settings=AgentSettings(kind=kind, agent_id=agent_id,  # type: ignore[arg-type]
                                                  bus=BusSettings(site=self.site), seed=st.seed),
                           bus=bus, bb=Blackboard(bus, writer=f"{kind}-{agent_id}"), scenario=sc,
                           clock=SimClock(bus, kind=kind, agent_id=agent_id))
        agent: Any
        if kind == "machine":
            agent = MachineAgent(ctx=ctx, spec=sc.machine(agent_id))
        elif kind == "robot":
            params = st.robot_params or RobotParams.from_scenario(sc)
            agent = RobotAgent(ctx, sc.robot(agent_id), params=params)
        else:
            agent = OrderAgent(ctx=ctx, spec=sc.order(agent_id))
        return agent, ctx

    async def apply(self, fault: Fault, tg: asyncio.TaskGroup, record: FaultRecord) -> None:
        slot = self.slots.get(fault.target)
        if fault.target == "plant" and fault.action != "cut":
            raise ValueError(f"the plant can only be cut off in process, not {fault.action!r}")
        if slot is None and fault.target != "plant":
            raise ValueError(f"fault target {fault.target!r} is not in the cell (one of: plant, "
                             f"{', '.join(self.slots)})")
        log.warning("fault: %s %s at t=%.1f s", fault.action, fault.target, record.applied_sim_s)
        if fault.action == "cut":
            bus = self.plant_bus if slot is None else slot.bus
            assert bus is not None
            bus.disconnect()
            try:
                await asyncio.sleep(fault.duration_s)
            finally:  # also when the run ends meanwhile: the blackboard is read out after
                if not bus.closed:
                    bus.reconnect()
        else:
            assert slot is not None
            await slot.kill()
            if fault.action == "restart":
                await asyncio.sleep(fault.duration_s)
                slot.start(tg)
        record.ended_wall_s = time.perf_counter()


async def run_in_process(scenario: Scenario, *, settings: InProcessSettings | None = None,
                         faults: Sequence[Fault] = (), db_path: Path | None = None) -> InProcessResult:
    """Run ``scenario`` in this event loop (see the module docstring), injecting ``faults``. ``db_path``: the
    blackboard's SQLite file (default ``:memory:``; a blackboard restart needs a file to come back from)."""
    st = settings or InProcessSettings()
    if any(f.target == "blackboard" and f.action == "restart" for f in faults) and db_path is None:
        raise ValueError("a blackboard restart needs db_path (its store must outlive the process)")
    cell = _Cell(scenario, st, db_path)
    site = scenario.site
    t_wall = time.perf_counter()
    places: list[Machine | Station] = [*scenario.machines, *scenario.stations]
    docks = {pl.id: (pl.dock.x_m, pl.dock.y_m) for pl in places}
    sim = _Separation(_make_sim(scenario, st.plant), docks, RobotParams().arrive_tol_m * 2)
    records: list[FaultRecord] = []
    orders: dict[str, OrderState] = {}
    timed_out = False
    observer = cell.net.open(site)
    plant_bus = cell.plant_bus = cell.net.open(site)
    try:
        node = PlantNode(plant_bus, sim, scenario, settings=PlantNodeSettings(
            bus=BusSettings(site=site), mode="lockstep", max_rtf=st.max_rtf, max_sim_s=st.max_sim_s,
            wait_for_agents=True, wait_for_agents_s=60.0))
        orders_sub = observer.subscribe(observer.keys.all_states("order"), OrderState, mode="latest")
        clock_sub = observer.subscribe(observer.keys.clock(), mode="latest")
        events: list[AgentEvent] = []
        events_sub = observer.subscribe_raw(observer.keys.all_events())

        async def collect_events() -> None:
            while True:
                raw = await events_sub.next_raw()
                with contextlib.suppress(ValueError):
                    ev = AgentEvent.model_validate_json(raw.payload)
                    events.append(ev)

        async def until_orders_end() -> None:
            async for r in orders_sub:
                orders[r.v.order_id] = r.v
                if len(orders) == len(scenario.orders) and all(o.status in ("done", "failed")
                                                               for o in orders.values()):
                    return

        clear_m = RobotParams.from_scenario(scenario).dock_clear_m

        def due(f: Fault, t_s: float) -> bool:
            if t_s < f.at_sim_s:
                return False
            if not (f.on_dock or f.off_dock or f.carrying):
                return True
            p = sim.postures().get(f.target.removeprefix("robot-"))
            on_dock = p is not None and abs(p.v_mps) < 0.05 and any(
                math.hypot(p.x_m - x, p.y_m - y) < sim.dock_radius_m for x, y in docks.values())
            if f.on_dock:
                return on_dock
            # Off the docks as the robots see it: a body within ``dock_clear_m`` of a dock keeps it busy, and a
            # dead one there blocks it for good (an order that needs it fails: a separate test).
            off = p is not None and not any(
                math.hypot(p.x_m - x, p.y_m - y) < clear_m for x, y in docks.values())
            return off and (not f.carrying or (p is not None and p.carrying))

        appliers: set[asyncio.Task[None]] = set()

        async def inject(tg: asyncio.TaskGroup) -> None:
            pending = sorted(faults, key=lambda f: f.at_sim_s)
            async for r in clock_sub:
                while pending and due(pending[0], r.v.t_s):
                    f = pending.pop(0)
                    rec = FaultRecord(fault=f, applied_sim_s=r.v.t_s, applied_wall_s=time.perf_counter())
                    records.append(rec)
                    appliers.add(tg.create_task(cell.apply(f, tg, rec)))
                if not pending:
                    return

        async with asyncio.TaskGroup() as tg:
            cell.slots["blackboard"].start(tg)
            await observer.wait_alive([observer.keys.alive("blackboard", "bb")], timeout_s=10)
            for name, slot in cell.slots.items():
                if name != "blackboard":
                    slot.start(tg)
            plant_task = tg.create_task(node.run())
            waiter = tg.create_task(until_orders_end())
            injector = tg.create_task(inject(tg))
            collector = tg.create_task(collect_events())
            done, _ = await asyncio.wait({plant_task, waiter}, return_when=asyncio.FIRST_COMPLETED)
            timed_out = waiter not in done
            injector.cancel()
            if not timed_out and st.linger_s > 0:
                until = sim.time_s + st.linger_s
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(120.0):  # wall bound: the plant may stop at max_sim_s meanwhile
                        async for tick in clock_sub:
                            if tick.v.t_s >= until or plant_task.done():
                                break
            plant_task.cancel()
            waiter.cancel()
            collector.cancel()
            for applier in appliers:  # a restart still waiting out its down time must not start the agent again
                applier.cancel()
            if cell.slots["blackboard"].task is None:  # the blackboard is down: bring it back to read it out
                cell.slots["blackboard"].start(tg)
                await observer.wait_alive([observer.keys.alive("blackboard", "bb")], timeout_s=10)
            bb = Blackboard(observer)
            tasks = {k.rsplit("/", 1)[-1]: v.v for k, v in (await bb.get_many(observer.keys.all_tasks())).items()}
            for r in (await bb.get_many(observer.keys.all_states("order"))).values():
                orders[r.v.order_id] = r.v
            for slot in cell.slots.values():
                await slot.kill()
    finally:
        await observer.close()
        await plant_bus.close()
    return InProcessResult(scenario=scenario, orders=orders, tasks=tasks, min_separation_m=sim.min_m,
                           min_separation_pair=sim.pair, contacts=sim.contacts, sim_s=float(sim.time_s),
                           wall_s=time.perf_counter() - t_wall, timed_out=timed_out, failed_agents=cell.failed,
                           faults=records, final_postures=dict(sim.postures()), dock_crowd=dict(sim.dock_crowd),
                           events=events)


class _Done(Exception):
    """Ends an agent's task group when its ``run`` returned."""
