"""Two blackboard replicas as real processes on loopback TCP (a router, bb-a, bb-b); clients in this process.

Acknowledged puts with both alive (one answer, committed in both SQLite files), kill -9 of bb-a (reads and
acknowledged writes go on through bb-b, compare-and-set still fences), bb-a restarted on its old file (it
aligns from bb-b before it answers: with bb-b killed next, bb-a alone returns every value acknowledged while it
was down), and every acknowledged key's final value checked. Prints acknowledged-put p50 with two replicas and
with one (same run).
"""

from __future__ import annotations

import asyncio
import sqlite3
import statistics
import time
from pathlib import Path

import pytest

from blackboard.client import Blackboard
from bus.bridge import Bus
from bus.messages import BlackboardAck, BlackboardPut, OrderState, encode
from fabcore.errors import StaleWrite
from tests.conftest import Cell, Proc, run

pytestmark = pytest.mark.multiprocess


def order_state(i: int, t_s: float, status: str = "running") -> OrderState:
    return OrderState(order_id=f"O{i}", status=status, quantity=1, budget=10.0, t_s=t_s)  # type: ignore[arg-type]


def start_replica(cell: Cell, rid: str) -> Proc:
    return cell.spawn(rid, "blackboard", "--connect", cell.endpoint, "--site", cell.site, "--id", rid,
                      "--db", str(db_of(cell, rid)))


def db_of(cell: Cell, rid: str) -> Path:
    return cell.tmp / f"{rid}.sqlite3"


def stored_value(db: Path, key: str) -> bytes | None:
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as c:
        row = c.execute("SELECT value FROM kv WHERE key = ?", (key,)).fetchone()
    return None if row is None else bytes(row[0])


async def acked_p50_ms(bb: Blackboard, bus: Bus, n: int, tag: int) -> float:
    times: list[float] = []
    for i in range(n):
        t0 = time.perf_counter()
        await bb.put_acked(bus.keys.state("order", f"O{tag}"), order_state(tag, float(i)))
        times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times)


