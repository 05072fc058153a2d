"""The zenoh<->asyncio bridge, on real zenoh peer sessions over loopback (no router needed)."""

from __future__ import annotations

import asyncio
import time

from bus.bridge import Request
from bus.messages import Posture, RobotCmd
from tests.conftest import peer_pair, run


def posture(k: int, robot: str = "R1") -> Posture:
    return Posture(robot_id=robot, k=k, t_s=k * 0.1, x_m=float(k), y_m=0.0, yaw_rad=0.0, v_mps=0.0,
                   omega_radps=0.0)


pair = peer_pair


async def settle(sub_ready: float = 0.2) -> None:
    await asyncio.sleep(sub_ready)  # subscriber declaration propagation across sessions


def test_fifo_delivers_every_sample_in_order_and_latest_keeps_newest_per_key() -> None:
    async def main() -> None:
        async with pair() as (a, b):
            fifo = b.subscribe(b.keys.all_robots("posture"), Posture, mode="fifo")
            latest = b.subscribe(b.keys.all_robots("posture"), Posture, mode="latest")
            await settle()
            for k in range(50):
                a.put(a.keys.posture("R1"), posture(k), block=True)
                a.put(a.keys.posture("R2"), posture(k, "R2"), block=True)
            got = [(await fifo.next(5)).v for _ in range(100)]
            assert [p.k for p in got if p.robot_id == "R1"] == list(range(50))
            await asyncio.sleep(0.3)  # let everything arrive, then read the latest view
            first = await latest.next(5)
            second = await latest.next(5)
            assert {first.v.robot_id, second.v.robot_id} == {"R1", "R2"}
            assert first.v.k == 49 and second.v.k == 49
            assert latest.pending() == 0 and latest.superseded >= 90

    run(main(), 60)


def test_invalid_payload_is_counted_and_dropped_and_the_subscription_goes_on() -> None:
    async def main() -> None:
        async with pair() as (a, b):
            sub = b.subscribe(b.keys.posture("R1"), Posture, mode="fifo")
            await settle()
            a.put(a.keys.posture("R1"), b"{garbage", block=True)
            a.put(a.keys.posture("R1"), b'{"schema_version": 1, "robot_id": 5}', block=True)
            a.put(a.keys.posture("R1"), posture(7), block=True)
            got = await sub.next(5)
            assert got.v.k == 7
            assert b.invalid[b.keys.posture("R1")] == 2

    run(main(), 60)


def test_query_reaches_a_coroutine_handler_and_errors_become_error_replies() -> None:
    async def main() -> None:
        async with pair() as (a, b):
            async def answer(req: Request) -> None:
                cmd = req.decode(RobotCmd)
                await asyncio.sleep(0.01)  # a real coroutine: awaits inside the handler
                req.reply(req.key_expr, posture(cmd.k))

            async def broken(req: Request) -> None:
                raise RuntimeError("boom")

            a.serve(a.keys.bid("robot", "R1"), answer)
            a.serve(a.keys.bid("robot", "R2"), broken)
            await settle()
            cmd = RobotCmd(robot_id="R1", k=42, v_mps=0.0, omega_radps=0.0)
            # str(): the plain key, which carries no model (a bid key's replies are BidReply)
            replies = await b.query(str(b.keys.bid("robot", "R1")), Posture, payload=cmd, timeout_s=2)
            assert [r.v.k for r in replies] == [42]
            raw = await b.query_raw(b.keys.bid("robot", "R2"), payload=cmd, timeout_s=2)
            assert len(raw) == 1 and isinstance(raw[0], str) and "boom" in raw[0]
            # A malformed query payload is an error reply too; the queryable keeps serving.
            raw = await b.query_raw(b.keys.bid("robot", "R1"), payload=b"nope", timeout_s=2)
            assert isinstance(raw[0], str) and "invalid payload" in raw[0]
            replies = await b.query(str(b.keys.bid("robot", "R1")), Posture, payload=cmd, timeout_s=2)
            assert len(replies) == 1

    run(main(), 60)


