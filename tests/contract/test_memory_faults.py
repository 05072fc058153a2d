"""What only the memory bus has: cutting a bus off the network and joining it again (fault injection),
and the in-process blackboard living through it."""

from __future__ import annotations

import asyncio
import time

import pytest

from blackboard.client import Blackboard
from blackboard.memory import memory_blackboard
from bus.memory import MemoryBus, MemoryNetwork
from bus.messages import Posture, TaskRecord
from bus.protocol import Request
from fabcore.errors import BlackboardUnavailable, BusClosed, BusError, BusTimeout
from tests.conftest import run


def posture(k: int) -> Posture:
    return Posture(robot_id="R1", k=k, t_s=0.0, x_m=0.0, y_m=0.0, yaw_rad=0.0, v_mps=0.0, omega_radps=0.0)


async def changes(watch: object, timeout_s: float = 0.1) -> list[tuple[str, bool]]:
    out: list[tuple[str, bool]] = []
    while True:
        try:
            async with asyncio.timeout(timeout_s):
                out.append(await watch.__anext__())  # type: ignore[attr-defined]
        except TimeoutError:
            return out


def test_a_disconnected_bus_neither_sends_nor_receives_but_still_talks_to_itself() -> None:
    async def main() -> None:
        net = MemoryNetwork()
        async with net.bus("t") as a, net.bus("t") as b:
            key = a.keys.posture("R1")
            at_a, at_b = a.subscribe(key, mode="fifo"), b.subscribe(key, mode="fifo")
            a.disconnect()
            assert not a.connected and b.connected
            a.put(key, posture(1))  # reaches a itself only
            b.put(key, posture(2))  # reaches b only
            assert (await at_a.next(1)).v.k == 1 and (await at_b.next(1)).v.k == 2
            assert at_a.pending() == 0 and at_b.pending() == 0
            a.disconnect()  # idempotent
            a.reconnect()
            a.put(key, posture(3))
            assert (await at_a.next(1)).v.k == 3 and (await at_b.next(1)).v.k == 3

    run(main(), 30)


def test_tokens_vanish_across_the_cut_both_ways_and_reappear_on_reconnect() -> None:
    async def main() -> None:
        net = MemoryNetwork()
        async with net.bus("t") as a, net.bus("t") as b:
            a.declare_token(a.keys.alive("robot", "R1"))
            b.declare_token(b.keys.alive("robot", "R2"))
            at_a, at_b = a.watch_alive(a.keys.all_alive()), b.watch_alive(b.keys.all_alive())
            both = [("fab/t/alive/robot/R1", True), ("fab/t/alive/robot/R2", True)]
            assert await changes(at_a) == both and await changes(at_b) == both  # history first
            a.disconnect()
            assert await changes(at_b) == [("fab/t/alive/robot/R1", False)]
            assert await changes(at_a) == [("fab/t/alive/robot/R2", False)]
            assert await a.alive(a.keys.all_alive()) == {"fab/t/alive/robot/R1"}  # its own still
            with pytest.raises(BusTimeout, match="R1"):
                await b.wait_alive([b.keys.alive("robot", "R1")], timeout_s=0.1)
            a.reconnect()
            assert await changes(at_b) == [("fab/t/alive/robot/R1", True)]
            assert await changes(at_a) == [("fab/t/alive/robot/R2", True)]
            await b.wait_alive([b.keys.alive("robot", "R1")], timeout_s=1)

    run(main(), 30)


def test_queryables_across_the_cut_are_unreachable_and_queries_in_flight_end_early() -> None:
    async def main() -> None:
        net = MemoryNetwork()
        async with net.bus("t") as a, net.bus("t") as b:
            started = asyncio.Event()

            async def slow(req: Request) -> None:
                started.set()
                await asyncio.sleep(0.5)
                req.reply(req.key_expr, posture(1))  # after the cut: never reaches the querier

            async def fast(req: Request) -> None:
                req.reply(req.key_expr, posture(2))

            a.serve("fab/t/robot/R1/bid", slow)
            b.serve("fab/t/robot/R2/bid", fast)
            in_flight = asyncio.create_task(b.query_raw("fab/t/robot/*/bid", timeout_s=5))
            await started.wait()
            t0 = time.monotonic()
            a.disconnect()
            raw = await asyncio.wait_for(in_flight, 2)
            assert time.monotonic() - t0 < 0.3, "the query waited for a queryable cut off the network"
            assert [(r.key, r.payload) for r in raw if not isinstance(r, str)] == [
                ("fab/t/robot/*/bid", posture(2).model_dump_json().encode())]
            assert len(await b.query_raw("fab/t/robot/R1/bid", timeout_s=5)) == 0  # at once: nobody there
            assert len(await a.query_raw("fab/t/robot/*/bid", timeout_s=2)) == 1  # a reaches its own
            a.reconnect()
            assert len(await b.query_raw("fab/t/robot/*/bid", timeout_s=2)) == 2

    run(main(), 30)


def test_a_blackboard_cut_off_times_out_acknowledged_writes_and_serves_again_after() -> None:
    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "t") as server, net.bus("t") as w:
            bb = Blackboard(w)
            rec = TaskRecord(task_id="T1", kind="transport", order_id="O1", part=0, status="open")
            await bb.put_acked(w.keys.task("T1"), rec)
            assert isinstance(server.bus, MemoryBus)
            server.bus.disconnect()
            with pytest.raises(BusTimeout):
                await bb.put_acked(w.keys.task("T1"), rec, attempt_timeout_s=0.05, deadline_s=0.2)
            with pytest.raises(BlackboardUnavailable):  # nobody answers the get: unknown, not absent
                await bb.get(w.keys.task("T1"))
            server.bus.reconnect()
            got = await bb.get(w.keys.task("T1"))
            assert got is not None and got.v == rec

    run(main(), 30)


def test_disconnect_and_reconnect_of_a_closed_bus_raise_bus_closed() -> None:
    async def main() -> None:
        net = MemoryNetwork()
        a = net.open("t")
        await a.close()
        assert a not in net.buses
        with pytest.raises(BusClosed):
            a.disconnect()
        with pytest.raises(BusClosed):
            a.reconnect()

    run(main(), 30)


def test_every_bus_of_a_network_runs_on_one_loop() -> None:
    net = MemoryNetwork()

    async def first() -> MemoryBus:
        return net.open("t")

    a = run(first(), 10)
    with pytest.raises(BusError, match="same event loop"):
        run(first(), 10)
    assert net.buses == (a,)
