"""Router and blackboard as real processes on loopback TCP; clients in this test process."""

from __future__ import annotations

import asyncio
import json
import math
import os
import subprocess
import sys
import time

import pytest

from blackboard.client import Blackboard
from bus.bridge import Bus
from bus.messages import BlackboardStats, OrderState, Posture, TaskRecord
from bus.runtime import EXIT_CRASHED
from bus.samples import ts_order
from fabcore.errors import BlackboardError
from tests.conftest import REPO, Cell, run

pytestmark = pytest.mark.multiprocess


def order_state(i: int, status: str = "running") -> OrderState:
    return OrderState(order_id=f"O{i}", status=status, quantity=1, budget=10.0, t_s=float(i))  # type: ignore[arg-type]


async def stats(bus: Bus) -> BlackboardStats:
    (r,) = await bus.query(bus.keys.blackboard_stats(), BlackboardStats, timeout_s=2)
    return r.v


def test_write_through_one_client_read_through_another_and_zenoh_cli(cell_bb: Cell) -> None:
    async def main() -> None:
        async with Bus.open(cell_bb.settings()) as w, Bus.open(cell_bb.settings()) as r:
            bw, br = Blackboard(w), Blackboard(r)
            await bw.put_acked(w.keys.state("order", "O1"), order_state(1))
            got = await br.get(r.keys.state("order", "O1"), OrderState)
            assert got is not None and got.v == order_state(1) and got.timestamp
            # A newer acknowledged write wins; the reply carries the stored timestamp.
            ts2 = await bw.put_acked(w.keys.state("order", "O1"), order_state(1, "done"))
            got = await br.get(r.keys.state("order", "O1"), OrderState)
            assert got is not None and got.v.status == "done" and got.timestamp == ts2
            w.delete(w.keys.state("order", "O1"))
            for _ in range(100):
                if await br.get(r.keys.state("order", "O1"), OrderState) is None:
                    break
                await asyncio.sleep(0.02)
            assert await br.get(r.keys.state("order", "O1"), OrderState) is None
            await bw.put_acked(w.keys.state("order", "O2"), order_state(2))

    run(main())
    out = subprocess.run(
        [os.path.join(os.path.dirname(sys.executable), "zenoh"), "--mode", "client", "--connect",
         cell_bb.endpoint, "get", "--decoder", "text", "--line", "{key} {value}", "-s", "fab/test/**"],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("fab/test/order/O2/state ")
    assert json.loads(lines[0].split(" ", 1)[1])["order_id"] == "O2"


def test_watch_gives_current_values_then_changes_without_gap(cell_bb: Cell) -> None:
    async def main() -> None:
        async with Bus.open(cell_bb.settings()) as w, Bus.open(cell_bb.settings()) as r:
            bw, br = Blackboard(w), Blackboard(r)
            for i in range(3):
                await bw.put_acked(w.keys.state("order", f"O{i}"), order_state(i))
            seen: list[str] = []

            async def consume() -> None:
                async for rec in br.watch(r.keys.all_states("order"), OrderState):
                    seen.append(f"{rec.v.order_id}:{rec.v.status}")
                    if len(seen) == 5:
                        return

            task = asyncio.create_task(consume())
            while len(seen) < 3:
                await asyncio.sleep(0.01)
            await bw.put_acked(w.keys.state("order", "O1"), order_state(1, "done"))
            await bw.put_acked(w.keys.state("order", "O9"), order_state(9))
            await asyncio.wait_for(task, 10)
            assert sorted(seen[:3]) == ["O0:running", "O1:running", "O2:running"]
            assert seen[3:] == ["O1:done", "O9:running"]

    run(main())


def test_older_write_never_replaces_a_newer_one(cell_bb: Cell) -> None:
    """Acknowledged writes are stamped by the blackboard (so they are ordered by their arrival there); a plain
    put replayed with an older timestamp never replaces what is stored."""
    async def main() -> None:
        async with Bus.open(cell_bb.settings()) as w:
            bb = Blackboard(w)
            key = w.keys.state("order", "O5")
            old_ts = w.new_timestamp()
            v_done = await bb.put_acked(key, order_state(5, "done"))
            assert ts_order(v_done) > ts_order(old_ts)
            w.put(key, order_state(5, "waiting"), stored_timestamp=old_ts)  # the replay
            await asyncio.sleep(0.5)
            got = await bb.get(key, OrderState)
            assert got is not None and got.v.status == "done" and got.timestamp == v_done

    run(main())


def test_malformed_payloads_are_counted_and_good_keys_still_served(cell_bb: Cell) -> None:
    async def main() -> None:
        async with Bus.open(cell_bb.settings()) as w:
            bb = Blackboard(w)
            await bb.put_acked(w.keys.state("order", "O1"), order_state(1))
            before = await stats(w)
            good = json.loads(Posture(robot_id="R1", k=0, t_s=0, x_m=0, y_m=0, yaw_rad=0, v_mps=0,
                                      omega_radps=0).model_dump_json())
            junk: list[bytes] = []
            for i in range(20):
                junk.append(b"{not json " + str(i).encode())
                junk.append(json.dumps({**good, "schema_version": 99}).encode())
                junk.append(json.dumps({**good, "x_m": "far"}).encode())
                junk.append(json.dumps({**good, "y_m": math.nan}).encode())  # emits NaN literal
                junk.append(os.urandom(1024 * 1024) if i == 0 else b"\xff\xfe" + os.urandom(64))
            assert len(junk) == 100
            for j in junk:
                w.put(w.keys.posture("R1"), j, block=True)
            for _ in range(200):
                s = await stats(w)
                if s.invalid - before.invalid >= 100:
                    break
                await asyncio.sleep(0.05)
            assert s.invalid - before.invalid == 100, s
            assert set(s.invalid_by_reason) <= {"not_json", "schema", "too_large"}
            got = await bb.get(w.keys.state("order", "O1"), OrderState)
            assert got is not None and got.v.order_id == "O1"
            assert await bb.get(w.keys.posture("R1"), Posture) is None
            # A wildcard put is refused; an invalid acknowledged put is refused with a reason.
            w.put("fab/test/order/*/state", order_state(3), block=True)
            wrong = Posture(robot_id="R1", k=0, t_s=0, x_m=0, y_m=0, yaw_rad=0, v_mps=0, omega_radps=0)
            with pytest.raises(TypeError, match="OrderState"):  # the typed key refuses it before it leaves
                await bb.put_acked(w.keys.state("order", "O1"), wrong)
            with pytest.raises(BlackboardError, match=r"schema|OrderState|refused"):  # the plain key: the server
                await bb.put_acked(str(w.keys.state("order", "O1")), wrong)
            for _ in range(100):
                s = await stats(w)
                if s.refused >= 1:
                    break
                await asyncio.sleep(0.05)
            assert s.refused >= 1

    run(main())
    assert cell_bb.procs["blackboard"].popen is not None and cell_bb.procs["blackboard"].popen.poll() is None


@pytest.mark.slow
def test_kill_9_mid_stream_of_1000_acked_writes_loses_none(cell: Cell) -> None:
    db = cell.tmp / "durable.sqlite3"
    cell.start_blackboard(db)
    acked: list[int] = []

    async def main() -> None:
        async with Bus.open(cell.settings()) as w:
            await cell.wait_alive(w, ("blackboard", "bb"))
            bb = Blackboard(w)

            async def writer() -> None:
                for i in range(1000):
                    rec = TaskRecord(task_id=f"T{i}", kind="transport", order_id="O1", part=i, status="open")
                    await bb.put_acked(w.keys.task(f"T{i}"), rec, attempt_timeout_s=0.3, deadline_s=60)
                    acked.append(i)

            async def killer() -> None:
                while len(acked) < 300:
                    await asyncio.sleep(0.005)
                cell.procs["blackboard"].kill9()
                killed_at = len(acked)
                await asyncio.sleep(0.5)
                assert len(acked) <= killed_at + 1, "writes were acknowledged while the blackboard was dead"
                cell.start_blackboard(db)

            await asyncio.gather(writer(), killer())
            assert acked == list(range(1000))
            got = await bb.get_many(w.keys.all_tasks(), TaskRecord)
            assert len(got) == 1000
            assert {r.v.part for r in got.values()} == set(range(1000))

    t0 = time.monotonic()
    run(main(), 180)
    assert time.monotonic() - t0 < 180


def test_uncaught_exception_exits_within_2s_and_token_vanishes(cell: Cell) -> None:
    async def main() -> None:
        async with Bus.open(cell.settings()) as bus:
            watch = bus.watch_alive(bus.keys.all_alive("robot"))
            proc = subprocess.Popen([sys.executable, str(REPO / "tests" / "multiprocess" / "crasher.py"),
                                     cell.endpoint, cell.site, "1.0"], cwd=REPO,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            key, alive = await asyncio.wait_for(watch.__anext__(), 30)
            assert alive and key.endswith("/crasher")
            t_crash = time.monotonic() + 1.0  # the crasher raises 1 s after declaring its token
            key, alive = await asyncio.wait_for(watch.__anext__(), 10)
            t_gone = time.monotonic()
            assert not alive
            out_b, _ = await asyncio.to_thread(proc.communicate, None, 10)
            code = proc.returncode
            t_exit = time.monotonic()
            out = out_b.decode()
            assert code == EXIT_CRASHED, out
            assert "deliberate crash" in out
            assert t_exit - t_crash < 2.0, f"exit took {t_exit - t_crash:.2f} s after the exception"
            assert t_gone - t_crash < 2.0

    run(main())
