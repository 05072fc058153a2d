"""A restarted plant resumes the run from the blackboard (plant/node.py ``PlantNode.resume``): the robots'
stored postures give the tick, the simulated time, where each robot stands and what it carries."""

from __future__ import annotations

import asyncio
import itertools
from pathlib import Path

from blackboard.client import Blackboard
from blackboard.memory import memory_blackboard
from bus.memory import MemoryNetwork
from bus.messages import Posture
from bus.session import BusSettings
from fabcore.scenario import Scenario, load_scenario
from plant.kinematic import KinematicSim
from plant.node import PlantNode, PlantNodeSettings

ROOT = Path(__file__).resolve().parents[2]


def scenario() -> Scenario:
    return load_scenario(ROOT / "scenarios" / "paper.toml")


def node(bus: object, scen: Scenario) -> PlantNode:
    return PlantNode(bus, KinematicSim(scen), scen,  # type: ignore[arg-type]
                     settings=PlantNodeSettings(bus=BusSettings(site=scen.site), max_rtf=None))


def test_a_plant_started_on_a_blackboard_with_this_runs_postures_goes_on_from_them() -> None:
    scen = scenario()

    async def go() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, scen.site), net.bus(scen.site) as bus, net.bus(scen.site) as plant_bus:
            k = bus.keys
            bb = Blackboard(bus)
            await bb.put_acked(k.posture("R1"), Posture(robot_id="R1", k=731, t_s=73.1, x_m=4.2, y_m=2.2,
                                                        yaw_rad=1.0, v_mps=0.4, omega_radps=0.0, carrying=True))
            await bb.put_acked(k.posture("R2"), Posture(robot_id="R2", k=730, t_s=73.0, x_m=2.0, y_m=1.0,
                                                        yaw_rad=0.0, v_mps=0.0, omega_radps=0.0))
            events = bus.subscribe_raw(k.events("plant"))
            n = node(plant_bus, scen)
            assert await n.resume(wait_s=2.0)
            assert n.k == 731 and n.sim.time_s == 73.1
            p1, p2 = n.sim.postures()["R1"], n.sim.postures()["R2"]
            assert (p1.x_m, p1.y_m, p1.yaw_rad, p1.carrying) == (4.2, 2.2, 1.0, True) and p1.v_mps == 0.4
            assert (p2.x_m, p2.y_m, p2.carrying) == (2.0, 1.0, False)
            # R1 was moving: the next tick waits for its command; R2 stood: not waited for.
            assert n.gate.participants == {"R1"} and n.gate.ready()
            raw = await asyncio.wait_for(events.next_raw(), 2.0)
            assert b"plant_resumed" in raw.payload and b"731" in raw.payload

    asyncio.run(go())


def test_a_fresh_blackboard_or_none_is_a_fresh_start() -> None:
    scen = scenario()

    async def go() -> None:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus:
            n = node(plant_bus, scen)
            assert not await n.resume(wait_s=0.5)  # no blackboard at all
            assert n.k == 0 and n.sim.time_s == 0.0
        async with memory_blackboard(net, scen.site), net.bus(scen.site) as plant_bus:
            n = node(plant_bus, scen)
            assert not await n.resume(wait_s=2.0)  # a blackboard without postures
            start = scen.robots[0].start
            p = n.sim.postures()[scen.robots[0].id]
            assert (p.x_m, p.y_m) == (start.x_m, start.y_m) and n.k == 0

    asyncio.run(go())


def test_a_dropped_robot_is_braked_within_its_limits() -> None:
    """A robot that stops answering (a paused process) is stopped by the plant at its a_x limit, not at once."""
    scen = scenario()

    async def go() -> list[float]:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus:
            n = node(plant_bus, scen)
            n.sim.set_command("R1", 0.5, 0.0)
            n.sim.step_for(0.5)
            speeds = [n.sim.postures()["R1"].v_mps]
            n._drop("R1", "paused")
            for _ in range(15):
                n._step()
                speeds.append(n.sim.postures()["R1"].v_mps)
            return speeds

    speeds = asyncio.run(go())
    lim = scen.robot("R1").limits
    step = lim.a_x_max_mps2 * scen.plant.control_period_s
    assert speeds[0] == 0.5 and speeds[-1] == 0.0, speeds
    assert all(a - b <= step + 1e-9 and b >= 0.0 for a, b in itertools.pairwise(speeds)), speeds
