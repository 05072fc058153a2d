"""The auction protocol (contract net) over bus queries.

Requires: a bus (any ``bus.protocol.MessageBus``). Provides:

- ``Auctioneer.collect_bids(announce)``: one query to ``fab/<site>/<kind>/*/bid`` carrying the
  ``Announce``; the bus finishes it as soon as every live bidder's queryable answered, or at the
  deadline — whichever comes first;
- ``Auctioneer.run(announce, …)``: bids sorted by cost (lowest wins), over-budget bids
  refused (``AuctionError`` naming the cheapest one and the budget left, at once: also when the
  bidders themselves refused as over budget), the award sent to one bidder at a time with
  accept/decline (a bidder that got busier meanwhile may decline: then the next bid), a new round
  when every bid failed, ``AuctionError`` with the reasons after ``max_rounds``;
- ``Bidder``: the two queryables ``<kind>/<id>/bid`` and ``<kind>/<id>/award`` of a bidder,
  answering with coroutines the agent supplies. A bid above the announce's ``budget_left`` is not
  sent: the bidder refuses with the reason ``OVER_BUDGET`` and the cost in ``detail["cost"]``.

Exactly-once: the auctioneer records the award (the blackboard's acknowledged put, done by the
caller through ``before_award``) before it sends it; a bidder executes a task only while the
stored record names it.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Literal

from bus.messages import Announce, AwardMsg, AwardReply, BidReply, TaskRecord
from bus.protocol import MessageBus, Request
from fabcore.errors import AuctionBusy, AuctionError

log = logging.getLogger("microfab.auction")

Kind = Literal["robot", "machine"]

OVER_BUDGET = "over budget"
BUSY = "queue full"  # the refusal of a bidder that could do the task, but not now
# Refusals of bidders that can never do the task (capability, kind): they neither help nor veto a retry.
UNABLE = ("cannot do step", "not a transport task")
BUDGET_EPS = 1e-9  # a bid equal to the budget left (to rounding) is affordable


def over_budget(cost: float, budget_left: float) -> bool:
    return cost > budget_left + BUDGET_EPS


@dataclass(frozen=True, kw_only=True)
class AuctionParams:
    bid_deadline_s: float = 0.5
    award_timeout_s: float = 1.0
    max_rounds: int = 20
    retry_pause_s: float = 0.2


@dataclass(frozen=True, kw_only=True)
class AuctionOutcome:
    winner: str
    cost: float
    completion_s: float | None
    bids: tuple[BidReply, ...]
    rounds: int
    wall_s: float


class Auctioneer:
    def __init__(self, bus: MessageBus, *, kind: Kind, params: AuctionParams) -> None:
        self.bus = bus
        self.kind = kind
        self.params = params

    async def collect_bids(self, announce: Announce) -> list[BidReply]:
        """The bids of this auction, at most one per bidder (its lowest).

        A reply is kept only if it came from the bid key of the bidder it names: the award goes
        to ``<kind>/<bidder>/award``, so a bid naming another agent would be awarded to one that
        never bid.
        """
        replies = await self.bus.query(self.bus.keys.all_bids(self.kind), payload=announce,
                                       timeout_s=announce.deadline_s)
        best: dict[str, BidReply] = {}
        for r in replies:
            bid = r.v
            if bid.auction_id != announce.auction_id:
                continue
            if r.key != self.bus.keys.bid(self.kind, bid.bidder):
                log.warning("%s: bid naming %s came from %s: ignored", announce.auction_id, bid.bidder, r.key)
                continue
            old = best.get(bid.bidder)
            if old is None or (bid.cost is not None and (old.cost is None or bid.cost < old.cost)):
                best[bid.bidder] = bid
        return list(best.values())

    async def collect_bids_from(self, announce: Announce, bidders: list[str]) -> list[BidReply]:
        """The bids of ``bidders`` only (one query each, at once), kept as ``collect_bids`` keeps them."""
        async def one(bidder: str) -> list[BidReply]:
            key = self.bus.keys.bid(self.kind, bidder)
            replies = await self.bus.query(key, payload=announce, timeout_s=announce.deadline_s)
            return [r.v for r in replies
                    if r.v.auction_id == announce.auction_id and r.v.bidder == bidder and r.key == key][:1]

        return [b for got in await asyncio.gather(*(one(b) for b in bidders)) for b in got]

    async def offer(self, bidder: str, award: AwardMsg) -> AwardReply | None:
        replies = await self.bus.query(self.bus.keys.award(self.kind, bidder), payload=award,
                                       timeout_s=self.params.award_timeout_s)
        for r in replies:
            if r.v.auction_id == award.auction_id and r.v.bidder == bidder:
                return r.v
        return None

    async def run(
        self,
        announce: Announce,
        *,
        max_cost: float,
        before_award: Callable[[str, BidReply], Awaitable[TaskRecord | None]] | None = None,
        after_decline: Callable[[str, str], Awaitable[None]] | None = None,
        sleep: Callable[[float], Awaitable[None]] | None = None,
    ) -> AuctionOutcome:
        """Run rounds until a bidder accepts.

        ``before_award(bidder, bid)`` records the award (acknowledged) before it is sent and returns the
        recorded task, which the award carries (without it the award carries ``announce.task`` moved to
        "awarded" by ``TaskRecord.transition``: the bidder always gets a record naming it);
        ``after_decline(bidder, reason)`` undoes that record."""
        pause = sleep or asyncio.sleep
        t0 = time.monotonic()
        reasons: list[str] = []
        for rnd in range(1, self.params.max_rounds + 1):
            bids = await self.collect_bids(announce)
            valid = sorted((b for b in bids if b.cost is not None), key=lambda b: (b.cost, b.bidder))
            refusals = [f"{b.bidder}: {b.reason}" for b in bids if b.cost is None]
            affordable = [b for b in valid if b.cost is not None and not over_budget(b.cost, max_cost)]
            if not affordable:
                # Costs above the budget: bids the auctioneer refuses, and bidders' own over-budget refusals.
                too_dear = sorted([(b.cost, b.bidder) for b in valid if b.cost is not None]
                                  + [(b.detail["cost"], b.bidder) for b in bids
                                     if b.cost is None and b.reason.startswith(OVER_BUDGET) and "cost" in b.detail])
                if too_dear:
                    cost, bidder = too_dear[0]
                    raise AuctionError(f"{announce.task.task_id}: cheapest bid {cost:.2f} ({bidder}) exceeds "
                                       f"the budget left {min(max_cost, announce.budget_left):.2f}")
            failures: list[str] = []
            for bid in affordable:
                assert bid.cost is not None
                recorded = await before_award(bid.bidder, bid) if before_award is not None else None
                if recorded is None:
                    recorded = announce.task.transition("awarded", t_s=announce.t_s, assignee=bid.bidder,
                                                        price=bid.cost)
                award = AwardMsg(auction_id=announce.auction_id, task=recorded, cost=bid.cost)
                reply = await self.offer(bid.bidder, award)
                if reply is not None and reply.accepted:
                    return AuctionOutcome(winner=bid.bidder, cost=bid.cost, completion_s=bid.completion_s,
                                          bids=tuple(bids), rounds=rnd, wall_s=time.monotonic() - t0)
                reason = "no answer to the award" if reply is None else f"declined: {reply.reason}"
                log.info("%s: %s %s", announce.task.task_id, bid.bidder, reason)
                failures.append(f"{bid.bidder}: {reason}")
                if after_decline is not None:
                    await after_decline(bid.bidder, reason)
            reasons = failures + refusals or ["no bidder answered"]
            if all_busy(reasons):
                # Every able bidder answered "queue full": another round in the same held tick would hear the
                # same (a queue drains only as simulated time passes); the caller retries in simulated time.
                # Before, the 20 rounds of 0.2 s of wall time each held the lock-step clock for 4 s per try.
                raise AuctionBusy(f"{announce.task.task_id}: every able {self.kind} is busy ({'; '.join(reasons)})")
            await pause(self.params.retry_pause_s)
        text = (f"{announce.task.task_id}: no {self.kind} accepted after {self.params.max_rounds} rounds "
                f"({'; '.join(reasons)})")
        if is_busy(reasons):
            raise AuctionBusy(text)  # busy is not unable: the caller may try again later
        raise AuctionError(text)


def is_busy(reasons: list[str]) -> bool:
    """True when the last round failed only for reasons that may pass: some able bidder was busy or silent,
    and every other bidder is one that can never do the task."""
    open_ = _able(reasons)
    return bool(open_) and all(BUSY in r or r.endswith("no answer to the award") or r == "no bidder answered"
                               for r in open_)


def _able(reasons: list[str]) -> list[str]:
    """The reasons of the bidders that could do the task (the others neither help nor veto a retry)."""
    return [r for r in reasons if not any(u in r for u in UNABLE)]


def all_busy(reasons: list[str]) -> bool:
    """True when every bidder that could do the task answered that its queue is full (none silent, none declined)."""
    open_ = _able(reasons)
    return bool(open_) and all(BUSY in r for r in open_)


BidFn = Callable[[Announce], Awaitable[BidReply]]
AwardFn = Callable[[AwardMsg], Awaitable[AwardReply]]


class Bidder:
    """The bid and award queryables of one agent."""

    def __init__(self, bus: MessageBus, *, kind: Kind, agent_id: str, on_bid: BidFn, on_award: AwardFn) -> None:
        self.bus = bus
        self.kind = kind
        self.agent_id = agent_id
        self.on_bid = on_bid
        self.on_award = on_award

    def serve(self) -> None:
        k = self.bus.keys
        self.bus.serve(k.bid(self.kind, self.agent_id), self._bid)
        self.bus.serve(k.award(self.kind, self.agent_id), self._award)

    async def _bid(self, req: Request) -> None:
        ann = req.decode(Announce)
        reply = await self.on_bid(ann)
        if reply.cost is not None and over_budget(reply.cost, ann.budget_left):
            # Pointless to offer: the auctioneer cannot pay it.
            log.debug("%s: %s bids %.2f, over the budget left %.2f: refused", ann.auction_id, self.agent_id,
                      reply.cost, ann.budget_left)
            reply = BidReply(auction_id=ann.auction_id, bidder=self.agent_id,
                             reason=f"{OVER_BUDGET} ({reply.cost:.2f} > {ann.budget_left:.2f} left)",
                             detail={"cost": reply.cost})
        req.reply(self.bus.keys.bid(self.kind, self.agent_id), reply)

    async def _award(self, req: Request) -> None:
        award = req.decode(AwardMsg)
        reply = await self.on_award(award)
        req.reply(self.bus.keys.award(self.kind, self.agent_id), reply)