@pytest.mark.timeout(300)
def test_two_replicas_lose_nothing_acknowledged_across_a_kill_and_a_restart(cell: Cell) -> None:
    acked: dict[str, OrderState] = {}  # every acknowledged key's last acknowledged value

    async def put(bb: Blackboard, bus: Bus, i: int, t_s: float, **kw: str | None) -> str:
        v = order_state(i, t_s)
        ts = await bb.put_acked(bus.keys.state("order", f"O{i}"), v, **kw)  # type: ignore[arg-type]
        acked[bus.keys.state("order", f"O{i}")] = v
        return ts

    async def main() -> None:
        a = start_replica(cell, "bb-a")
        b = start_replica(cell, "bb-b")
        async with Bus.open(cell.settings()) as bus:
            bb = Blackboard(bus, get_timeout_s=5.0)
            k = bus.keys
            await cell.wait_alive(bus, ("router", "router"), ("blackboard", "bb-a"), ("blackboard", "bb-b"))
            for i in range(5):
                await put(bb, bus, i, 1.0)
            # One answer to an acknowledged put with both alive (bb-a decides), and both files hold the value.
            body = encode(BlackboardPut(key=k.state("order", "O0"), value=order_state(0, 2.0).model_dump_json(),
                                        timestamp=bus.new_timestamp()))
            replies = await bus.query(k.blackboard_put(), BlackboardAck, payload=body, timeout_s=3.0)
            assert [r.v.committed for r in replies] == [True], replies
            acked[k.state("order", "O0")] = order_state(0, 2.0)
            for rid in ("bb-a", "bb-b"):
                assert stored_value(db_of(cell, rid), k.state("order", "O0")) == \
                    order_state(0, 2.0).model_dump_json().encode(), rid
            p50_two = await acked_p50_ms(bb, bus, 40, 90)
            fenced = await put(bb, bus, 7, 1.0)  # a version read before the failover

            a.kill9()
            # Reads still answer, acknowledged writes go on through bb-b (put_acked retries until it takes over).
            got = await bb.get(k.state("order", "O1"))
            assert got is not None and got.v == acked[k.state("order", "O1")]
            for i in range(5, 10):
                await put(bb, bus, i, 3.0)
            current = await put(bb, bus, 7, 3.0, expect=fenced)  # compare-and-set on the version it read
            with pytest.raises(StaleWrite):  # ... and a writer holding the old version is fenced off
                await bb.put_acked(k.state("order", "O7"), order_state(7, 4.0), expect=fenced)
            p50_one = await acked_p50_ms(bb, bus, 40, 91)
            acked[k.state("order", "O90")] = order_state(90, 39.0)
            acked[k.state("order", "O91")] = order_state(91, 39.0)

            # bb-a restarts on its old file: it aligns from bb-b before it answers (then bb-b goes).
            a = start_replica(cell, "bb-a")
            await cell.wait_alive(bus, ("blackboard", "bb-a"))
            b.kill9()
            with pytest.raises(StaleWrite):  # bb-a alone, from its own file and what it pulled, still fences
                await bb.put_acked(k.state("order", "O7"), order_state(7, 5.0), expect=fenced)
            await put(bb, bus, 7, 6.0, expect=current)
            await put(bb, bus, 10, 6.0)
            for key, want in sorted(acked.items()):
                got = await bb.get(key, OrderState)
                assert got is not None and got.v == want, (key, got, want)
            print(f"\nacknowledged put p50: two replicas {p50_two:.2f} ms, one {p50_one:.2f} ms "
                  f"(ratio {p50_two / p50_one:.2f}x)")

    try:
        run(main(), 240)
    except BaseException:
        print(cell.logs()[-6000:])
        raise
    # bb-a's own file holds every acknowledged value too (what it pulled is committed, not only in memory).
    cell.procs["bb-a"].stop()
    for key, want in acked.items():
        assert stored_value(db_of(cell, "bb-a"), key) == want.model_dump_json().encode(), key
    assert "synced" in cell.procs["bb-a"].log()


def test_a_starting_replica_pulls_before_it_serves_on_the_memory_bus() -> None:
    """The same protocol on the in-process memory bus (fast): bb-b starts after bb-a stored values and
    answers a get at once; a replica that serves refuses an entry from a larger id (the fence)."""
    from blackboard.memory import memory_blackboard
    from blackboard.replica import ReplicaEntry, ReplicaReply, Replicate
    from bus.memory import MemoryNetwork

    async def main() -> None:
        net = MemoryNetwork()
        async with memory_blackboard(net, "demo", server_id="bb-a") as a, net.bus("demo") as bus:
            bb = Blackboard(bus)
            key = bus.keys.state("order", "O1")
            await bb.put_acked(key, order_state(1, 1.0))
            async with memory_blackboard(net, "demo", server_id="bb-b") as b:
                assert b.store.get(key) is not None  # pulled before it served
                await bus.wait_alive([bus.keys.alive("blackboard", "bb-b")], timeout_s=5)
                for _ in range(100):
                    if "bb-b" in a.peers:
                        break
                    await asyncio.sleep(0.01)
                ts = await bb.put_acked(key, order_state(1, 2.0))
                assert b.store.get(key) is not None and b.store.get(key).ts == ts  # type: ignore[union-attr]
                # bb-b pretending to be the primary: bb-a (smaller id, serving) refuses its entry.
                body = encode(Replicate(sender="bb-z", entries=[ReplicaEntry(key=key, value="{}", ts="1/1")]))
                raws = await bus.query_raw(bus.keys.blackboard_replica("bb-a"), payload=body, timeout_s=2)
                (rep,) = [ReplicaReply.model_validate_json(r.payload) for r in raws if not isinstance(r, str)]
                assert rep.outcome == "refused"

    run(main(), 60)
