"""LoopWaker: work handed from foreign threads to the event loop, woken with the GIL released."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from bus.runtime import run_loop
from bus.waker import LoopWaker


async def _wait_for(cond: object, timeout_s: float) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():  # type: ignore[operator]
        if time.monotonic() > t_end:
            raise AssertionError("timed out")
        await asyncio.sleep(0.001)


@pytest.mark.parametrize("loop_kind", ["uvloop", "asyncio"])
def test_every_call_from_many_threads_runs_once_and_in_order_per_thread(loop_kind: str) -> None:
    n_threads, n_calls = 4, 20_000
    got: dict[int, list[int]] = {t: [] for t in range(n_threads)}

    async def main() -> None:
        waker = LoopWaker(asyncio.get_running_loop())
        loop_thread = threading.get_ident()
        wrong_thread: list[int] = []

        def record(t: int, i: int) -> None:
            if threading.get_ident() != loop_thread:
                wrong_thread.append(t)
            got[t].append(i)

        def producer(t: int) -> None:
            for i in range(n_calls):
                waker.call_soon(record, t, i)
                if i % 1000 == 0:
                    time.sleep(0.0005)  # let the loop catch up and sleep: exercise the wake path

        threads = [threading.Thread(target=producer, args=(t,)) for t in range(n_threads)]
        for th in threads:
            th.start()
        # A lost wake-up leaves calls queued forever: this wait would time out.
        await _wait_for(lambda: sum(map(len, got.values())) == n_threads * n_calls, 30)
        for th in threads:
            th.join()
        waker.close()
        assert not wrong_thread
        assert waker.wakeups < n_threads * n_calls  # bursts share wake-ups

    run_loop(main()) if loop_kind == "uvloop" else asyncio.run(main())
    for t in range(n_threads):
        assert got[t] == list(range(n_calls))


def test_a_burst_while_the_loop_is_busy_costs_one_wakeup() -> None:
    async def main() -> None:
        waker = LoopWaker(asyncio.get_running_loop())
        seen: list[int] = []
        th = threading.Thread(target=lambda: [waker.call_soon(seen.append, i) for i in range(1000)])
        th.start()
        th.join()  # the loop is blocked right here: nothing ran yet
        assert seen == [] and waker.wakeups == 0
        await _wait_for(lambda: len(seen) == 1000, 5)
        assert seen == list(range(1000))
        assert waker.wakeups == 1
        waker.close()

    run_loop(main())


def test_a_failing_callback_is_logged_and_the_next_ones_still_run(caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        waker = LoopWaker(asyncio.get_running_loop())
        seen: list[str] = []

        def boom() -> None:
            raise ValueError("bad sample")

        def post() -> None:
            waker.call_soon(boom)
            waker.call_soon(seen.append, "after")

        threading.Thread(target=post).start()
        await _wait_for(lambda: seen == ["after"], 5)
        waker.close()

    run_loop(main())
    assert "bad sample" in caplog.text


def test_calls_after_close_are_ignored() -> None:
    async def main() -> None:
        waker = LoopWaker(asyncio.get_running_loop())
        waker.close()
        seen: list[int] = []
        th = threading.Thread(target=lambda: waker.call_soon(seen.append, 1))
        th.start()
        th.join()
        await asyncio.sleep(0.05)
        assert seen == []

    run_loop(main())
