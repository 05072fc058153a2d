"""Payloads cannot lie (blackboard/server.py): a value naming another id than its key is refused, counted, and
logged once per key per interval however often it is sent."""

from __future__ import annotations

import asyncio
import logging

import pytest

from blackboard.client import Blackboard
from blackboard.memory import memory_blackboard
from bus.memory import MemoryNetwork
from bus.messages import Posture
from fabcore.errors import BlackboardError
from tests.conftest import run


def posture(rid: str) -> Posture:
    return Posture(robot_id=rid, k=1, t_s=0.1, x_m=1.0, y_m=1.0, yaw_rad=0.0, v_mps=0.0, omega_radps=0.0)


def test_a_posture_naming_another_robot_is_refused_and_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "t") as server, net.bus("t") as bus:
            bb = Blackboard(bus)
            for _ in range(50):  # a forged posture of R1 under R2's key, again and again
                bus.put(bus.keys.posture("R2"), posture("R1"))
            with pytest.raises(BlackboardError, match="id_mismatch"):
                await bb.put_acked(bus.keys.posture("R2"), posture("R1"))
            await bb.put_acked(bus.keys.posture("R1"), posture("R1"))  # the honest one is stored
            for _ in range(100):
                if server.counts["invalid"] >= 51:
                    break
                await asyncio.sleep(0.02)
            assert server.invalid_by_reason["id_mismatch"] == 51
            assert await bb.get(bus.keys.posture("R2")) is None
            got = await bb.get(bus.keys.posture("R1"))
            assert got is not None and got.v.robot_id == "R1"

    with caplog.at_level(logging.WARNING, logger="microfab.blackboard"):
        run(main(), 30)
    lines = [r for r in caplog.records if "dropped write" in r.getMessage()]
    assert len(lines) == 1, [r.getMessage() for r in lines]


def test_an_acknowledged_put_is_checked_against_its_writers_rights() -> None:
    """Each principal writes through its own ``@blackboard/put/<writer>`` key (the ACL lets only it query that
    key), so the blackboard knows who writes: an order only its own task records and state, a robot only the
    transport tasks the stored record awards to it; refusals name the reason and store nothing."""
    from bus.messages import OrderState
    from tests.unit.test_authz import task

    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "t") as server, net.bus("t") as bus:
            k = bus.keys
            o1, o2 = Blackboard(bus, writer="order-O1"), Blackboard(bus, writer="order-O2")
            r1, r2 = Blackboard(bus, writer="robot-R1"), Blackboard(bus, writer="robot-R2")
            await o1.put_acked(k.task("T1"), task("T1", order_id="O1", assignee="R1", status="awarded"))
            with pytest.raises(BlackboardError, match="order O2"):  # another order's record
                await o2.put_acked(k.task("T1"), task("T1", order_id="O2", assignee="R2", status="awarded"))
            with pytest.raises(BlackboardError, match="awards to it"):  # a task awarded to R1, moved on by R2
                await r2.put_acked(k.task("T1"), task("T1", assignee="R2", status="picked_up"))
            with pytest.raises(BlackboardError, match="may not write"):  # a robot writing an order's state
                forged = OrderState(order_id="O1", status="failed", quantity=1, t_s=0.0, budget=1.0)
                await r1.put_acked(k.state("order", "O1"), forged)
            await r1.put_acked(k.task("T1"), task("T1", assignee="R1", status="picked_up"))  # its own: stored
            got = await o1.get(k.task("T1"))
            assert got is not None and (got.v.assignee, got.v.status) == ("R1", "picked_up")
            assert await o1.get(k.state("order", "O1")) is None
            with pytest.raises(BlackboardError, match="names no role"):  # a writer chunk that names no principal
                await Blackboard(bus, writer="nobody-X").put_acked(k.task("T1"), task("T1"))
            assert server.counts["refused"] >= 3

    run(main(), 30)


def test_a_fenced_off_holder_is_told_its_version_is_stale_not_refused() -> None:
    """R1 read the record that awards T1 to it; the order then re-awarded T1 to R2. R1's late write on the
    version it read is a ``StaleWrite`` (fenced off, a typed answer it acts on), not an authorisation refusal —
    even though the stored record no longer awards T1 to R1 (CI saw a cut-off machine die of the refusal)."""
    from fabcore.errors import StaleWrite
    from tests.unit.test_authz import task

    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "t") as server, net.bus("t") as bus:
            k = bus.keys
            order, r1 = Blackboard(bus, writer="order-O1"), Blackboard(bus, writer="robot-R1")
            v1 = await order.put_acked(k.task("T1"), task("T1", order_id="O1", assignee="R1", status="awarded"))
            v2 = await order.put_acked(k.task("T1"), task("T1", order_id="O1", assignee="R2", status="awarded"),
                                       expect=v1)
            refused = server.counts["refused"]
            with pytest.raises(StaleWrite) as err:
                await r1.put_acked(k.task("T1"), task("T1", assignee="R1", status="picked_up"), expect=v1)
            assert (err.value.expected_ts, err.value.current_ts) == (v1, v2)
            assert server.counts["refused"] == refused
            with pytest.raises(BlackboardError, match="awards to it"):  # on the current version: refused
                await r1.put_acked(k.task("T1"), task("T1", assignee="R1", status="picked_up"), expect=v2)
            got = await order.get(k.task("T1"))
            assert got is not None and (got.v.assignee, got.v.status) == ("R2", "awarded")
            # A writer without any right to the key is refused whatever the version — even resending the exact
            # bytes stored (no false "committed").
            from bus.messages import OrderState
            state = OrderState(order_id="O1", status="running", quantity=1, t_s=0.0, budget=1.0)
            vs = await order.put_acked(k.state("order", "O1"), state)
            with pytest.raises(BlackboardError, match="may not write") as refused_err:
                await r1.put_acked(k.state("order", "O1"), state, expect=v1)
            assert not isinstance(refused_err.value, StaleWrite)
            stored = await order.get(k.state("order", "O1"))
            assert stored is not None and stored.timestamp == vs

    run(main(), 30)
