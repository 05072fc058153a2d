"""The blackboard under a flood of plain puts (blackboard/server.py): acknowledged puts are served between
batches, not after the flood, and a backlog beyond MAX_BACKLOG is coalesced to the newest value per key."""

from __future__ import annotations

import asyncio

import pytest

from blackboard import server as bb_server
from blackboard.client import Blackboard
from blackboard.memory import memory_blackboard
from bus.memory import MemoryNetwork
from bus.messages import Posture, TaskRecord
from bus.protocol import Request
from tests.conftest import run

FLOOD = 15_000  # below MAX_BACKLOG: applied one by one, in batches


def posture(rid: str, k: int) -> Posture:
    return Posture(robot_id=rid, k=k, t_s=k * 0.1, x_m=0.0, y_m=0.0, yaw_rad=0.0, v_mps=0.0, omega_radps=0.0)


def test_acknowledged_puts_are_not_starved_by_a_flood_of_plain_puts(monkeypatch: pytest.MonkeyPatch) -> None:
    applied_at_ack: list[int] = []
    serve_acked = bb_server.BlackboardServer.on_acked_put

    async def counting(self: bb_server.BlackboardServer, req: Request) -> None:
        # How much of the flood was applied when an acknowledged put is served.
        applied_at_ack.append(self.counts["puts"] + self.counts["stale"] + self.counts["coalesced"])
        await serve_acked(self, req)

    monkeypatch.setattr(bb_server.BlackboardServer, "on_acked_put", counting)

    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "t"), net.bus("t") as bus:
            bb = Blackboard(bus)
            await bb.put_acked(bus.keys.task("T-warm"), TaskRecord(task_id="T-warm", kind="transport",
                                                                     order_id="O1", part=0, status="open"))
            applied_at_ack.clear()
            robots = [f"R{i}" for i in range(1, 51)]
            for k in range(FLOOD // len(robots)):
                for rid in robots:
                    bus.put(bus.keys.posture(rid), posture(rid, k))
            for i in range(5):
                rec = TaskRecord(task_id=f"T{i}", kind="transport", order_id="O1", part=0, status="open")
                await bb.put_acked(bus.keys.task(f"T{i}"), rec)
            assert len(applied_at_ack) == 5
            # Every acknowledged put was answered while most of the flood was still waiting.
            assert max(applied_at_ack) < FLOOD // 2, applied_at_ack
            # The flood is still applied in the end: the newest posture of every robot is stored.
            last_k = FLOOD // len(robots) - 1
            for _ in range(200):
                got = await bb.get(bus.keys.posture("R50"))
                if got is not None and got.v.k == last_k:
                    break
                await asyncio.sleep(0.05)
            assert got is not None and got.v.k == last_k

    run(main(), 60)


def test_a_backlog_beyond_the_bound_keeps_the_newest_value_of_each_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bb_server, "MAX_BACKLOG", 1000)

    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "t") as server, net.bus("t") as bus:
            bb = Blackboard(bus)
            for k in range(5000):
                bus.put(bus.keys.posture("R1"), posture("R1", k))
                bus.put(bus.keys.posture("R2"), posture("R2", k))
            for _ in range(200):
                a, b = await bb.get(bus.keys.posture("R1")), await bb.get(bus.keys.posture("R2"))
                if a is not None and b is not None and a.v.k == b.v.k == 4999:
                    break
                await asyncio.sleep(0.05)
            assert a is not None and b is not None and (a.v.k, b.v.k) == (4999, 4999)
            assert server.counts["coalesced"] > 0
            assert server.stats().coalesced == server.counts["coalesced"]

    run(main(), 60)
