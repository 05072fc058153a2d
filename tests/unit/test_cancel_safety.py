"""Cancel-safe waits: a stop signal must never be lost (bus/runtime.py explains the rule)."""

from __future__ import annotations

import asyncio
import contextlib
import re

from tests.conftest import REPO

PACKAGES = ("agents", "blackboard", "bus", "deploy", "fabcore", "plant")


async def _wake_loop(ev: asyncio.Event, ticks: list[int]) -> None:
    """The plant's lock-step wait, reduced: wait for a wake-up or 50 ms, forever."""
    while True:
        ev.clear()
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(0.05):
                await ev.wait()
        ticks.append(1)


def test_a_cancel_that_arrives_with_the_wake_up_stops_the_waiting_loop() -> None:
    async def main() -> None:
        ev = asyncio.Event()
        ticks: list[int] = []
        task = asyncio.create_task(_wake_loop(ev, ticks))
        await asyncio.sleep(0.01)
        for _ in range(20):  # the wake-up and the stop in the same loop iteration, as a robot's drop and SIGTERM
            ev.set()
            task.cancel()
            done, _ = await asyncio.wait([task], timeout=1.0)
            assert task in done, "the cancellation was swallowed: the loop kept waiting"
            assert task.cancelled()
            task = asyncio.create_task(_wake_loop(ev, ticks))
            await asyncio.sleep(0.01)
        task.cancel()

    asyncio.run(main())


def test_no_package_waits_with_asyncio_wait_for() -> None:
    """On Python 3.11 ``asyncio.wait_for`` loses a cancellation that arrives while the awaited thing
    completes (CPython gh-86296); microfab waits with ``asyncio.timeout`` instead."""
    offenders = []
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if re.search(r"\basyncio\.wait_for\(", line):
                    offenders.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert not offenders, "\n".join(offenders)
