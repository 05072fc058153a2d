"""``bus.streams.wait_alive``: a token the watch never reports is still found by the probe (zenoh can miss a
token that appeared while the watch was being declared); without a probe the wait times out naming it."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from bus.streams import wait_alive
from fabcore.errors import BusTimeout


class SilentWatch:
    """A watch that reports nothing (the missed token)."""

    def __init__(self) -> None:
        self.closed = False

    def __aiter__(self) -> Any:
        return self

    async def __anext__(self) -> tuple[str, bool]:
        await asyncio.Event().wait()
        raise AssertionError("unreachable")

    def close(self) -> None:
        self.closed = True


def test_the_probe_finds_a_token_the_watch_missed() -> None:
    asked: list[int] = []

    async def probe() -> set[str]:
        asked.append(1)
        return {"fab/t/alive/blackboard/bb", "fab/t/alive/robot/R9"}

    watch = SilentWatch()
    asyncio.run(wait_alive(watch, ["fab/t/alive/blackboard/bb"], timeout_s=5.0, probe=probe, probe_every_s=0.05))
    assert asked and watch.closed


def test_without_a_probe_a_missed_token_times_out_by_name() -> None:
    watch = SilentWatch()
    with pytest.raises(BusTimeout, match="alive/blackboard/bb"):
        asyncio.run(wait_alive(watch, ["fab/t/alive/blackboard/bb"], timeout_s=0.2))
    assert watch.closed
