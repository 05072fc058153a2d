"""The blackboard's versions, on both buses: compare-and-set (fencing), blackboard-assigned timestamps,
far-future plain puts refused, and "absent" told apart from "no blackboard"."""

from __future__ import annotations

import asyncio

import pytest

from blackboard.client import Blackboard
from blackboard.memory import serving_blackboard
from bus.messages import OrderState, TaskRecord
from bus.samples import ts_order
from fabcore.errors import BlackboardUnavailable, BusTimeout, StaleWrite
from tests.conftest import run
from tests.contract.conftest import Impl


def record(status: str = "open", assignee: str | None = None, round_: int = 0) -> TaskRecord:
    return TaskRecord(task_id="T1", kind="transport", order_id="O1", part=0, status=status,  # type: ignore[arg-type]
                      assignee=assignee, source="IN1", target="M1", round=round_)


def test_compare_and_set_fences_a_stale_writer(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as bb_bus, serving_blackboard(bb_bus), \
                net.bus() as a, net.bus() as b:
            for bus in (a, b):
                await bus.wait_alive([bus.keys.alive("blackboard", "bb")], timeout_s=10)
            ba, bb = Blackboard(a), Blackboard(b)
            key = a.keys.task("T1")
            v1 = await ba.put_acked(key, record(), expect=None)  # create only
            with pytest.raises(StaleWrite) as err:
                await bb.put_acked(key, record(round_=9), expect=None)  # never overwrite a live record
            assert err.value.current_ts == v1
            # Both read v1; A awards first; B's write, based on v1, is refused and told the new version.
            v2 = await ba.put_acked(key, record("awarded", "R1", 1), expect=v1)
            with pytest.raises(StaleWrite) as err:
                await bb.put_acked(key, record("awarded", "R2", 1), expect=v1)
            assert err.value.current_ts == v2 and err.value.expected_ts == v1
            got = await bb.get(key)
            assert got is not None and got.v.assignee == "R1" and got.timestamp == v2
            assert ts_order(v2) > ts_order(v1)
            # An unconditional write still goes through.
            v3 = await bb.put_acked(key, record("awarded", "R2", 2))
            assert ts_order(v3) > ts_order(v2)

    run(main(), 60)


def test_the_blackboard_stamps_acknowledged_writes_and_refuses_far_future_plain_puts(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as bb_bus, serving_blackboard(bb_bus) as server, \
                net.bus() as w:
            await w.wait_alive([w.keys.alive("blackboard", "bb")], timeout_s=10)
            bw = Blackboard(w)
            key = w.keys.state("order", "O1")
            state = OrderState(order_id="O1", status="running", quantity=1, budget=1.0, t_s=0.0)
            ntp, _, ident = w.new_timestamp().partition("/")
            future = f"{int(ntp) + 3600 * 2**32}/{ident}"  # an hour ahead
            w.put(key, state, stored_timestamp=future)
            await net.settle()
            for _ in range(100):
                if server.stats().refused:
                    break
                await asyncio.sleep(0.02)
            assert server.stats().refused >= 1 and server.stats().invalid_by_reason.get("future_timestamp")
            assert await bw.get(key) is None
            v = await bw.put_acked(key, state.model_copy(update={"status": "done"}))
            got = await bw.get(key)
            assert got is not None and got.v.status == "done" and got.timestamp == v

    run(main(), 60)


def test_a_get_tells_an_absent_key_from_an_unavailable_blackboard(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as r:
            br = Blackboard(r, get_timeout_s=0.3)
            with pytest.raises(BlackboardUnavailable):
                await br.get(r.keys.task("T1"))
            with pytest.raises(BusTimeout):  # it is a BusTimeout too: callers retry
                await br.get(r.keys.task("T1"))
            async with net.bus() as bb_bus, serving_blackboard(bb_bus):
                await r.wait_alive([r.keys.alive("blackboard", "bb")], timeout_s=10)
                await net.settle()
                assert await br.get(r.keys.task("T1")) is None

    run(main(), 60)
