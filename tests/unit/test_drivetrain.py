"""Drivetrains (agents/robot/drivetrain.py): the kinematic bodies, the in-process lock-step floor, and the bus side
against the plant node on the memory bus."""

from __future__ import annotations

import asyncio
import itertools
import math
from pathlib import Path

import numpy as np

from agents.robot.drivetrain import BusDrivetrain, KinematicBodies, SimFloor
from agents.robot.navigation.unicycle import UnicycleModel
from bus.memory import MemoryNetwork
from bus.session import BusSettings
from fabcore.scenario import load_scenario
from plant.kinematic import KinematicSim
from plant.node import PlantNode, PlantNodeSettings

ROOT = Path(__file__).resolve().parents[2]


def test_kinematic_bodies_use_the_model_step() -> None:
    m = UnicycleModel()
    bodies = KinematicBodies(m, {"R1": (1.0, 1.0, 0.2)})
    bodies.set_command("R1", 0.4, 0.5)
    bodies.advance(0.1)
    expected = m.step_np(np.array([1.0, 1.0, 0.2, 0.0, 0.0]), np.array([0.4, 0.5]), 0.0, 0.1)
    s = bodies.state("R1")
    assert (s.x_m, s.y_m) == (expected[0], expected[1])
    assert abs(s.yaw_rad - expected[2]) < 1e-12
    assert (s.v_mps, s.omega_radps) == (0.4, 0.5)


def test_floor_waits_for_every_joined_robot_and_not_for_those_that_left() -> None:
    bodies = KinematicBodies(UnicycleModel(), {"R1": (0.0, 0.0, 0.0), "R2": (0.0, 1.0, 0.0)})
    floor = SimFloor(bodies, ["R1", "R2"], period_s=0.1)
    d1, d2 = floor.drivetrain("R1"), floor.drivetrain("R2")

    async def go() -> list[int]:
        ticks: list[int] = []
        floor.add_listener(lambda k, t, ps: ticks.append(k))
        run = asyncio.create_task(floor.run(stop=lambda: len(ticks) > 6, max_ticks=50, wait_for=["R1", "R2"]))
        for k in range(3):  # both drive three ticks
            p1, p2 = await d1.next_posture(), await d2.next_posture()
            assert p1.k == p2.k == k
            d1.command(k, 0.5, 0.0)
            await asyncio.sleep(0.01)
            assert floor.k == k, "the floor advanced before R2 answered"
            d2.command(k, 0.0, 0.0)
        p1 = await d1.next_posture()
        d1.leave(p1.k, pallet="attach")
        p2 = await d2.next_posture()
        d2.leave(p2.k)
        await run  # nobody holds the clock any more
        return ticks

    ticks = asyncio.run(go())
    assert ticks[:4] == [0, 1, 2, 3]
    assert abs(floor.posture("R1").x_m - 3 * 0.05) < 1e-9  # three ticks at 0.5 m/s, then standing still
    assert floor.posture("R1").carrying and not floor.posture("R2").carrying
    assert d1.odometer_m > 0.14


def test_bus_drivetrain_drives_the_plant_node_in_lockstep() -> None:
    """Once the robot has caught up with the free-running clock, every tick waits for its command: postures
    come one tick apart, each 0.2 m/s x 0.1 s further."""
    scen = load_scenario(ROOT / "scenarios" / "paper.toml")

    async def go() -> list[tuple[int, float, float]]:
        net = MemoryNetwork()
        seen: list[tuple[int, float, float]] = []
        async with net.bus(scen.site) as plant_bus, net.bus(scen.site) as robot_bus:
            node = PlantNode(plant_bus, KinematicSim(scen), scen, settings=PlantNodeSettings(
                bus=BusSettings(site=scen.site), max_rtf=None, max_sim_s=30.0))
            dt = BusDrivetrain(robot_bus, "R1")
            robot_bus.declare_token(robot_bus.keys.alive("robot", "R1"))  # a plant seeing no other agent holds
            pump, plant = asyncio.create_task(dt.run()), asyncio.create_task(node.run())
            p = await dt.next_posture()
            dt.command(p.k, 0.0, 0.0)  # join
            for _ in range(30):
                p = await dt.next_posture()
                seen.append((p.k, p.x_m, p.y_m))
                dt.command(p.k, 0.2, 0.0)
            pump.cancel()
            plant.cancel()
            await asyncio.gather(pump, plant, return_exceptions=True)
        return seen

    seen = asyncio.run(go())
    tail = seen[-15:]
    assert [k for k, _, _ in tail] == list(range(tail[0][0], tail[0][0] + 15))
    steps = [math.hypot(b[1] - a[1], b[2] - a[2]) for a, b in itertools.pairwise(tail)]
    assert max(abs(s - 0.02) for s in steps) < 1e-9
