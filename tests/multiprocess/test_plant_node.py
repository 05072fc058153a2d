"""The plant as a real process: a scripted client drives a robot through zenoh, lock-step."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import pytest

from blackboard.client import Blackboard
from bus.bridge import Bus
from bus.messages import EVENT_ADAPTER, Posture, RobotCmd, RobotDropped
from fabcore.scenario import load_scenario
from tests.conftest import REPO, Cell, run

pytestmark = pytest.mark.multiprocess


def paper_with(tmp: Path, **plant: float) -> Path:
    text = (REPO / "scenarios" / "paper.toml").read_text()
    text += "\n[plant]\n" + "".join(f"{k} = {v}\n" for k, v in plant.items())
    p = tmp / "paper.toml"
    p.write_text(text)
    return p


def start_plant(cell: Cell, **plant: float) -> None:
    """The plant as a real process on the cell's router, free-running lock-step, with [plant] overrides."""
    scen = paper_with(cell.tmp, **plant)
    cell.spawn("plant", "plant", "--connect", cell.endpoint, "--site", cell.site, "--scenario", str(scen),
               "--max-rtf", "0")


def test_scripted_client_drives_a_robot_lockstep_and_reads_postures(cell: Cell) -> None:
    start_plant(cell, lockstep_timeout_s=30.0)

    async def main() -> None:
        async with Bus.open(cell.settings()) as bus:
            k = bus.keys
            await cell.wait_alive(bus, ("plant", "plant"))
            postures = bus.subscribe(k.all_robots("posture"), mode="fifo")
            clock = bus.subscribe(k.clock(), mode="latest")
            bus.declare_token(k.alive("robot", "R1"))
            c = (await clock.next(10)).v
            k0 = c.k
            start = None
            last: Posture | None = None
            # Drive R1 forward with a slight turn for 60 ticks, one command per tick.
            for i in range(60):
                while True:
                    p = (await postures.next(10)).v
                    if p.robot_id == "R1" and p.k >= k0 + i:
                        break
                if start is None:
                    start = p
                last = p
                bus.put(k.cmd("R1"), RobotCmd(robot_id="R1", k=p.k, v_mps=0.3, omega_radps=0.2, active=True),
                        block=True)
            assert start is not None and last is not None
            assert last.k == start.k + 59, "lock-step must advance exactly one tick per command"
            # The plant must wait for us: no new tick while we stay silent.
            await asyncio.sleep(0.5)
            assert (await clock.next(5)).v.k <= last.k + 1
            dist = math.hypot(last.x_m - start.x_m, last.y_m - start.y_m)
            assert 1.2 < dist < 1.8, dist  # ~0.3 m/s for 5.9 s, minus the acceleration ramp
            assert last.yaw_rad - start.yaw_rad == pytest.approx(0.2 * 5.9, abs=0.25)
            assert abs(last.v_mps - 0.3) < 0.02

    run(main(), 120)


def test_silent_robot_is_dropped_and_reported(cell: Cell) -> None:
    start_plant(cell, lockstep_timeout_s=0.5)

    async def main() -> None:
        async with Bus.open(cell.settings()) as bus:
            k = bus.keys
            await cell.wait_alive(bus, ("plant", "plant"))
            events = bus.subscribe_raw(k.events("plant"))
            clock = bus.subscribe(k.clock(), mode="latest")
            dropped: RobotDropped | None = None
            others: list[str] = []

            async def next_dropped() -> RobotDropped:
                # The plant's other events may come first: a probe answered late on a loaded machine makes it
                # report a short cut-off (`plant_cut_off`) — CI saw one at tick 2.
                while True:
                    ev = EVENT_ADAPTER.validate_json((await events.next_raw()).payload)
                    if isinstance(ev, RobotDropped):
                        return ev
                    others.append(repr(ev))

            for _ in range(5):  # the events subscription may take a moment to reach the plant: retry the join
                c = (await clock.next(10)).v
                bus.put(k.cmd("R2"), RobotCmd(robot_id="R2", k=c.k, v_mps=0.1, omega_radps=0.0, active=True),
                        block=True)
                try:
                    async with asyncio.timeout(4):
                        dropped = await next_dropped()
                    break
                except TimeoutError:
                    continue
            assert dropped is not None, f"the silent robot was never reported as dropped; other events: {others}"
            assert dropped.robot_id == "R2"
            c2 = (await clock.next(5)).v
            await asyncio.sleep(0.3)
            c3 = (await clock.next(5)).v
            assert c3.k > c2.k, "after dropping the silent robot the clock runs again"

    run(main(), 120)


def test_without_scenario_the_plant_reads_it_from_the_blackboard(cell_bb: Cell) -> None:
    """The one scenario loader (blackboard/scenario.py) in a real process: stored after the plant started."""
    scen = load_scenario(paper_with(cell_bb.tmp, lockstep_timeout_s=30.0))
    cell_bb.spawn("plant", "plant", "--connect", cell_bb.endpoint, "--site", cell_bb.site, "--max-rtf", "0")

    async def main() -> None:
        async with Bus.open(cell_bb.settings()) as bus:
            k = bus.keys
            clock = bus.subscribe(k.clock(), mode="latest")
            await asyncio.sleep(0.5)  # the plant is polling the blackboard for a scenario by now
            await Blackboard(bus).put_acked(k.scenario(), scen)
            await cell_bb.wait_alive(bus, ("plant", "plant"))
            assert (await clock.next(20)).v.mode == "lockstep"

    run(main(), 60)


def test_invalid_scenario_exits_2_naming_the_field(tmp_path: Path) -> None:
    import subprocess
    import sys

    bad = tmp_path / "bad.toml"
    bad.write_text((REPO / "scenarios" / "paper.toml").read_text().replace("delta_m = 0.4", "delta_m = 0.2"))
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "plant", "--scenario", str(bad)],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 2
    assert str(bad) in out.stderr and "delta_m" in out.stderr
