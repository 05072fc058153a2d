"""The contract-net protocol (agents/protocol.py) on real zenoh peer sessions over loopback, and on the
memory bus (the budget and award-record tests: the protocol is typed against ``MessageBus``).

The auctioneer runs on one session, the bidders on another (the ``pair()`` pattern of
test_bridge.py); no router is needed.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field

import pytest

from agents.protocol import OVER_BUDGET, Auctioneer, AuctionParams, Bidder, is_busy
from bus.memory import MemoryBus, MemoryNetwork
from bus.messages import Announce, AwardMsg, AwardReply, BidReply, TaskRecord
from bus.protocol import MessageBus
from fabcore.errors import AuctionBusy, AuctionError
from tests.conftest import peer_pair, run

pair = peer_pair


def announce(auction_id: str = "A1", *, deadline_s: float = 2.0, budget_left: float = 100.0) -> Announce:
    task = TaskRecord(task_id="T1", kind="transport", order_id="O1", part=0, status="open")
    return Announce(auction_id=auction_id, task=task, deadline_s=deadline_s, budget_left=budget_left)


@dataclass
class FakeRobot:
    """A bidder with a fixed bid and a scripted answer to the award."""

    agent_id: str
    cost: float | None
    accept: bool = True
    hang_award: bool = False
    hang_bid: bool = False
    awards: list[str] = field(default_factory=list)
    award_records: list[TaskRecord] = field(default_factory=list)
    announces: int = 0

    async def on_bid(self, ann: Announce) -> BidReply:
        self.announces += 1
        if self.hang_bid:
            await asyncio.Event().wait()
        if self.cost is None:
            return BidReply(auction_id=ann.auction_id, bidder=self.agent_id, reason="busy")
        return BidReply(auction_id=ann.auction_id, bidder=self.agent_id, cost=self.cost)

    async def on_award(self, award: AwardMsg) -> AwardReply:
        self.awards.append(award.auction_id)
        self.award_records.append(award.task)
        if self.hang_award:
            await asyncio.Event().wait()  # never answers: the auctioneer's award query times out
        return AwardReply(auction_id=award.auction_id, bidder=self.agent_id, accepted=self.accept,
                          reason="" if self.accept else "got busier")

    def serve(self, bus: MessageBus) -> None:
        Bidder(bus, kind="robot", agent_id=self.agent_id, on_bid=self.on_bid, on_award=self.on_award).serve()


async def wait_for_bidders(auc: Auctioneer, n: int, robots: list[FakeRobot]) -> None:
    """Probe until ``n`` bidders answer (queryable declarations propagate asynchronously)."""
    for _ in range(200):
        if len(await auc.collect_bids(announce("probe", deadline_s=1.0))) >= n:
            for r in robots:
                r.announces = 0
            return
        await asyncio.sleep(0.02)
    raise AssertionError(f"fewer than {n} bidders reachable")


class Recorder:
    def __init__(self) -> None:
        self.awarded: list[str] = []
        self.declined: list[tuple[str, str]] = []
        self.pauses: list[float] = []

    async def before_award(self, bidder: str, bid: BidReply) -> None:
        self.awarded.append(bidder)

    async def after_decline(self, bidder: str, reason: str) -> None:
        self.declined.append((bidder, reason))

    async def sleep(self, s: float) -> None:
        self.pauses.append(s)


PARAMS = AuctionParams(bid_deadline_s=2.0, award_timeout_s=0.5, max_rounds=3, retry_pause_s=0.01)


def auction(robots: list[FakeRobot], check: object, *, params: AuctionParams = PARAMS,
            reachable: int | None = None) -> None:
    """Serve ``robots`` on one session, auction on the other, then ``await check(auc, rec)``."""

    async def main() -> None:
        async with pair() as (a, b):
            for r in robots:
                r.serve(b)
            auc = Auctioneer(a, kind="robot", params=params)
            await wait_for_bidders(auc, len(robots) if reachable is None else reachable, robots)
            await check(auc, Recorder())  # type: ignore[operator]

    run(main(), 60)


def test_lowest_bid_wins_and_only_the_winner_is_awarded() -> None:
    robots = [FakeRobot("R1", 5.0), FakeRobot("R2", 3.0), FakeRobot("R3", 4.0), FakeRobot("R4", None)]

    async def check(auc: Auctioneer, rec: Recorder) -> None:
        out = await auc.run(announce(), max_cost=10.0, before_award=rec.before_award,
                            after_decline=rec.after_decline, sleep=rec.sleep)
        assert (out.winner, out.cost, out.rounds) == ("R2", 3.0, 1)
        assert sorted(b.bidder for b in out.bids) == ["R1", "R2", "R3", "R4"]
        assert rec.awarded == ["R2"] and rec.declined == []
        assert [r.awards for r in robots] == [[], ["A1"], [], []]
        assert all(r.announces == 1 for r in robots)

    auction(robots, check)


def test_over_budget_raises_naming_the_cost_and_the_budget_and_awards_nobody() -> None:
    robots = [FakeRobot("R1", 12.0), FakeRobot("R2", 15.0)]

    async def check(auc: Auctioneer, rec: Recorder) -> None:
        with pytest.raises(AuctionError, match=r"cheapest bid 12\.00 \(R1\) exceeds the budget left 10\.00"):
            await auc.run(announce(), max_cost=10.0, before_award=rec.before_award, sleep=rec.sleep)
        assert rec.awarded == [] and all(r.awards == [] for r in robots)

    auction(robots, check)


def test_a_decline_goes_to_the_next_bidder() -> None:
    robots = [FakeRobot("R1", 1.0, accept=False), FakeRobot("R2", 2.0), FakeRobot("R3", 3.0)]

    async def check(auc: Auctioneer, rec: Recorder) -> None:
        out = await auc.run(announce(), max_cost=10.0, before_award=rec.before_award,
                            after_decline=rec.after_decline, sleep=rec.sleep)
        assert (out.winner, out.cost, out.rounds) == ("R2", 2.0, 1)
        assert rec.awarded == ["R1", "R2"]
        assert rec.declined == [("R1", "declined: got busier")]
        assert robots[2].awards == []

    auction(robots, check)


def test_a_bidder_whose_award_query_times_out_is_skipped() -> None:
    robots = [FakeRobot("R1", 1.0, hang_award=True), FakeRobot("R2", 2.0)]
    params = AuctionParams(bid_deadline_s=2.0, award_timeout_s=0.3, max_rounds=3, retry_pause_s=0.01)

    async def check(auc: Auctioneer, rec: Recorder) -> None:
        out = await auc.run(announce(), max_cost=10.0, before_award=rec.before_award,
                            after_decline=rec.after_decline, sleep=rec.sleep)
        assert out.winner == "R2"
        assert rec.declined == [("R1", "no answer to the award")]
        assert robots[0].awards == ["A1"]  # it got the award but never answered

    auction(robots, check, params=params)


def test_a_bidder_that_misses_the_bid_deadline_is_left_out() -> None:
    robots = [FakeRobot("R1", 1.0), FakeRobot("R2", 2.0)]

    async def check(auc: Auctioneer, rec: Recorder) -> None:
        robots[0].hang_bid = True  # after the readiness probe
        out = await auc.run(announce(deadline_s=0.3), max_cost=10.0, sleep=rec.sleep)
        assert out.winner == "R2" and [b.bidder for b in out.bids] == ["R2"]
        assert robots[0].announces == 1 and robots[0].awards == []

    auction(robots, check)


def test_zero_bidders_raise_after_max_rounds() -> None:
    async def main() -> None:
        async with pair() as (a, _b):
            auc = Auctioneer(a, kind="robot", params=PARAMS)
            rec = Recorder()
            expected = r"T1: no robot accepted after 3 rounds \(no bidder answered\)"
            with pytest.raises(AuctionError, match=expected):
                await auc.run(announce(deadline_s=0.5), max_cost=10.0, sleep=rec.sleep)
            assert rec.pauses == [PARAMS.retry_pause_s] * 3

    run(main(), 60)


def test_every_able_bidder_busy_ends_the_auction_after_one_round_without_pausing() -> None:
    """A full queue drains only as simulated time passes, and the auctioneer holds the lock-step clock: another
    round would hear "queue full" again after a pause of wall time. AuctionBusy at once (the order retries in
    simulated time); the bidder that can never do the task neither helps nor vetoes."""
    robots = [FakeRobot("R1", None), FakeRobot("R2", None)]
    for r in robots:
        r.on_bid = _refusing(r, "queue full (2 tasks)")  # type: ignore[method-assign]
    robots.append(FakeRobot("R3", None))
    robots[2].on_bid = _refusing(robots[2], "not a transport task")  # type: ignore[method-assign]

    async def check(auc: Auctioneer, rec: Recorder) -> None:
        with pytest.raises(AuctionBusy, match=r"every able robot is busy .*R1: queue full"):
            await auc.run(announce(), max_cost=10.0, sleep=rec.sleep)
        assert rec.pauses == [] and [r.announces for r in robots] == [1, 1, 1]

    auction(robots, check)


def _refusing(robot: FakeRobot, reason: str) -> Callable[[Announce], Awaitable[BidReply]]:
    async def on_bid(ann: Announce) -> BidReply:
        robot.announces += 1
        return BidReply(auction_id=ann.auction_id, bidder=robot.agent_id, reason=reason)

    return on_bid


def test_refusals_and_declines_are_the_reasons_after_max_rounds() -> None:
    robots = [FakeRobot("R1", None), FakeRobot("R2", 2.0, accept=False)]

    async def check(auc: Auctioneer, rec: Recorder) -> None:
        with pytest.raises(AuctionError, match="after 3 rounds") as err:
            await auc.run(announce(), max_cost=10.0, after_decline=rec.after_decline, sleep=rec.sleep)
        assert "R1: busy" in str(err.value) and "R2: declined: got busier" in str(err.value)
        assert len(rec.declined) == 3 and len(rec.pauses) == 3

    auction(robots, check)


def test_a_malformed_announce_gets_an_error_reply_and_the_bidder_keeps_serving() -> None:
    robots = [FakeRobot("R1", 4.0)]

    async def check(auc: Auctioneer, rec: Recorder) -> None:
        bus = auc.bus
        key = bus.keys.bid("robot", "R1")
        for bad in (b"{garbage", b'{"schema_version": 1, "auction_id": "X"}'):
            raw = await bus.query_raw(key, payload=bad, timeout_s=2.0)
            assert len(raw) == 1 and isinstance(raw[0], str) and "invalid payload" in raw[0], raw
        raw = await bus.query_raw(key, timeout_s=2.0)  # no payload at all
        assert isinstance(raw[0], str) and "no payload" in raw[0]
        assert robots[0].announces == 0
        out = await auc.run(announce(), max_cost=10.0, sleep=rec.sleep)
        assert (out.winner, out.cost) == ("R1", 4.0)

    auction(robots, check)


def test_a_bid_naming_another_bidder_is_ignored() -> None:
    robots = [FakeRobot("R1", 5.0)]

    async def check(auc: Auctioneer, rec: Recorder) -> None:
        out = await auc.run(announce(), max_cost=10.0, sleep=rec.sleep)
        assert out.winner == "R1" and [b.bidder for b in out.bids] == ["R1"]

    async def impostor_bid(ann: Announce) -> BidReply:
        return BidReply(auction_id=ann.auction_id, bidder="R1", cost=0.5)  # served as R9, claims R1

    async def never(award: AwardMsg) -> AwardReply:
        raise AssertionError("R9 must not be awarded")

    async def main() -> None:
        async with pair() as (a, b):
            robots[0].serve(b)
            Bidder(b, kind="robot", agent_id="R9", on_bid=impostor_bid, on_award=never).serve()
            auc = Auctioneer(a, kind="robot", params=PARAMS)
            for _ in range(200):  # both queryables reachable: two replies to a raw probe
                probe = await a.query_raw(a.keys.all_bids("robot"), payload=announce("probe"), timeout_s=1)
                if len(probe) >= 2:
                    break
                await asyncio.sleep(0.02)
            await check(auc, Recorder())

    run(main(), 60)


# --- the budget left, and the record an award carries (memory bus) --------------------------------
@contextlib.asynccontextmanager
async def memory_pair() -> AsyncIterator[tuple[MemoryBus, MemoryBus]]:
    """The auctioneer's bus and the bidders' on one memory network (queryables reachable at once)."""
    net = MemoryNetwork()
    async with net.bus("t") as a, net.bus("t") as b:
        yield a, b


def test_a_bidder_refuses_a_bid_above_the_budget_left_and_the_auction_fails_at_once() -> None:
    robots = [FakeRobot("R1", 12.0), FakeRobot("R2", 15.0), FakeRobot("R3", None)]

    async def main() -> None:
        async with memory_pair() as (a, b):
            for r in robots:
                r.serve(b)
            auc = Auctioneer(a, kind="robot", params=PARAMS)
            bids = {x.bidder: x for x in await auc.collect_bids(announce(budget_left=10.0))}
            assert bids["R1"].cost is None and bids["R1"].reason.startswith(OVER_BUDGET)
            assert bids["R1"].detail == {"cost": 12.0} and "12.00 > 10.00 left" in bids["R1"].reason
            assert bids["R3"].reason == "busy"  # a refusal of its own is passed on unchanged
            rec = Recorder()
            # Every bid over the budget: no retry rounds, the cheapest named as if the auctioneer refused it.
            with pytest.raises(AuctionError, match=r"cheapest bid 12\.00 \(R1\) exceeds the budget left 10\.00"):
                await auc.run(announce(budget_left=10.0), max_cost=10.0, before_award=rec.before_award,
                              sleep=rec.sleep)
            assert rec.awarded == [] and rec.pauses == [] and all(r.awards == [] for r in robots)

    run(main(), 30)


def test_bids_over_the_budget_left_are_refused_and_the_cheapest_affordable_one_wins() -> None:
    robots = [FakeRobot("R1", 10.0 + 1e-12), FakeRobot("R2", 12.0), FakeRobot("R3", 9.0)]

    async def main() -> None:
        async with memory_pair() as (a, b):
            for r in robots:
                r.serve(b)
            auc = Auctioneer(a, kind="robot", params=PARAMS)
            out = await auc.run(announce(budget_left=10.0), max_cost=10.0, sleep=Recorder().sleep)
            assert (out.winner, out.cost) == ("R3", 9.0)
            by = {x.bidder: x for x in out.bids}
            assert by["R1"].cost == pytest.approx(10.0)  # equal to the budget (to rounding): still a bid
            assert by["R2"].cost is None and by["R2"].reason.startswith(OVER_BUDGET)

    run(main(), 30)


def test_an_award_carries_a_record_awarded_to_the_winner() -> None:
    robots = [FakeRobot("R1", 1.0, accept=False), FakeRobot("R2", 2.0)]

    async def main() -> None:
        async with memory_pair() as (a, b):
            for r in robots:
                r.serve(b)
            auc = Auctioneer(a, kind="robot", params=PARAMS)
            ann = announce().model_copy(update={"t_s": 4.5})
            out = await auc.run(ann, max_cost=10.0, sleep=Recorder().sleep)  # no before_award: the protocol's
            assert out.winner == "R2"
            for robot, cost in ((robots[0], 1.0), (robots[1], 2.0)):
                (task,) = robot.award_records
                assert (task.status, task.assignee, task.price) == ("awarded", robot.agent_id, cost)
                assert task.history[-1] == (4.5, "awarded", robot.agent_id)

    run(main(), 30)


@pytest.mark.parametrize(("reasons", "busy"), [
    (["M3: queue full"], True),
    (["M1: cannot do step 'grind'", "M3: queue full", "M2: cannot do step 'grind'"], True),
    (["R1: no answer to the award", "R2: not a transport task"], True),
    (["no bidder answered"], True),
    (["M1: cannot do step 'grind'"], False),  # nobody able: retrying cannot help
    (["M3: queue full", "M4: declined: the award's record is done"], False),
    ([], False),
])
def test_a_round_is_busy_when_every_able_bidder_was_busy_or_silent(reasons: list[str], busy: bool) -> None:
    assert is_busy(reasons) is busy
