"""blackboard/scenario.py: the one scenario loader of the agents and the plant, on the memory bus."""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from pathlib import Path
from typing import Any

import pytest

from blackboard.client import Blackboard
from blackboard.memory import memory_blackboard
from blackboard.scenario import load_scenario_for_process
from bus.memory import MemoryNetwork
from fabcore.errors import ScenarioError
from fabcore.scenario import load_scenario
from tests.conftest import REPO

PAPER = REPO / "scenarios" / "paper.toml"


def run(coro: Coroutine[Any, Any, None]) -> None:
    async def bounded() -> None:
        async with asyncio.timeout(30):
            await coro

    asyncio.run(bounded())


def test_a_loaded_scenario_is_used_as_it_is_and_a_file_is_read() -> None:
    scen = load_scenario(PAPER)

    async def main() -> None:
        async with MemoryNetwork().bus(scen.site) as bus:  # no blackboard needed
            assert await load_scenario_for_process(bus, scen, timeout_s=0.1) is scen
            assert await load_scenario_for_process(bus, PAPER, timeout_s=0.1) == scen

    run(main())


def test_an_invalid_file_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 3\n")

    async def main() -> None:
        async with MemoryNetwork().bus("demo") as bus:
            with pytest.raises(ScenarioError, match=r"bad\.toml"):
                await load_scenario_for_process(bus, bad, timeout_s=0.1)

    run(main())


def test_from_the_blackboard_waiting_for_it_to_be_stored() -> None:
    scen = load_scenario(PAPER)

    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, scen.site), net.bus(scen.site) as writer, net.bus(scen.site) as bus:
            async def store_later() -> None:
                await asyncio.sleep(0.15)  # the launcher stores it a moment after the process started
                await Blackboard(writer).put_acked(writer.keys.scenario(), scen)

            async with asyncio.TaskGroup() as tg:
                tg.create_task(store_later())
                got = await load_scenario_for_process(bus, None, timeout_s=5.0, interval_s=0.02)
            assert got == scen

    run(main())


def test_none_on_the_blackboard_names_the_key() -> None:
    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "demo"), net.bus("demo") as bus:
            with pytest.raises(ScenarioError, match=r"at fab/demo/scenario within 0\.1 s: the blackboard holds none"):
                await load_scenario_for_process(bus, None, timeout_s=0.1, interval_s=0.02)

    run(main())



def test_no_blackboard_at_all_is_waited_for_and_then_named() -> None:
    scen = load_scenario(PAPER)

    async def main() -> None:
        net = MemoryNetwork()
        async with net.bus("demo") as bus:
            with pytest.raises(ScenarioError, match=r"fab/demo/scenario within 0\.1 s: no blackboard answered"):
                await load_scenario_for_process(bus, None, timeout_s=0.1, interval_s=0.02)
        async with net.bus(scen.site) as writer, net.bus(scen.site) as bus:
            async def start_blackboard_later() -> None:  # the process came up before the blackboard
                await asyncio.sleep(0.15)
                async with memory_blackboard(net, scen.site):
                    await Blackboard(writer).put_acked(writer.keys.scenario(), scen)
                    await asyncio.sleep(1.0)

            async with asyncio.TaskGroup() as tg:
                bb = tg.create_task(start_blackboard_later())
                assert await load_scenario_for_process(bus, None, timeout_s=5.0, interval_s=0.02) == scen
                bb.cancel()

    run(main())
