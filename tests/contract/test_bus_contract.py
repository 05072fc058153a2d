"""One contract, two buses: every test runs on real zenoh (client sessions through a router over
loopback TCP) and on the memory bus, with the same assertions, so the two cannot drift apart."""

from __future__ import annotations

import asyncio
import re
import time
from collections.abc import Callable

import pytest
import zenoh

from blackboard.client import Blackboard
from blackboard.memory import serving_blackboard
from bus.messages import AwardReply, OrderState, Posture, RobotCmd, TaskRecord
from bus.protocol import Request
from bus.samples import ts_order
from fabcore.errors import BlackboardError, BusClosed, BusError, BusTimeout, KeyExprError
from tests.conftest import run
from tests.contract.conftest import Impl

TS_FORMAT = re.compile(r"^\d+/[0-9a-f]{1,32}$")


def posture(k: int, robot: str = "R1") -> Posture:
    return Posture(robot_id=robot, k=k, t_s=k * 0.1, x_m=float(k), y_m=0.0, yaw_rad=0.0, v_mps=0.0,
                   omega_radps=0.0)


def order_state(i: int, status: str = "running") -> OrderState:
    return OrderState(order_id=f"O{i}", status=status, quantity=1, budget=10.0, t_s=float(i))  # type: ignore[arg-type]


async def drain_alive(watch: object, timeout_s: float) -> list[tuple[str, bool]]:
    """Every liveliness change that arrives within ``timeout_s`` of the previous one."""
    out: list[tuple[str, bool]] = []
    while True:
        try:
            async with asyncio.timeout(timeout_s):
                out.append(await watch.__anext__())  # type: ignore[attr-defined]
        except TimeoutError:
            return out


