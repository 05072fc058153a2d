"""The one periodic loop and the one poll of microfab (STYLE item 8, after rosys' ``Repeater``).

Requires: asyncio only (no zenoh, no pydantic). Provides:

- ``repeat(step, *, interval_s, name)``: await ``step()`` every ``interval_s``, the step's own run time
  subtracted from the pause (a step that overruns is followed by the next at once, after one yield to
  the loop); an exception in ``step`` is logged with its traceback and the loop goes on; cancellation
  (and any other ``BaseException``) is never swallowed. Runs until cancelled: start it in a TaskGroup;
- ``poll_until(probe, *, interval_s, timeout_s, what)``: await ``probe()`` until it returns something
  other than None, and return that. Probes start ``interval_s`` apart (run time subtracted), or at
  once when ``wake`` (a ``Changed``) is notified; ``fabcore.errors.BusTimeout`` naming ``what`` after
  ``timeout_s`` (a probe still running then is cancelled); ``timeout_s=None`` waits as long as it
  takes. A probe's exceptions propagate: a poll waits for a condition, it is not a service loop;
- ``Changed``: a broadcast "something changed" — ``notify()`` wakes every waiter at once, and waiters
  never clear each other's wake-up (unlike a shared ``asyncio.Event`` that each waiter clears).

``repeat``'s ``clock`` and ``sleep`` are injectable: the plant's simulated time (``SimClock.now_s`` /
``SimClock.sleep``) for a loop in simulated seconds, or fakes in tests; ``poll_until`` waits in wall
time (its ``clock`` only measures the probe's run time).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable
from typing import NoReturn, TypeVar

from fabcore.errors import BusTimeout

log = logging.getLogger("microfab.periodic")

T = TypeVar("T")


class Changed:
    """``notify()`` wakes every ``wait()`` (and every event from ``armed()``) pending at that moment."""

    def __init__(self) -> None:
        self._event = asyncio.Event()

    def notify(self) -> None:
        self._event.set()
        self._event = asyncio.Event()

    def armed(self) -> asyncio.Event:
        """The event the next ``notify()`` sets: take it *before* looking at the state, wait on it after,
        and no notification in between is lost."""
        return self._event

    async def wait(self) -> None:
        """Until the next ``notify()``."""
        await self._event.wait()


async def repeat(
    step: Callable[[], Awaitable[object]],
    *,
    interval_s: float,
    name: str,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], Awaitable[object]] = asyncio.sleep,
) -> NoReturn:
    """Run the coroutine function ``step`` every ``interval_s`` until cancelled (see the
    module docstring); ``name`` is what the log says failed."""
    if interval_s <= 0:
        raise ValueError(f"{name}: interval_s must be > 0, not {interval_s}")
    while True:
        t0 = clock()
        try:
            await step()
        except Exception:
            log.exception("%s failed; going on in %.3g s", name, interval_s)
        await sleep(max(interval_s - (clock() - t0), 0.0))


async def poll_until(
    probe: Callable[[], Awaitable[T | None]],
    *,
    interval_s: float,
    timeout_s: float | None,
    what: str,
    wake: Changed | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> T:
    """The first result of ``probe`` that is not None (see the module docstring)."""
    if interval_s <= 0:
        raise ValueError(f"poll for {what}: interval_s must be > 0, not {interval_s}")
    try:
        async with asyncio.timeout(timeout_s) as deadline:  # not wait_for: see bus/runtime.py
            while True:
                armed = wake.armed() if wake is not None else None
                t0 = clock()
                got = await probe()
                if got is not None:
                    return got
                pause = max(interval_s - (clock() - t0), 0.0)
                if armed is None:
                    await asyncio.sleep(pause)
                elif not armed.is_set():
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(pause):
                            await armed.wait()
    except TimeoutError:
        if deadline.expired():
            raise BusTimeout(f"{what}: not within {timeout_s:g} s") from None
        raise


__all__ = ["Changed", "poll_until", "repeat"]
