"""The plant node's lock-step wait (plant/node.py on bus.periodic.poll_until) on the memory bus: a command
wakes the tick at once, a silent robot is dropped after ``lockstep_timeout_s`` and reported, a hold or a plant cut off
the bus stops the clock."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

from bus.memory import MemoryNetwork
from bus.messages import EVENT_ADAPTER, AgentEvent, RobotCmd, RobotDropped
from bus.session import BusSettings
from fabcore.scenario import Scenario, load_scenario
from plant.kinematic import KinematicSim
from plant.node import CUT_OFF_PROBE_S, GATE_POLL_S, PROBE_ASKS, PROBE_TIMEOUT_S, PlantNode, PlantNodeSettings

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 0.3
TICKS = 20


def scenario() -> Scenario:
    scen = load_scenario(ROOT / "scenarios" / "paper.toml")
    return scen.model_copy(update={"plant": scen.plant.model_copy(update={"lockstep_timeout_s": TIMEOUT_S})})


def test_commands_wake_the_tick_and_a_silent_robot_is_dropped() -> None:
    scen = scenario()

    async def go() -> tuple[float, float, RobotDropped]:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus, net.bus(scen.site) as bus:
            k = bus.keys
            node = PlantNode(plant_bus, KinematicSim(scen), scen, settings=PlantNodeSettings(
                bus=BusSettings(site=scen.site), max_rtf=None))
            bus.declare_token(k.alive("robot", "R1"))  # a robot has one (a plant seeing no other agent holds)
            postures = bus.subscribe(k.posture("R1"), mode="latest")
            events = bus.subscribe_raw(k.events("plant"))
            async with asyncio.TaskGroup() as tg:
                plant = tg.create_task(node.run())
                p = (await postures.next(5)).v
                join = RobotCmd(robot_id="R1", k=p.k, v_mps=0.0, omega_radps=0.0, active=True)
                bus.put(k.cmd("R1"), join, block=True)
                t0 = time.monotonic()
                for _ in range(TICKS):  # from now on every tick waits for R1, and R1 answers each at once
                    p = (await postures.next(5)).v
                    bus.put(k.cmd("R1"), RobotCmd(robot_id="R1", k=p.k, v_mps=0.1, omega_radps=0.0, active=True),
                            block=True)
                answered_s = time.monotonic() - t0
                t_silent = time.monotonic()  # R1 goes silent
                raw = await events.next_raw()
                dropped_after_s = time.monotonic() - t_silent
                plant.cancel()
        ev = EVENT_ADAPTER.validate_json(raw.payload)
        assert isinstance(ev, RobotDropped)
        return answered_s, dropped_after_s, ev

    answered_s, dropped_after_s, ev = asyncio.run(go())
    # Woken by each command, not by the poll: TICKS ticks at one poll interval each would take TICKS * 50 ms.
    assert answered_s < 0.8 * TICKS * GATE_POLL_S, answered_s
    assert ev.robot_id == "R1" and f"within {TIMEOUT_S} s" in ev.reason
    assert TIMEOUT_S * 0.9 <= dropped_after_s < TIMEOUT_S + 1.0, dropped_after_s


def test_a_hold_stops_simulated_time_until_it_is_released() -> None:
    """An agent negotiating holds the clock (a ``hold/`` liveliness token): no tick while it is alive, so a
    negotiation takes no simulated time however long it takes on the machine."""
    scen = scenario()

    async def go() -> tuple[int, int, int]:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus, net.bus(scen.site) as bus:
            k = bus.keys
            node = PlantNode(plant_bus, KinematicSim(scen), scen, settings=PlantNodeSettings(
                bus=BusSettings(site=scen.site), max_rtf=None))
            bus.declare_token(k.alive("order", "O1"))  # the plant sees another agent: it is not cut off
            async with asyncio.TaskGroup() as tg:
                plant = tg.create_task(node.run())
                while node.k < 5:  # running freely: nobody drives
                    await asyncio.sleep(0.01)
                token = bus.declare_token(k.hold("order", "O1", "auction-robot"))
                await asyncio.sleep(0.1)
                k_held = node.k
                await asyncio.sleep(0.3)
                k_after_wait = node.k
                token.undeclare()
                await asyncio.sleep(0.2)
                k_released = node.k
                plant.cancel()
        return k_held, k_after_wait, k_released

    k_held, k_after_wait, k_released = asyncio.run(go())
    assert k_after_wait == k_held, (k_held, k_after_wait)
    assert k_released > k_held + 5, (k_held, k_released)


def test_a_plant_cut_off_the_bus_holds_the_clock_even_when_nobody_drives() -> None:
    """Nobody drives, so the clock runs freely; the plant's own bus is cut off (a paused router): it sees no other
    agent, holds the clock within a probe, and goes on — reporting the hold — once it sees the cell again. A robot
    cut off instead (the plant still sees others) does not stop the clock."""
    scen = scenario()

    async def go() -> tuple[int, int, int, int, AgentEvent]:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus, net.bus(scen.site) as bus, net.bus(scen.site) as robot_bus:
            k = bus.keys
            node = PlantNode(plant_bus, KinematicSim(scen), scen, settings=PlantNodeSettings(
                bus=BusSettings(site=scen.site), max_rtf=50.0))
            bus.declare_token(k.alive("order", "O1"))
            robot_bus.declare_token(k.alive("robot", "R1"))
            events = bus.subscribe_raw(k.events("plant"))
            async with asyncio.TaskGroup() as tg:
                plant = tg.create_task(node.run())
                while node.k < 5:
                    await asyncio.sleep(0.01)
                robot_bus.disconnect()  # a robot cut off: the plant sees O1 still, the clock runs on
                k0 = node.k
                await asyncio.sleep(CUT_OFF_PROBE_S + PROBE_TIMEOUT_S + 0.2)
                k_robot_cut = node.k
                plant_bus.disconnect()
                await asyncio.sleep(CUT_OFF_PROBE_S + PROBE_TIMEOUT_S + 0.2)  # noticed within one probe
                k_held = node.k
                await asyncio.sleep(1.0)
                k_after = node.k
                plant_bus.reconnect()
                async with asyncio.timeout(5):
                    raw = await events.next_raw()
                plant.cancel()
        ev = AgentEvent.model_validate_json(raw.payload)
        return k0, k_robot_cut, k_held, k_after, ev

    k0, k_robot_cut, k_held, k_after, ev = asyncio.run(go())
    assert k_robot_cut > k0 + 5, (k0, k_robot_cut)
    assert k_after == k_held, (k_held, k_after)
    assert ev.what == "plant_cut_off" and ev.detail["held_wall_s"] >= 1.0, ev


def test_a_prompt_liveliness_answer_without_the_others_is_asked_again() -> None:
    """A liveliness query through a router can finish promptly with part of the tokens, at times only the plant's
    own: such an answer is asked again (``PROBE_ASKS`` in all) before the plant holds the clock as cut off. Three
    prompt answers without another agent are a cut-off."""
    scen = scenario()

    async def go(short_answers: int) -> tuple[bool, int]:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus, net.bus(scen.site) as bus:
            node = _hold_test_node(scen, plant_bus)
            own = plant_bus.keys.alive("plant", node.settings.plant_id)
            plant_bus.declare_token(own)
            bus.declare_token(bus.keys.alive("robot", "R1"))
            asks = [0]
            real = plant_bus.alive

            async def alive(selector: str, *, timeout_s: float = 1.0) -> set[str]:
                asks[0] += 1
                return {own} if asks[0] <= short_answers else await real(selector, timeout_s=timeout_s)

            plant_bus.alive = alive  # type: ignore[method-assign]
            return await node._sees_cell(), asks[0]

    assert asyncio.run(go(0)) == (True, 1)
    assert asyncio.run(go(PROBE_ASKS - 1)) == (True, PROBE_ASKS)
    assert asyncio.run(go(PROBE_ASKS)) == (False, PROBE_ASKS)


def _hold_test_node(scen: Scenario, plant_bus: object) -> PlantNode:
    return PlantNode(plant_bus, KinematicSim(scen), scen,  # type: ignore[arg-type]
                     settings=PlantNodeSettings(bus=BusSettings(site=scen.site), max_rtf=None))


def test_a_command_naming_a_hold_is_not_stepped_before_that_hold_is_seen() -> None:
    """A leg's last command names the bridge its robot declared before it (``RobotCmd.after_hold``): a declaration
    and a command can reach the plant in either order, and the tick must not be stepped in between. Here the
    command comes first and the hold later; the tick waits for the hold, then for its release."""
    scen = scenario()

    async def go() -> tuple[int, int, int, int]:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus, net.bus(scen.site) as bus:
            k = bus.keys
            node = _hold_test_node(scen, plant_bus)
            bus.declare_token(k.alive("robot", "R1"))
            postures = bus.subscribe(k.posture("R1"), mode="latest")
            async with asyncio.TaskGroup() as tg:
                plant = tg.create_task(node.run())
                p = (await postures.next(5)).v
                bus.put(k.cmd("R1"), RobotCmd(robot_id="R1", k=p.k, v_mps=0.0, omega_radps=0.0), block=True)
                p = (await postures.next(5)).v  # in the wait set: each tick waits for R1
                bridge = k.hold("robot", "R1", "bridge-7")
                bus.put(k.cmd("R1"), RobotCmd(robot_id="R1", k=p.k, v_mps=0.0, omega_radps=0.0, after_hold=bridge),
                        block=True)
                bus.put(k.cmd("R1"), RobotCmd(robot_id="R1", k=p.k, v_mps=0.0, omega_radps=0.0, active=False,
                                              after_hold=bridge), block=True)
                await asyncio.sleep(0.3)
                k_before_hold = node.k
                token = bus.declare_token(bridge)
                await asyncio.sleep(0.3)
                k_held = node.k
                token.undeclare()
                await asyncio.sleep(0.3)
                k_released = node.k
                plant.cancel()
        return p.k, k_before_hold, k_held, k_released

    k_cmd, k_before_hold, k_held, k_released = asyncio.run(go())
    assert k_before_hold == k_cmd and k_held == k_cmd, (k_cmd, k_before_hold, k_held)
    assert k_released > k_cmd + 5, (k_cmd, k_released)


def test_a_pallet_hold_loads_the_pallet_in_the_next_step_without_its_command() -> None:
    """A robot loading declares ``hold/robot/<id>/attach-<n>`` (``Keys.pallet_hold``) before its attach command:
    the plant has the action from the hold, so it loads in the next step even if the command is late (or lost)."""
    scen = scenario()

    async def go() -> tuple[bool, bool]:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus, net.bus(scen.site) as bus:
            k = bus.keys
            sim = KinematicSim(scen)
            node = PlantNode(plant_bus, sim, scen, settings=PlantNodeSettings(bus=BusSettings(site=scen.site),
                                                                              max_rtf=None))
            bus.declare_token(k.alive("robot", "R1"))
            async with asyncio.TaskGroup() as tg:
                plant = tg.create_task(node.run())
                while node.k < 3:
                    await asyncio.sleep(0.01)
                token = bus.declare_token(k.pallet_hold("R1", "attach", 0))
                await asyncio.sleep(0.2)
                before = sim.carrying("R1")  # held: no step yet
                token.undeclare()
                k0 = node.k
                while node.k < k0 + 2:
                    await asyncio.sleep(0.01)
                after = sim.carrying("R1")
                plant.cancel()
        return before, after

    before, after = asyncio.run(go())
    assert not before and after


def _join_with_a_late_command(*, leave_first: bool) -> tuple[int, int, int]:
    """A planning hold, then (``leave_first``: the last leg's leave for this very tick) a join hold declared and
    both let go, the join command only 0.12 s later: ``(k0, the tick meanwhile, the tick 0.1 s after it)``."""
    scen = scenario()

    async def go() -> tuple[int, int, int]:
        net = MemoryNetwork()
        async with net.bus(scen.site) as plant_bus, net.bus(scen.site) as bus:
            k = bus.keys
            node = _hold_test_node(scen, plant_bus)
            bus.declare_token(k.alive("robot", "R1"))
            async with asyncio.TaskGroup() as tg:
                plant = tg.create_task(node.run())
                while node.k < 3:
                    await asyncio.sleep(0.01)
                planning = bus.declare_token(k.hold("robot", "R1", "leg-1"))
                await asyncio.sleep(0.1)
                k0 = node.k
                if leave_first:
                    bus.put(k.cmd("R1"), RobotCmd(robot_id="R1", k=k0, v_mps=0.0, omega_radps=0.0, active=False),
                            block=True)
                    await asyncio.sleep(0.05)
                join = bus.declare_token(k.join_hold("R1", k0, 0))
                planning.undeclare()
                join.undeclare()
                await asyncio.sleep(0.12)  # the join command is late: the tick waits for it (within the 0.3-s timeout)
                k_waiting = node.k
                bus.put(k.cmd("R1"), RobotCmd(robot_id="R1", k=k0, v_mps=0.0, omega_radps=0.0), block=True)
                await asyncio.sleep(0.1)
                k_after = node.k
                plant.cancel()
        return k0, k_waiting, k_after

    return asyncio.run(go())


def test_a_join_hold_makes_the_plant_wait_for_a_join_command_that_comes_late() -> None:
    """A robot starting a leg declares ``hold/robot/<id>/join-<k>-<n>`` (``Keys.join_hold``) before it lets go of its
    planning hold: the plant waits for its commands from tick k on even if the join command is not in yet (nobody
    else drives, so without it the plant would run on without the robot)."""
    k0, k_waiting, k_after = _join_with_a_late_command(leave_first=False)
    assert k_waiting == k0, (k0, k_waiting)
    assert k_after == k0 + 1, (k0, k_after)  # its join answered tick k0; now it is waited for at k0 + 1


def test_a_join_hold_counts_after_the_last_leg_left_in_the_same_tick() -> None:
    """The leave of one leg and the join of the next are for the same tick when the clock was held in between
    (a parking leg ends, the next leg is planned at once): the leave must not make the plant ignore the join hold."""
    k0, k_waiting, _ = _join_with_a_late_command(leave_first=True)
    assert k_waiting == k0, (k0, k_waiting)