# --- pub/sub ---------------------------------------------------------------------------------
def test_fifo_keeps_every_sample_in_order_and_latest_the_newest_per_key(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            fifo = b.subscribe(b.keys.all_robots("posture"), mode="fifo")
            latest = b.subscribe(b.keys.all_robots("posture"), mode="latest")
            await net.settle()
            for k in range(30):
                a.put(a.keys.posture("R1"), posture(k), block=True)
                a.put(a.keys.posture("R2"), posture(k, "R2"), block=True)
            got = [(await fifo.next(5)).v for _ in range(60)]
            assert [p.k for p in got if p.robot_id == "R1"] == list(range(30))
            assert [p.k for p in got if p.robot_id == "R2"] == list(range(30))
            await asyncio.sleep(0.3)  # everything arrived: the latest view holds one sample per key
            first, second = await latest.next(5), await latest.next(5)
            assert (first.v.robot_id, first.v.k) == ("R1", 29)  # the oldest key first
            assert (second.v.robot_id, second.v.k) == ("R2", 29)
            assert latest.pending() == 0 and latest.received == 60 and latest.superseded == 58
            with pytest.raises(BusTimeout):
                await latest.next(0.05)

    run(main(), 60)


def test_wildcards_match_as_zenoh_matches_them(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            deep = b.subscribe_raw("fab/t/**")
            await net.settle()
            for key in ("fab/t/robot/R1/posture", "fab/t/robot/R1/x/posture", "fab/t/@blackboard/put",
                        "fab/t/robot/*/posture", "fab/u/robot/R1/posture"):
                a.put(key, b"{}", block=True)
            a.put("fab/t/end", b"{}", block=True)  # the marker: the last sample
            seen: list[str] = []
            while not seen or seen[-1] != "fab/t/end":
                seen.append((await asyncio.wait_for(deep.next_raw(), 5)).key)
            # ** spans chunks but never a verbatim @ chunk; a put on a wildcard reaches what it intersects
            assert seen == ["fab/t/robot/R1/posture", "fab/t/robot/R1/x/posture", "fab/t/robot/*/posture",
                            "fab/t/end"]

    run(main(), 60)


def test_a_wildcard_subscription_gets_one_key_per_chunk_only(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            one = b.subscribe_raw("fab/t/robot/*/posture")
            await net.settle()
            a.put("fab/t/robot/R1/x/posture", b"{}", block=True)
            a.put("fab/t/robot/R1/posture", b"{}", block=True)
            a.put("fab/t/robot/*/posture", b"{}", block=True)
            keys = [(await asyncio.wait_for(one.next_raw(), 5)).key for _ in range(2)]
            assert keys == ["fab/t/robot/R1/posture", "fab/t/robot/*/posture"]
            await asyncio.sleep(0.2)
            assert one.pending() == 0

    run(main(), 60)


def test_deletes_reach_only_subscriptions_that_ask_for_them(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            key = a.keys.posture("R1")
            plain = b.subscribe(key, mode="fifo")
            with_deletes = b.subscribe(key, mode="fifo", include_deletes=True)
            raw = b.subscribe_raw(key)
            await net.settle()
            a.put(key, posture(1), block=True)
            a.delete(key)
            a.put(key, posture(2), block=True)
            assert [(await plain.next(5)).v.k for _ in range(2)] == [1, 2]
            got = [await with_deletes.next(5) for _ in range(3)]
            assert [g.deleted for g in got] == [False, True, False]
            assert got[1].value is None and got[1].key == key and got[1].timestamp
            with pytest.raises(BusError):
                _ = got[1].v
            raws = [await asyncio.wait_for(raw.next_raw(), 5) for _ in range(3)]
            assert [r.deleted for r in raws] == [False, True, False] and raws[1].payload == b""
            # "latest": a delete supersedes the pending value of its key
            latest = b.subscribe(key, mode="latest", include_deletes=True)
            await net.settle()
            a.put(key, posture(3), block=True)
            a.delete(key)
            await asyncio.sleep(0.3)
            last = await latest.next(5)
            assert last.deleted and latest.pending() == 0

    run(main(), 60)


def test_an_invalid_payload_is_counted_and_skipped(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            key = a.keys.posture("R1")
            sub = b.subscribe(key, mode="fifo")
            await net.settle()
            a.put(key, b"{garbage", block=True)
            a.put(key, b'{"schema_version": 1, "robot_id": 5}', block=True)
            a.put(key, posture(7), block=True)
            assert (await sub.next(5)).v.k == 7
            assert b.invalid[key] == 2 and b.invalid_total == 2 and a.invalid_total == 0

    run(main(), 60)


def test_a_payload_naming_another_id_than_its_key_is_dropped(impl: Impl) -> None:
    """Payloads cannot lie: a posture of R1 put under R2's key never reaches R2's subscribers (counted)."""

    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            key = a.keys.posture("R2")
            sub = b.subscribe(key, mode="fifo")
            await net.settle()
            forged = posture(3).model_copy(update={"robot_id": "R1"})
            a.put(key, forged, block=True)
            a.put(key, posture(4).model_copy(update={"robot_id": "R2"}), block=True)
            got = (await sub.next(5)).v
            assert got.robot_id == "R2" and got.k == 4
            assert b.invalid[key] == 1

    run(main(), 60)


def test_a_typed_key_gives_its_model_and_refuses_another(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            key = a.keys.posture("R1")
            with pytest.raises(TypeError, match="Posture"):
                b.subscribe(key, RobotCmd)
            with pytest.raises(TypeError, match="carries no model"):
                b.subscribe(b.keys.all_events())  # type: ignore[call-overload]
            with pytest.raises(TypeError, match="RobotCmd"):
                a.put(key, RobotCmd(robot_id="R1", k=0, v_mps=0.0, omega_radps=0.0, active=True))
            sub = b.subscribe(key, Posture, mode="fifo")  # the same model, explicitly: accepted
            await net.settle()
            a.put(key, posture(4), block=True)
            assert (await sub.next(5)).v == posture(4)

    run(main(), 60)


# --- timestamps ------------------------------------------------------------------------------
def test_timestamps_increase_strictly_and_travel_with_the_sample(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            stamps = [a.new_timestamp() for _ in range(500)]
            assert all(TS_FORMAT.match(t) for t in stamps)
            orders = [ts_order(t) for t in stamps]
            assert orders == sorted(orders) and len(set(stamps)) == len(stamps)
            assert len({t.split("/")[1] for t in stamps}) == 1  # one id per bus
            assert a.new_timestamp().split("/")[1] != b.new_timestamp().split("/")[1]
            key = a.keys.posture("R1")
            sub = b.subscribe(key, mode="fifo")
            raw = b.subscribe_raw(key)
            await net.settle()
            ts1 = a.put(key, posture(1), block=True)
            got = await sub.next(5)
            assert got.timestamp == ts1 and ts_order(ts1) > orders[-1]
            assert (await asyncio.wait_for(raw.next_raw(), 5)).timestamp == ts1
            ts2 = b.put(key, posture(2), block=True)  # written after b saw ts1: ordered after it
            assert ts_order(ts2) > ts_order(ts1)

    run(main(), 60)


def test_a_stored_timestamp_travels_with_the_sample(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            key = a.keys.state("order", "O1")
            sub = b.subscribe(key, mode="fifo")
            raw = b.subscribe_raw(key)
            await net.settle()
            stored = "123456789/abcdef"
            assert a.put(key, order_state(1), stored_timestamp=stored) == stored
            got = await sub.next(5)
            assert got.timestamp == stored and got.v == order_state(1)
            assert (await asyncio.wait_for(raw.next_raw(), 5)).timestamp == stored

    run(main(), 60)


def test_remote_only_keeps_a_sample_away_from_the_writers_own_subscriptions(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            key = a.keys.posture("R1")
            own = a.subscribe(key, mode="fifo")
            other = b.subscribe(key, mode="fifo")
            await net.settle()
            ts = a.put(key, posture(1), remote_only=True)
            assert TS_FORMAT.match(ts)
            a.put(key, posture(2), block=True)
            assert [(await other.next(5)).v.k for _ in range(2)] == [1, 2]
            assert (await own.next(5)).v.k == 2  # 1 never reached the writer's own subscription
            assert own.pending() == 0

    run(main(), 60)


# --- queries ---------------------------------------------------------------------------------
def test_a_query_returns_as_soon_as_every_queryable_answered(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            async def answer(req: Request) -> None:
                await asyncio.sleep(0.01)  # a real coroutine
                req.reply(req.key_expr, AwardReply(auction_id=req.parameters, bidder="R1", accepted=True))

            a.serve(a.keys.award("robot", "R1"), answer)
            b.serve(b.keys.award("robot", "R2"), answer)  # the querier's own queryable is reached too
            await net.settle()
            t0 = time.monotonic()
            replies = await b.query(b.keys.all_robots("award") + "?A7", AwardReply, timeout_s=5.0)
            assert time.monotonic() - t0 < 2.0, "the query waited for its timeout instead of finishing"
            assert [r.key for r in replies] == ["fab/t/robot/*/award"] * 2  # the query's key expression
            assert [r.v.auction_id for r in replies] == ["A7", "A7"]  # the selector's parameters
            assert all(r.timestamp is None for r in replies)  # a reply has no timestamp unless given
            one = await b.query(b.keys.award("robot", "R1"), timeout_s=5.0)  # the model from the typed key
            assert [r.key for r in one] == [b.keys.award("robot", "R1")]

    run(main(), 60)


def test_a_query_without_queryable_returns_at_once_and_a_slow_one_at_the_timeout(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            t0 = time.monotonic()
            assert await b.query_raw("fab/t/robot/R9/bid", timeout_s=5.0) == []
            assert time.monotonic() - t0 < 1.0

            async def slow(req: Request) -> None:
                await asyncio.sleep(3.0)
                req.reply(req.key_expr, b"{}")

            a.serve("fab/t/robot/R1/bid", slow)
            await net.settle()
            t0 = time.monotonic()
            raw = await b.query_raw("fab/t/robot/R1/bid", timeout_s=0.5)
            assert 0.4 < time.monotonic() - t0 < 2.0
            assert raw and all(r == "Timeout" for r in raw)  # the unfinished queryable: an error reply
            assert await b.query("fab/t/robot/R1/bid", Posture, timeout_s=0.3) == []

    run(main(), 60)


def test_errors_become_error_replies_and_the_queryable_keeps_serving(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            calls: list[str] = []

            async def answer(req: Request) -> None:
                cmd = req.decode(RobotCmd)  # PayloadError for a bad payload: an error reply
                calls.append(req.key_expr)
                if cmd.k == 13:
                    raise RuntimeError("boom")
                if cmd.k == 14:
                    req.reply("fab/t/robot/R2/bid", b"{}")  # outside the query's key expression
                req.reply(req.key_expr, posture(cmd.k))

            a.serve("fab/t/robot/R1/bid", answer)
            await net.settle()
            key = "fab/t/robot/R1/bid"

            def cmd(k: int) -> RobotCmd:
                return RobotCmd(robot_id="R1", k=k, v_mps=0.0, omega_radps=0.0, active=True)

            raw = await b.query_raw(key, payload=cmd(13), timeout_s=2)
            assert len(raw) == 1 and isinstance(raw[0], str) and "RuntimeError: boom" in raw[0]
            raw = await b.query_raw(key, payload=b"nope", timeout_s=2)
            assert len(raw) == 1 and isinstance(raw[0], str) and "invalid payload" in raw[0]
            assert a.invalid[key] == 1
            raw = await b.query_raw(key, timeout_s=2)
            assert isinstance(raw[0], str) and "no payload" in raw[0]
            raw = await b.query_raw(key, payload=cmd(14), timeout_s=2)
            assert len(raw) == 1 and isinstance(raw[0], str) and "KeyExprError" in raw[0]
            assert "intersect" in raw[0]
            assert await b.query(key, Posture, payload=cmd(13), timeout_s=2) == []  # errors dropped
            replies = await b.query(key, Posture, payload=cmd(42), timeout_s=2)
            assert [r.v.k for r in replies] == [42]
            assert calls == [key] * 4

    run(main(), 60)


def test_replies_carry_values_deletes_and_stored_timestamps(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            async def answer(req: Request) -> None:
                req.reply("fab/t/robot/R1/posture", posture(1), timestamp="77/ab")
                req.reply("fab/t/robot/R2/posture", b"not json")
                req.reply_delete("fab/t/robot/R3/posture")

            a.serve("fab/t/robot/*/posture", answer)
            await net.settle()
            raw = await b.query_raw("fab/t/robot/*/posture", timeout_s=2)
            assert [(r.key, r.deleted, r.timestamp) for r in raw if not isinstance(r, str)] == [
                ("fab/t/robot/R1/posture", False, "77/ab"), ("fab/t/robot/R2/posture", False, None),
                ("fab/t/robot/R3/posture", True, None)]
            got = await b.query(b.keys.all_robots("posture"), timeout_s=2)
            assert [(r.key, r.v.k, r.timestamp) for r in got] == [("fab/t/robot/R1/posture", 1, "77/ab")]
            assert b.invalid["fab/t/robot/R2/posture"] == 1

    run(main(), 60)


# --- liveliness ------------------------------------------------------------------------------
def test_liveliness_tokens_appear_and_vanish(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as b:
            watch = b.watch_alive(b.keys.all_alive("robot"))
            async with net.bus() as a:
                tok = a.declare_token(a.keys.alive("robot", "R1"))
                assert await asyncio.wait_for(watch.__anext__(), 5) == ("fab/t/alive/robot/R1", True)
                await net.settle()  # zenoh's liveliness get may miss a token that appeared just now
                assert await b.alive(b.keys.all_alive("robot")) == {"fab/t/alive/robot/R1"}
                assert await a.alive(a.keys.all_alive("robot")) == {"fab/t/alive/robot/R1"}  # its own too
                tok.undeclare()
                tok.undeclare()  # idempotent
                assert await asyncio.wait_for(watch.__anext__(), 5) == ("fab/t/alive/robot/R1", False)
                a.declare_token(a.keys.alive("robot", "R2"))
                a.declare_token(a.keys.alive("machine", "M1"))  # not under the watched selector
                assert await asyncio.wait_for(watch.__anext__(), 5) == ("fab/t/alive/robot/R2", True)
            # the bus closed: its tokens vanish
            assert await asyncio.wait_for(watch.__anext__(), 5) == ("fab/t/alive/robot/R2", False)
            await net.settle()
            left = await b.alive(b.keys.all_alive())
            assert not any(k.startswith(("fab/t/alive/robot/", "fab/t/alive/machine/")) for k in left), left
            watch.close()
            with pytest.raises(StopAsyncIteration):
                await watch.__anext__()

    run(main(), 60)


def test_watch_alive_with_history_replays_the_live_tokens_first(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            a.declare_token(a.keys.alive("robot", "R1"))
            a.declare_token(a.keys.alive("robot", "R2"))
            await b.wait_alive([b.keys.alive("robot", "R1"), b.keys.alive("robot", "R2")], timeout_s=5)
            replayed = b.watch_alive(b.keys.all_alive("robot"))
            first = [await asyncio.wait_for(replayed.__anext__(), 5) for _ in range(2)]
            assert sorted(first) == [("fab/t/alive/robot/R1", True), ("fab/t/alive/robot/R2", True)]
            fresh = b.watch_alive(b.keys.all_alive("robot"), history=False)
            assert await drain_alive(fresh, 0.3) == []

    run(main(), 60)


def test_wait_alive_names_the_missing_tokens_when_it_times_out(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a, net.bus() as b:
            a.declare_token(a.keys.alive("robot", "R1"))
            t0 = time.monotonic()
            with pytest.raises(BusTimeout, match="R7"):
                await b.wait_alive([b.keys.alive("robot", "R1"), b.keys.alive("robot", "R7")], timeout_s=0.5)
            assert time.monotonic() - t0 < 2.0
            await b.wait_alive([b.keys.alive("robot", "R1")], timeout_s=5)

    run(main(), 60)


# --- closing ---------------------------------------------------------------------------------
def test_closing_a_bus_ends_its_subscriptions_and_removes_its_queryables(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a:
            async with net.bus() as b:
                sub = b.subscribe(b.keys.posture("R1"))

                async def answer(req: Request) -> None:
                    req.reply(req.key_expr, posture(1))

                b.serve("fab/t/robot/R1/bid", answer)
                waiting = asyncio.ensure_future(sub.__anext__())
                await net.settle()
                assert len(await a.query_raw("fab/t/robot/R1/bid", timeout_s=2)) == 1
            with pytest.raises(StopAsyncIteration):
                await asyncio.wait_for(waiting, 5)
            await net.settle()
            assert await a.query_raw("fab/t/robot/R1/bid", timeout_s=2) == []

    run(main(), 60)


def test_a_closed_bus_raises_bus_closed_never_a_transport_error(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net:
            async with net.bus() as a:
                tok = a.declare_token(a.keys.alive("robot", "R1"))
            await a.close()  # idempotent
            key = a.keys.posture("R1")
            calls: dict[str, Callable[[], object]] = {
                "put": lambda: a.put(key, posture(1)),
                "delete": lambda: a.delete(key),
                "subscribe": lambda: a.subscribe(key),
                "subscribe_raw": lambda: a.subscribe_raw(key),
                "serve": lambda: a.serve(key, _never),
                "declare_token": lambda: a.declare_token(a.keys.alive("robot", "R2")),
                "watch_alive": lambda: a.watch_alive(a.keys.all_alive()),
                "new_timestamp": a.new_timestamp,
            }
            for what, call in calls.items():
                with pytest.raises(BusClosed):
                    call()
                    pytest.fail(f"{what} on a closed bus did not raise")
            with pytest.raises(BusClosed):
                await a.query_raw("fab/t/robot/R1/bid")
            with pytest.raises(BusClosed):
                await a.query(key)
            with pytest.raises(BusClosed):
                await a.alive(a.keys.all_alive())
            tok.undeclare()  # after close: a no-op, not an error

    run(main(), 60)


def test_a_malformed_key_expression_is_a_key_expr_error_everywhere(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as a:
            bad = "fab/t//posture"
            calls: dict[str, Callable[[], object]] = {
                "put": lambda: a.put(bad, b"{}"),
                "delete": lambda: a.delete(bad),
                "subscribe": lambda: a.subscribe(bad, Posture),
                "subscribe_raw": lambda: a.subscribe_raw("fab/t/**/**"),
                "serve": lambda: a.serve(bad, _never),
                "declare_token": lambda: a.declare_token(bad),
                "watch_alive": lambda: a.watch_alive(bad),
            }
            for what, call in calls.items():
                try:
                    call()
                except KeyExprError:
                    continue
                except zenoh.ZError as err:  # pragma: no cover - the failure this test exists for
                    pytest.fail(f"{what}: zenoh's error escaped the bus: {err}")
                pytest.fail(f"{what} accepted {bad!r}")
            with pytest.raises(KeyExprError):
                await a.query_raw(bad)
            a.put("fab/t/ok", b"{}")  # the bus is still usable

    run(main(), 60)


async def _never(req: Request) -> None:
    raise AssertionError("never called")


# --- the blackboard on the bus ----------------------------------------------------------------
def test_the_blackboard_serves_acknowledged_writes_gets_and_watches(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as bb_bus, serving_blackboard(bb_bus) as server, \
                net.bus() as w, net.bus() as r:
            await r.wait_alive([r.keys.alive("blackboard", "bb")], timeout_s=10)
            await w.wait_alive([w.keys.alive("blackboard", "bb")], timeout_s=10)
            bw, br = Blackboard(w), Blackboard(r)
            key = w.keys.task("T1")
            rec = TaskRecord(task_id="T1", kind="transport", order_id="O1", part=0, status="open")
            ts = await bw.put_acked(key, rec)
            got = await br.get(r.keys.task("T1"))  # the model from the typed key
            assert got is not None and got.v == rec and got.timestamp == ts
            assert await br.get(r.keys.task("T2")) is None
            for i in range(3):
                await bw.put_acked(w.keys.state("order", f"O{i}"), order_state(i))
            many = await br.get_many(r.keys.all_states("order"))
            assert sorted(many) == [f"fab/t/order/O{i}/state" for i in range(3)]
            assert all(m.timestamp for m in many.values())

            seen: list[str] = []

            async def consume() -> None:
                async for rec_ in br.watch(r.keys.all_states("order")):
                    seen.append(f"{rec_.v.order_id}:{rec_.v.status}")
                    if len(seen) == 5:
                        return

            task = asyncio.create_task(consume())
            while len(seen) < 3:
                await asyncio.sleep(0.01)
            await bw.put_acked(w.keys.state("order", "O1"), order_state(1, "done"))
            await bw.put_acked(w.keys.state("order", "O9"), order_state(9))
            await asyncio.wait_for(task, 10)
            assert sorted(seen[:3]) == ["O0:running", "O1:running", "O2:running"]
            assert seen[3:] == ["O1:done", "O9:running"]  # no gap, no repeat

            # a plain put is stored too; a delete removes it; refused writes name the reason
            bw.put(w.keys.state("order", "O5"), order_state(5))
            for _ in range(200):
                if await br.get(r.keys.state("order", "O5")) is not None:
                    break
                await asyncio.sleep(0.02)
            assert (got5 := await br.get(r.keys.state("order", "O5"))) is not None and got5.v == order_state(5)
            bw.delete(w.keys.state("order", "O5"))
            for _ in range(200):
                if await br.get(r.keys.state("order", "O5")) is None:
                    break
                await asyncio.sleep(0.02)
            assert await br.get(r.keys.state("order", "O5")) is None
            with pytest.raises(BlackboardError, match="not stored"):
                await bw.put_acked(str(w.keys.cmd("R1")), RobotCmd(robot_id="R1", k=0, v_mps=0.0,
                                                                 omega_radps=0.0, active=True))
            with pytest.raises(BlackboardError, match="schema"):
                await bw.put_acked(str(w.keys.task("T3")), order_state(3))
            with pytest.raises(TypeError):
                await bw.put_acked(w.keys.task("T3"), order_state(3))
            assert server.stats().acked_puts == 6 and server.stats().invalid_by_reason == {"schema": 1}

    run(main(), 90)


def test_an_acknowledged_put_with_no_blackboard_times_out(impl: Impl) -> None:
    async def main() -> None:
        async with impl.network() as net, net.bus() as w:
            rec = TaskRecord(task_id="T1", kind="transport", order_id="O1", part=0, status="open")
            t0 = time.monotonic()
            with pytest.raises(BusTimeout, match="T1"):
                await Blackboard(w).put_acked(w.keys.task("T1"), rec, attempt_timeout_s=0.1, deadline_s=0.5)
            assert time.monotonic() - t0 < 3.0

    run(main(), 60)
