"""Turns (``AgentContext.turn``, ``Keys.turn_request``, the plant's ``Turn`` grants) on the memory bus with a bare
lock-step plant: the negotiations requested in one tick run one at a time, in key order whatever order the agents
asked in, only once nothing else holds the clock, and all within that one tick."""

from __future__ import annotations

import asyncio
from pathlib import Path

from agents.base import AgentContext, AgentSettings, SimClock
from blackboard.client import Blackboard
from bus.keys import Keys, is_turn
from bus.memory import MemoryBus, MemoryNetwork
from bus.session import BusSettings
from fabcore.scenario import Scenario, load_scenario
from plant.kinematic import KinematicSim
from plant.node import TURN_REGRANT_S, PlantNode, PlantNodeSettings

ROOT = Path(__file__).resolve().parents[2]


def _ctx(bus: MemoryBus, oid: str, scenario: Scenario) -> AgentContext:
    return AgentContext(settings=AgentSettings(kind="order", agent_id=oid, bus=BusSettings(site=scenario.site)),
                        bus=bus, bb=Blackboard(bus, writer=f"order-{oid}"), scenario=scenario,
                        clock=SimClock(bus, kind="order", agent_id=oid))


def test_a_turn_request_is_a_hold_with_a_readable_or_digested_name() -> None:
    k = Keys("demo")
    key = k.turn_request("order", "O1", "O1-p0-s0-move")
    assert key == "fab/demo/hold/order/O1/turn-O1-p0-s0-move" and is_turn(key)
    long = k.turn_request("order", "O1", "x" * 80)
    assert is_turn(long) and len(long.rsplit("/", 1)[1]) <= 64
    assert long == k.turn_request("order", "O1", "x" * 80)  # the same request gets the same key everywhere
    assert not is_turn(k.hold("order", "O1", "part0-3")) and not is_turn(k.alarm("order", "O1", 5, 1))


def test_the_turns_of_one_tick_run_one_at_a_time_in_key_order_after_the_other_holds() -> None:
    scen = load_scenario(ROOT / "scenarios" / "paper.toml")

    async def go() -> tuple[list[tuple[str, str, float]], float, float, float]:
        net = MemoryNetwork()
        log: list[tuple[str, str, float]] = []
        async with (net.bus(scen.site) as plant_bus, net.bus(scen.site) as b1, net.bus(scen.site) as b2,
                    net.bus(scen.site) as b3):
            node = PlantNode(plant_bus, KinematicSim(scen), scen, settings=PlantNodeSettings(
                bus=BusSettings(site=scen.site), max_rtf=None))
            ctxs = {oid: _ctx(b, oid, scen) for oid, b in (("O1", b1), ("O2", b2), ("O3", b3))}
            for oid, c in ctxs.items():
                c.bus.declare_token(c.bus.keys.alive("order", oid))
            async with asyncio.TaskGroup() as tg:
                plant = tg.create_task(node.run())
                clocks = [tg.create_task(c.clock.run()) for c in ctxs.values()]
                for c in ctxs.values():
                    await c.clock.wait_started()
                c1 = ctxs["O1"]
                other = c1.holder("work")  # something else of the tick still going on: no turn before it ends
                other.acquire()
                await asyncio.sleep(0.05)  # the plant has seen it (it runs as fast as it can until then)
                t0 = node.sim.time_s

                async def negotiate(oid: str, delay_s: float) -> None:
                    await asyncio.sleep(delay_s)
                    async with ctxs[oid].turn(f"{oid}-task"):
                        log.append((oid, "begin", node.sim.time_s))
                        await asyncio.sleep(0.03)  # while it runs, no other turn and no tick
                        log.append((oid, "end", node.sim.time_s))

                # Asked for in the order O3, O2, O1 (O1 last, well after the others).
                tasks = [tg.create_task(negotiate("O3", 0.0)), tg.create_task(negotiate("O2", 0.01)),
                         tg.create_task(negotiate("O1", 0.05))]
                await asyncio.sleep(0.2)
                before_release = len(log)
                other.release()
                for t in tasks:
                    await t
                during_s = node.sim.time_s
                await asyncio.sleep(0.2)
                after_s = node.sim.time_s
                plant.cancel()
                for c in clocks:
                    c.cancel()
        assert before_release == 0, log  # no grant while another hold was alive
        return log, t0, during_s, after_s

    log, t0, during_s, after_s = asyncio.run(go())
    assert [(oid, what) for oid, what, _ in log] == [
        ("O1", "begin"), ("O1", "end"), ("O2", "begin"), ("O2", "end"), ("O3", "begin"), ("O3", "end")], log
    assert {t for _, _, t in log} == {t0} and during_s == t0, (log, t0, during_s)  # one tick for all three
    assert after_s > t0 + 1.0  # and the clock runs on once they are done


def test_without_a_lockstep_plant_a_turn_runs_at_once() -> None:
    scen = load_scenario(ROOT / "scenarios" / "paper.toml")

    async def go() -> bool:
        net = MemoryNetwork()
        async with net.bus(scen.site) as bus:
            c = _ctx(bus, "O1", scen)  # no clock sample at all: not lock-step
            async with asyncio.timeout(1.0), c.turn("O1-task"):
                return any(h.startswith(f"{bus.keys.prefix}/hold/order/O1/negotiation-")
                           for h in await bus.alive(bus.keys.all_holds()))

    assert asyncio.run(go())


def test_the_same_request_again_right_after_its_turn_is_granted_at_once() -> None:
    """A robot retrying its plan asks with the same key again within one tick: granted at once, not after the
    plant's resend interval (before: every retry of a robot at a busy dock waited 0.5 s of wall time)."""
    scen = load_scenario(ROOT / "scenarios" / "paper.toml")

    async def go() -> tuple[list[float], int]:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus, net.bus(scen.site) as bus, net.bus(scen.site) as watcher:
            node = PlantNode(plant_bus, KinematicSim(scen), scen, settings=PlantNodeSettings(
                bus=BusSettings(site=scen.site), max_rtf=None))
            c = _ctx(bus, "O1", scen)
            bus.declare_token(bus.keys.alive("order", "O1"))
            grants = watcher.subscribe(watcher.keys.turn(), mode="fifo")
            async with asyncio.TaskGroup() as tg:
                plant = tg.create_task(node.run())
                clock = tg.create_task(c.clock.run())
                await c.clock.wait_started()
                took = []
                for _ in range(3):
                    t0 = asyncio.get_running_loop().time()
                    async with c.turn("O1-task"):
                        pass
                    took.append(asyncio.get_running_loop().time() - t0)
                await asyncio.sleep(0.05)
                n = 0
                while grants.pop_nowait() is not None:
                    n += 1
                plant.cancel()
                clock.cancel()
        return took, n

    took, n = asyncio.run(go())
    assert n == 3, n  # one grant per request, none sent again
    assert max(took) < TURN_REGRANT_S, took

