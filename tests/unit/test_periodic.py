"""bus/periodic.py: the periodic loop, the poll and the broadcast wake-up (fake clocks: no test waits long)."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Coroutine
from typing import Any

import pytest

from bus.periodic import Changed, poll_until, repeat
from fabcore.errors import BusTimeout, MicrofabError


class FakeTime:
    """A clock that only the step (run time) and the sleeps (the pause) advance."""

    def __init__(self) -> None:
        self.t = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    async def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += s
        await asyncio.sleep(0)


def run(coro: Coroutine[Any, Any, None]) -> None:
    async def bounded() -> None:
        async with asyncio.timeout(10):
            await coro

    asyncio.run(bounded())


# --- repeat -----------------------------------------------------------------------------------
def test_repeat_subtracts_the_steps_run_time_from_the_pause() -> None:
    clock = FakeTime()
    run_times = iter([0.3, 0.0, 1.5, 0.25])
    starts: list[float] = []

    async def step() -> None:
        starts.append(clock.t)
        clock.t += next(run_times)
        if len(starts) == 4:
            raise asyncio.CancelledError

    async def main() -> None:
        with pytest.raises(asyncio.CancelledError):
            await repeat(step, interval_s=1.0, name="t", clock=clock, sleep=clock.sleep)

    run(main())
    assert clock.sleeps == pytest.approx([0.7, 1.0, 0.0])  # an overrun step: the next one at once
    assert starts == pytest.approx([0.0, 1.0, 2.0, 3.5])


def test_repeat_logs_an_exception_and_goes_on(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeTime()
    calls: list[int] = []

    async def step() -> None:
        calls.append(1)
        if len(calls) == 2:
            raise MicrofabError("boom")
        if len(calls) == 4:
            raise ZeroDivisionError
        if len(calls) == 5:
            raise asyncio.CancelledError

    async def main() -> None:
        with pytest.raises(asyncio.CancelledError):
            await repeat(step, interval_s=0.5, name="committer", clock=clock, sleep=clock.sleep)

    with caplog.at_level(logging.ERROR, logger="microfab.periodic"):
        run(main())
    assert len(calls) == 5
    failures = [r for r in caplog.records if "committer failed" in r.getMessage()]
    assert len(failures) == 2 and all(r.exc_info is not None for r in failures)


def test_repeat_never_swallows_a_cancellation() -> None:
    async def main() -> None:
        entered = asyncio.Event()

        async def slow_step() -> None:  # cancelled while the step runs
            entered.set()
            await asyncio.sleep(30)

        async def quick_step() -> None:  # cancelled in the 30 s pause after it
            entered.set()

        for step in (slow_step, quick_step):
            entered.clear()
            task = asyncio.create_task(repeat(step, interval_s=30.0, name=step.__name__))
            await entered.wait()
            await asyncio.sleep(0)
            task.cancel()
            done, _ = await asyncio.wait([task], timeout=1.0)
            assert task in done and task.cancelled(), step.__name__

    run(main())


def test_repeat_refuses_a_non_positive_interval() -> None:
    async def step() -> None:
        pass

    async def main() -> None:
        with pytest.raises(ValueError, match="interval_s"):
            await repeat(step, interval_s=0.0, name="t")

    run(main())


# --- poll_until -------------------------------------------------------------------------------
def test_poll_returns_the_first_result_that_is_not_none() -> None:
    seen: list[int] = []

    async def probe() -> str | None:
        seen.append(1)
        return "ready" if len(seen) == 3 else None

    async def main() -> None:
        assert await poll_until(probe, interval_s=0.01, timeout_s=5.0, what="x") == "ready"

    run(main())
    assert len(seen) == 3


def test_poll_times_out_with_a_typed_error_naming_what_it_waited_for() -> None:
    async def never() -> None:
        return None

    async def hangs() -> None:
        await asyncio.sleep(30)

    async def main() -> None:
        with pytest.raises(BusTimeout, match=r"the scenario: not within 0\.05 s"):
            await poll_until(never, interval_s=0.01, timeout_s=0.05, what="the scenario")
        with pytest.raises(BusTimeout, match="a slow probe"):  # a probe still running is cut off
            await poll_until(hangs, interval_s=0.01, timeout_s=0.05, what="a slow probe")

    run(main())


def test_poll_lets_a_probes_own_errors_through() -> None:
    async def probe() -> None:
        async with asyncio.timeout(0.001):  # the probe's own timeout is not the poll's
            await asyncio.sleep(1)

    async def failing() -> None:
        raise MicrofabError("task failed")

    async def main() -> None:
        with pytest.raises(TimeoutError):
            await poll_until(probe, interval_s=0.01, timeout_s=5.0, what="x")
        with pytest.raises(MicrofabError, match="task failed"):
            await poll_until(failing, interval_s=0.01, timeout_s=None, what="x")

    run(main())


def test_poll_subtracts_the_probes_run_time_from_the_interval(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = FakeTime()
    pauses: list[float] = []
    n = 0
    real_sleep = asyncio.sleep

    async def recording_sleep(s: float) -> None:
        pauses.append(s)
        await real_sleep(0)

    async def probe() -> int | None:
        nonlocal n
        n += 1
        clock.t += 0.3  # the probe "takes" 0.3 of the 1.0 s interval
        return n if n == 3 else None

    async def main() -> None:
        monkeypatch.setattr(asyncio, "sleep", recording_sleep)
        assert await poll_until(probe, interval_s=1.0, timeout_s=None, what="x", clock=clock) == 3

    run(main())
    assert pauses == pytest.approx([0.7, 0.7])


def test_poll_wakes_at_once_on_a_change_and_loses_none_during_a_probe() -> None:
    changed = Changed()
    state = {"v": 0}
    probes: list[int] = []

    async def probe() -> int | None:
        probes.append(state["v"])
        if state["v"] == 0:
            # A change while the probe runs (after it looked): the poll must not sleep through it.
            await asyncio.sleep(0)
            state["v"] = 1
            changed.notify()
            return None
        return state["v"] if state["v"] == 2 else None

    async def main() -> None:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        task = asyncio.create_task(poll_until(probe, interval_s=30.0, timeout_s=5.0, what="x", wake=changed))
        await asyncio.sleep(0.01)
        state["v"] = 2
        changed.notify()
        assert await task == 2
        assert loop.time() - t0 < 1.0, "slept the 30 s interval instead of waking on the change"

    run(main())
    assert probes == [0, 1, 2]


def test_a_cancel_that_arrives_with_the_wake_up_stops_the_poll() -> None:
    async def never() -> None:
        return None

    async def main() -> None:
        changed = Changed()
        for _ in range(20):  # the wake-up and the stop in the same loop iteration (cf. test_cancel_safety)
            task: asyncio.Task[None] = asyncio.create_task(
                poll_until(never, interval_s=0.05, timeout_s=None, what="x", wake=changed))
            await asyncio.sleep(0.01)
            changed.notify()
            task.cancel()
            done, _ = await asyncio.wait([task], timeout=1.0)
            assert task in done and task.cancelled(), "the cancellation was swallowed: the poll kept waiting"

    run(main())


# --- Changed ----------------------------------------------------------------------------------
def test_changed_wakes_every_waiter_and_waiters_do_not_clear_each_other() -> None:
    async def main() -> None:
        changed = Changed()
        woken: list[str] = []

        async def waiter(name: str) -> None:
            await changed.wait()
            woken.append(name)

        async with asyncio.TaskGroup() as tg:
            for name in ("a", "b", "c"):
                tg.create_task(waiter(name))
            await asyncio.sleep(0)
            armed = changed.armed()
            changed.notify()
            assert armed.is_set() and not changed.armed().is_set()  # the next notify arms a new event
        assert sorted(woken) == ["a", "b", "c"]

    run(main())
