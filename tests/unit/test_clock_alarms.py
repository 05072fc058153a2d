"""Simulated sleeps as alarms (agents.base.SimClock, bus.keys.alarm) and holds let go without a gap, on the memory
bus with a bare lock-step plant: the clock stops at a sleep's due tick until the sleeper woke, whatever the
machine's pace; a hold handed to the next one in the same step is never seen to lapse."""

from __future__ import annotations

import asyncio
from pathlib import Path

from agents.base import Hold, SimClock
from bus.keys import alarm_due_s, alarm_due_us
from bus.memory import MemoryNetwork
from bus.session import BusSettings
from fabcore.scenario import load_scenario
from plant.kinematic import KinematicSim
from plant.node import PlantNode, PlantNodeSettings

ROOT = Path(__file__).resolve().parents[2]


def test_an_alarm_key_carries_its_due_time_to_the_microsecond() -> None:
    from bus.keys import Keys
    k = Keys("demo")
    key = k.alarm("machine", "M1", alarm_due_us(12.3), 7)
    assert alarm_due_s(key) == 12.3
    assert alarm_due_us(0.1 + 0.2) == 300_000  # a float sum is not pushed to the next microsecond
    assert alarm_due_s(k.hold("order", "O1", "part0-3")) is None  # an ordinary hold is no alarm


def test_a_sleep_is_an_alarm_for_its_due_time_and_wakes_at_the_first_tick_at_or_after_it() -> None:
    scen = load_scenario(ROOT / "scenarios" / "paper.toml")
    tick_s = scen.plant.control_period_s

    async def go() -> tuple[float, float, list[float], int]:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus, net.bus(scen.site) as bus:
            node = PlantNode(plant_bus, KinematicSim(scen), scen, settings=PlantNodeSettings(
                bus=BusSettings(site=scen.site), max_rtf=None))  # as fast as it can go: nobody drives
            bus.declare_token(bus.keys.alive("machine", "M1"))
            clock = SimClock(bus, kind="machine", agent_id="M1")
            async with asyncio.TaskGroup() as tg:
                plant = tg.create_task(node.run())
                ticking = tg.create_task(clock.run())
                await clock.wait_started()
                due_s = round(clock.now_s + 1.05, 6)
                sleeper = tg.create_task(clock.sleep_until(due_s))
                await asyncio.sleep(0)
                due_seen = list(node.alarms.values()) or [alarm_due_s(k) or -1.0 for k in
                                                            await bus.alive(bus.keys.all_holds())]
                await sleeper
                woke_at = clock.now_s
                await asyncio.sleep(0.05)
                left = len(node.alarms)
                plant.cancel()
                ticking.cancel()
        return due_s, woke_at, due_seen, left

    due_s, woke_at, due_seen, left = asyncio.run(go())
    assert due_seen == [due_s], due_seen  # the alarm's key says when it is due
    # The plant stopped at the first tick at or after the due time until the sleeper woke: it woke at that tick.
    assert due_s <= woke_at < due_s + tick_s, (due_s, woke_at)
    assert left == 0  # and let the alarm go once awake


def test_an_alarm_holds_the_plant_at_its_tick_while_the_sleeper_is_not_awake() -> None:
    """A token due at t: the plant steps up to t and no further while it is alive (the sleeper is slow to wake)."""
    scen = load_scenario(ROOT / "scenarios" / "paper.toml")

    async def go() -> tuple[float, float, float]:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus, net.bus(scen.site) as bus:
            k = bus.keys
            node = PlantNode(plant_bus, KinematicSim(scen), scen, settings=PlantNodeSettings(
                bus=BusSettings(site=scen.site), max_rtf=None))
            bus.declare_token(k.alive("order", "O1"))
            token = bus.declare_token(k.alarm("order", "O1", alarm_due_us(2.0), 1))
            async with asyncio.TaskGroup() as tg:
                plant = tg.create_task(node.run())
                while node.sim.time_s < 2.0 - 1e-9:
                    await asyncio.sleep(0.005)
                await asyncio.sleep(0.3)
                held_at = node.sim.time_s
                await asyncio.sleep(0.2)
                still_at = node.sim.time_s
                token.undeclare()
                await asyncio.sleep(0.2)
                after = node.sim.time_s
                plant.cancel()
        return held_at, still_at, after

    held_at, still_at, after = asyncio.run(go())
    assert 2.0 - 1e-9 <= held_at < 2.2 and still_at == held_at, (held_at, still_at)
    assert after > held_at + 1.0, (held_at, after)


def test_a_hold_let_go_for_the_next_one_in_the_same_step_never_lapses() -> None:
    """Release then acquire in one step (a write after a read): a watcher never sees the agent holding nothing."""

    async def go() -> list[tuple[str, bool]]:
        net = MemoryNetwork()
        async with net.bus("demo") as bus, net.bus("demo") as plant_bus:
            seen: list[tuple[str, bool]] = []
            watch = plant_bus.watch_alive(plant_bus.keys.all_holds())
            first, second = Hold(bus, "robot", "R1", "read"), Hold(bus, "robot", "R1", "record")
            first.acquire()
            await asyncio.sleep(0.05)
            first.release()
            second.acquire()
            await asyncio.sleep(0.05)
            second.release()
            await asyncio.sleep(0.05)
            while (h := watch.pop_nowait()) is not None:
                seen.append(h)
            return seen

    seen = asyncio.run(go())
    held = 0
    for i, (_, alive) in enumerate(seen):
        held += 1 if alive else -1
        assert held > 0 or i == len(seen) - 1, seen  # only the very last change leaves nothing held
    assert [alive for _, alive in seen] == [True, True, False, False], seen