def test_query_returns_as_soon_as_every_queryable_answered() -> None:
    async def main() -> None:
        async with pair() as (a, b):
            async def answer(req: Request) -> None:
                req.reply(req.key_expr, posture(1))

            a.serve(a.keys.bid("robot", "R1"), answer)
            await settle()
            t0 = time.monotonic()
            replies = await b.query(str(b.keys.all_bids("robot")), Posture, timeout_s=5.0)
            assert len(replies) == 1
            assert time.monotonic() - t0 < 2.0, "the query waited for its timeout instead of finishing"

    run(main(), 60)


def test_liveliness_tokens_appear_and_vanish() -> None:
    async def main() -> None:
        async with pair() as (a, b):
            watch = b.watch_alive(b.keys.all_alive("robot"))
            tok = a.declare_token(a.keys.alive("robot", "R9"))
            key, alive = await asyncio.wait_for(watch.__anext__(), 5)
            assert (key, alive) == (a.keys.alive("robot", "R9"), True)
            assert a.keys.alive("robot", "R9") in await b.alive(b.keys.all_alive("robot"))
            tok.undeclare()
            key, alive = await asyncio.wait_for(watch.__anext__(), 5)
            assert (key, alive) == (a.keys.alive("robot", "R9"), False)

    run(main(), 60)


def test_the_event_loop_stays_responsive_while_samples_flood_in() -> None:
    async def main() -> None:
        async with pair() as (a, b):
            sub = b.subscribe(b.keys.all_robots("posture"), Posture, mode="latest")
            await settle()
            lags: list[float] = []

            async def ticker() -> None:
                for _ in range(50):
                    t0 = time.monotonic()
                    await asyncio.sleep(0.005)
                    lags.append(time.monotonic() - t0 - 0.005)

            async def flood() -> None:
                for k in range(2000):
                    a.put(a.keys.posture("R1"), posture(k))
                    if k % 100 == 0:
                        await asyncio.sleep(0)

            await asyncio.gather(ticker(), flood())
            assert sub.received > 0
            lags.sort()
            assert lags[len(lags) // 2] < 0.05, f"median loop lag {lags[len(lags) // 2]:.3f} s"

    run(main(), 60)


def test_a_consumer_that_times_out_does_not_disturb_another_waiting_on_the_same_subscription() -> None:
    async def main() -> None:
        async with pair() as (a, b):
            sub = b.subscribe(b.keys.posture("R1"), Posture, mode="fifo")
            await settle()
            patient = asyncio.ensure_future(sub.next(5))
            impatient = asyncio.ensure_future(sub.next(0.05))
            done, _ = await asyncio.wait([impatient], timeout=2)
            assert impatient in done and impatient.exception() is not None  # BusTimeout
            a.put(a.keys.posture("R1"), posture(7), block=True)
            got = await asyncio.wait_for(patient, 5)
            assert got.v.k == 7
            assert sub.pending() == 0 and sub.received == 1

    run(main(), 30)


def test_raw_subscription_delivers_bytes_and_deletes_with_timestamps() -> None:
    async def main() -> None:
        async with pair() as (a, b):
            key = a.keys.posture("R1")
            raw = b.subscribe_raw(key)
            decoded = b.subscribe(key, Posture, mode="fifo")  # deletes skipped by default
            await settle()
            a.put(key, b"not json at all", block=True)
            a.put(key, posture(3), block=True)
            a.delete(key)
            got = [await asyncio.wait_for(raw.next_raw(), 5) for _ in range(3)]
            assert [g.deleted for g in got] == [False, False, True]
            assert got[0].payload == b"not json at all"
            assert all(g.key == key and g.timestamp for g in got)
            first = await decoded.next(5)  # the junk is counted and skipped, the delete is skipped
            assert first.v.k == 3 and b.invalid[key] == 1
            with_deletes = b.subscribe(key, Posture, mode="latest", include_deletes=True)
            await settle()
            a.put(key, posture(4), block=True)
            a.delete(key)  # supersedes the pending value of this key
            await asyncio.sleep(0.3)
            last = await with_deletes.next(5)
            assert last.deleted and last.value is None and with_deletes.pending() == 0

    run(main(), 30)
